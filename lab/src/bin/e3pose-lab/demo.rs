//! `e3pose-lab demo`: the README's main job.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use e3pose_client_sim::scan::{Pace, ScanConfig};
use e3pose_server::cli::{ModelArgs, init_logging};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
    /// Where the session MCAP, scan.json and trajectory.png go.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    #[arg(long, default_value_t = 12)]
    slices: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Run at scanner cadence (one navigator per TR) instead of flat out.
    #[arg(long)]
    scanner_pace: bool,
    /// TR in seconds (the simulated clock; real time with --scanner-pace).
    #[arg(long, default_value_t = 3.0)]
    tr: f64,
    #[arg(long, default_value_t = 2)]
    workers: usize,
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        init_logging("text", "warn");
        let model = self
            .model
            .load()
            .with_context(|| e3pose_lab::demo::missing_model_hint(&self.model.model))?;
        let mut scan = ScanConfig {
            slices: self.slices,
            seed: self.seed,
            pace: if self.scanner_pace {
                Pace::Scanner
            } else {
                Pace::Fast
            },
            record: Some(true),
            label: "e3pose demo".into(),
            ..Default::default()
        };
        scan.motion.tr_s = self.tr;
        let options = e3pose_lab::demo::DemoOptions {
            out: self.out,
            workers: self.workers,
            scan,
        };
        let mut stdout = std::io::stdout();
        e3pose_lab::demo::run(model, &options, &mut stdout)?;
        Ok(ExitCode::SUCCESS)
    }
}
