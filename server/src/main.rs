//! `e3pose`: the fetal head pose feedback server and its tools.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use e3pose_kernels::BackendKind;
use e3pose_server::config::Config;
use e3pose_server::estimate::{CSV_HEADER, csv_row, estimate_file, expand_inputs};
use e3pose_server::model::Model;

#[derive(Parser, Debug)]
#[command(
    name = "e3pose",
    version,
    about = "Real-time fetal head pose feedback for MRI (E(3)-Pose)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum BackendChoice {
    /// A hardware GPU when there is one (never a software rasteriser), else the CPU.
    Auto,
    Cpu,
    /// The GPU backend on the best adapter there is, a software one included; fails without one.
    Gpu,
}

/// Loads the model on the chosen backend. `auto` takes the GPU only when
/// wgpu sees a hardware adapter, and the CPU when that GPU cannot run the model.
fn load_model(dir: &std::path::Path, choice: BackendChoice) -> anyhow::Result<Model> {
    let model = match choice {
        BackendChoice::Cpu => Model::load(dir, BackendKind::Cpu)?,
        BackendChoice::Gpu => Model::load(dir, BackendKind::Gpu)?,
        BackendChoice::Auto => match e3pose_kernels::gpu::hardware_adapter() {
            None => {
                tracing::info!("backend auto: no hardware GPU adapter; using the CPU");
                Model::load(dir, BackendKind::Cpu)?
            }
            Some(a) => match Model::load(dir, BackendKind::Gpu) {
                Ok(m) => m,
                Err(e @ e3pose_server::model::ModelError::Backend { .. }) => {
                    tracing::warn!(adapter = %a, error = %e, "backend auto: the GPU cannot run the model; using the CPU");
                    Model::load(dir, BackendKind::Cpu)?
                }
                Err(e) => return Err(e.into()),
            },
        },
    };
    Ok(model)
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum Format {
    Json,
    Csv,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the feedback server (gRPC + HTTP).
    Serve {
        /// TOML configuration (every key documented in deploy/e3pose.toml).
        #[arg(long, env = "E3POSE_CONFIG")]
        config: Option<PathBuf>,
        /// Model bundle directory (overrides model.dir).
        #[arg(long, env = "E3POSE_MODEL")]
        model: Option<PathBuf>,
        #[arg(long, env = "E3POSE_BACKEND", value_enum, default_value = "auto")]
        backend: BackendChoice,
        /// gRPC listen address (overrides listen.grpc).
        #[arg(long, env = "E3POSE_GRPC_LISTEN")]
        grpc_listen: Option<std::net::SocketAddr>,
        /// HTTP listen address (overrides listen.http).
        #[arg(long, env = "E3POSE_HTTP_LISTEN")]
        http_listen: Option<std::net::SocketAddr>,
        /// Recording directory (overrides recording.dir).
        #[arg(long, env = "E3POSE_RECORD_DIR")]
        record_dir: Option<PathBuf>,
        /// Worker threads (overrides workers.threads).
        #[arg(long, env = "E3POSE_WORKERS")]
        workers: Option<usize>,
    },
    /// Time the whole pipeline per stage on one navigator (NIfTI).
    Bench {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendChoice,
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        #[arg(long, default_value_t = 20)]
        reps: usize,
        /// Override the bundle's brain threshold: set 0 to time an untrained
        /// bundle, whose U-Net finds no brain, through every stage.
        #[arg(long)]
        brain_threshold: Option<f32>,
        navigator: PathBuf,
    },
    /// Estimate head poses in NIfTI volumes (files or directories).
    Estimate {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendChoice,
        #[arg(long, value_enum, default_value = "json")]
        format: Format,
        /// Write here instead of standard output.
        #[arg(long)]
        output: Option<PathBuf>,
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
    },
}

fn init_logging(format: &str, filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if format == "json" {
        builder.json().init();
    } else {
        builder.init();
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Serve {
            config,
            model,
            backend,
            grpc_listen,
            http_listen,
            record_dir,
            workers,
        } => {
            let mut cfg = match &config {
                Some(p) => Config::load(p)?,
                None => Config::default(),
            };
            if let Some(m) = model {
                cfg.model.dir = m;
            }
            if let Some(a) = grpc_listen {
                cfg.listen.grpc = a;
            }
            if let Some(a) = http_listen {
                cfg.listen.http = a;
            }
            if let Some(d) = record_dir {
                cfg.recording.dir = d;
            }
            if let Some(w) = workers {
                cfg.workers.threads = w;
            }
            cfg.validate()?;
            init_logging(&cfg.logging.format, &cfg.logging.filter);
            let model = load_model(&cfg.model.dir, backend)?;
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .context("starting the async runtime")?;
            rt.block_on(serve(cfg, model))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            model,
            backend,
            warmup,
            reps,
            brain_threshold,
            navigator,
        } => {
            init_logging("text", "warn");
            let mut model = load_model(&model, backend)?;
            if let Some(t) = brain_threshold {
                model.preprocess.brain_threshold = t;
            }
            let volume = e3pose_core::nifti::read_volume(&navigator)
                .with_context(|| format!("reading {}", navigator.display()))?;
            let mut engine = (model.factory)().context("building the backend")?;
            let report = e3pose_server::bench::run(engine.as_mut(), &model, &volume, warmup, reps);
            let mut text = format!(
                "model {}  backend {}  navigator {:?} voxels  {} reps ({} failed)\n{:<11} {:>9} {:>9} {:>9}\n",
                report.model_id,
                report.backend,
                volume.dims(),
                report.reps,
                report.failures,
                "stage",
                "min ms",
                "median",
                "max"
            );
            for s in &report.stages {
                text.push_str(&format!(
                    "{:<11} {:>9.2} {:>9.2} {:>9.2}\n",
                    s.stage, s.min_ms, s.median_ms, s.max_ms
                ));
            }
            text.push_str(&serde_json::to_string(&report)?);
            text.push('\n');
            use std::io::Write;
            std::io::stdout().write_all(text.as_bytes())?;
            Ok(if report.failures == 0 {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        Command::Estimate {
            model,
            backend,
            format,
            output,
            inputs,
        } => {
            init_logging("text", "warn");
            let model = load_model(&model, backend)?;
            let mut engine = (model.factory)().context("building the backend")?;
            let limits = e3pose_server::safety::SafetyLimits::default();
            let files = expand_inputs(&inputs).context("listing inputs")?;
            let records: Vec<_> = files
                .iter()
                .map(|f| estimate_file(engine.as_mut(), &model, &limits, f))
                .collect();
            let text = match format {
                Format::Json => serde_json::to_string_pretty(&records)? + "\n",
                Format::Csv => {
                    let mut s = String::from(CSV_HEADER);
                    s.push('\n');
                    for r in &records {
                        s.push_str(&csv_row(r));
                        s.push('\n');
                    }
                    s
                }
            };
            match output {
                Some(p) => {
                    std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?
                }
                None => {
                    use std::io::Write;
                    std::io::stdout().write_all(text.as_bytes())?;
                }
            }
            let failed = records.iter().filter(|r| r.status == "ERROR").count();
            for r in records.iter().filter(|r| r.status == "ERROR") {
                eprintln!("{}: {}", r.file, r.reason);
            }
            Ok(if failed == 0 {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
    }
}

async fn serve(cfg: Config, model: Model) -> anyhow::Result<()> {
    let running = e3pose_server::serve::start(&cfg, model).await?;
    tracing::info!(grpc = %running.grpc_addr, http = %running.http_addr, "e3pose serving");
    let stop = running.stopper();
    tokio::spawn(async move {
        shutdown_signal().await;
        tracing::info!("shutdown requested; finishing in-flight work");
        let _ = stop.send(true);
    });
    running.wait().await
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                    return;
                }
            };
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
