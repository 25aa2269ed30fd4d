//! `e3pose demo`: the whole loop on one machine. Starts the server on
//! loopback (in this process, the real gRPC stack on an ephemeral port),
//! runs the simulator's closed-loop scan against it, prints every slice and
//! the summary against motion-blind, and leaves the session's MCAP, the
//! scan report and a trajectory PNG in the output directory.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use e3pose_client_sim::link::GrpcLink;
use e3pose_client_sim::scan::{ScanConfig, StudyReport, run_study};

use e3pose_engine::model::Model;
use e3pose_server::config::Config;

#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub out: PathBuf,
    pub workers: usize,
    pub scan: ScanConfig,
}

/// What the demo left behind.
#[derive(Debug)]
pub struct DemoOutcome {
    pub study: StudyReport,
    pub recording: PathBuf,
    pub trajectory_png: PathBuf,
}

pub fn run(
    model: Model,
    options: &DemoOptions,
    out: &mut (dyn Write + Send),
) -> anyhow::Result<DemoOutcome> {
    let mut cfg = Config::default();
    cfg.listen.grpc = "127.0.0.1:0".parse()?;
    cfg.listen.http = "127.0.0.1:0".parse()?;
    cfg.recording.enabled = true;
    cfg.recording.dir = options.out.clone();
    cfg.workers.threads = options.workers.max(1);
    cfg.validate()?;
    std::fs::create_dir_all(&options.out)
        .with_context(|| format!("creating {}", options.out.display()))?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let model_id = model.id.clone();
    let study = rt.block_on(async {
        writeln!(out, "starting e3pose on loopback (model {model_id}) ...")?;
        let running = e3pose_server::serve::start(&cfg, model).await?;
        let addr = running.grpc_addr.to_string();
        writeln!(
            out,
            "server ready: gRPC {addr}, HTTP {} (backend {}); recording to {}",
            running.http_addr,
            running.state.backend,
            options.out.display()
        )?;
        let timeout = std::time::Duration::from_secs(60);
        let study = run_study(
            || GrpcLink::connect(&addr, timeout),
            &options.scan,
            1,
            out,
            Some(&options.out),
        )
        .await;
        // Shut down (closing the recording) whether or not the scan worked.
        running.shutdown().await?;
        anyhow::Ok(study?)
    })?;
    let recording = PathBuf::from(&study.stacks[0].recording);
    let trajectory_png = options.out.join("trajectory.png");
    writeln!(out, "session recording: {}", recording.display())?;
    writeln!(
        out,
        "replay it offline: e3pose replay {} --model DIR",
        recording.display()
    )?;
    Ok(DemoOutcome {
        study,
        recording,
        trajectory_png,
    })
}

/// The message for a missing default model, with what to do about it.
pub fn missing_model_hint(dir: &Path) -> String {
    format!(
        "no usable model bundle at {} (the default model lives in models/default; \
         pass --model DIR for another bundle, see train/BUNDLE.md)",
        dir.display()
    )
}
