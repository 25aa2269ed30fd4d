//! `e3pose`: the fetal head pose feedback server and its tools.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use e3pose_engine::model::{BackendRequest, Model};
use e3pose_server::config::Config;
use e3pose_server::estimate::{CSV_HEADER, csv_row, estimate_file, expand_inputs};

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

/// Loads the model on the chosen backend (the rule is `model::load_model`'s).
fn load_model(dir: &std::path::Path, choice: BackendChoice) -> anyhow::Result<Model> {
    Ok(e3pose_engine::model::load_model(dir, choice.request())?)
}

impl BackendChoice {
    fn request(self) -> BackendRequest {
        match self {
            BackendChoice::Auto => BackendRequest::Auto,
            BackendChoice::Cpu => BackendRequest::Cpu,
            BackendChoice::Gpu => BackendRequest::Gpu,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum Format {
    Json,
    Csv,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum ReplayPace {
    /// Navigators spaced as recorded.
    Recorded,
    /// As fast as they can be processed.
    Max,
}

/// What `serve` and `check` share: the configuration and its overrides.
#[derive(clap::Args, Debug)]
struct ServerArgs {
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
}

impl ServerArgs {
    /// The configuration file (or the defaults) with the flags applied, validated.
    fn config(&self) -> anyhow::Result<Config> {
        let mut cfg = match &self.config {
            Some(p) => Config::load(p)?,
            None => Config::default(),
        };
        if let Some(m) = &self.model {
            cfg.model.dir = m.clone();
        }
        if let Some(a) = self.grpc_listen {
            cfg.listen.grpc = a;
        }
        if let Some(a) = self.http_listen {
            cfg.listen.http = a;
        }
        if let Some(d) = &self.record_dir {
            cfg.recording.dir = d.clone();
        }
        if let Some(w) = self.workers {
            cfg.workers.threads = w;
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// The token from the environment, if set (not as a flag: flags show in `ps`).
fn env_token() -> anyhow::Result<Option<String>> {
    match std::env::var(e3pose_server::security::TOKEN_ENV) {
        Ok(t) => Ok(Some(t)),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => {
            anyhow::bail!("{} is not valid text", e3pose_server::security::TOKEN_ENV)
        }
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the feedback server (gRPC + HTTP). The bearer token may come
    /// from E3POSE_TOKEN instead of auth.token_file.
    Serve {
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Pre-exam check: configuration, security files, model bundle, backend,
    /// a timed warm-up estimate, ports, recording directory and disk space.
    /// Prints PASS or FAIL per item; exits non-zero on any FAIL.
    Check {
        #[command(flatten)]
        server: ServerArgs,
        /// Navigator (NIfTI) for the warm-up estimate; the built-in example
        /// (docs/examples/navigator-ga30-6mm.nii.gz, a 30-week head) by default.
        #[arg(long)]
        navigator: Option<PathBuf>,
        /// Budget for the warm-up estimate, ms (default: workers.reply_budget_ms, or 1000 when that is 0).
        #[arg(long)]
        budget_ms: Option<u64>,
        /// Least free space on the recording file system, MiB.
        #[arg(long, default_value_t = e3pose_server::check::DEFAULT_MIN_FREE_MIB)]
        min_free_mib: u64,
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
    /// Re-run a recorded session (MCAP) and compare every prescription with
    /// the recorded one; exits non-zero when one moved beyond the limits.
    Replay {
        recording: PathBuf,
        /// Replay against this live server (host:port) instead of in-process.
        #[arg(long)]
        against: Option<String>,
        /// Model for the in-process replay.
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendChoice,
        /// Server configuration whose safety limits the in-process replay applies.
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "max")]
        pace: ReplayPace,
        #[arg(long, default_value_t = 1.0)]
        max_rot_deg: f64,
        #[arg(long, default_value_t = 1.0)]
        max_trans_mm: f64,
        /// Do not fail on status changes (OK → FALLBACK, ...).
        #[arg(long)]
        allow_status_changes: bool,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Token and TLS for --against a secured server.
        #[command(flatten)]
        security: e3pose_client_sim::cli_security::ClientSecurityArgs,
    },
    /// Start the server on loopback, run a short simulated closed-loop scan
    /// against it over gRPC, and print and keep what happened.
    Demo {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendChoice,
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
    },
    /// Rotation-error sensitivity study: navigator voxel size (with and
    /// without the spin-history band), initial head orientation and lesion
    /// size; E(3)-Pose in-process against motion-blind and an eyes-and-brain
    /// landmark baseline (on the U-Net's masks and on the true labels), all
    /// on the same simulated navigators. Writes sensitivity.json,
    /// sensitivity.md and three PNG figures to --out.
    Sensitivity {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, default_value = "out/sensitivity")]
        out: PathBuf,
        /// A second bundle whose U-Net masks the landmark baseline uses
        /// (default: --model's own).
        #[arg(long)]
        landmark_model: Option<PathBuf>,
        /// A second-stage eye U-Net (an `e3pose-eye-stage` directory, e.g.
        /// models/default/eye-stage) whose eye mask, on its fine crop about the
        /// brain centre, the landmark baseline uses.
        #[arg(long)]
        eye_stage: Option<PathBuf>,
        /// Navigators (test phantoms) per point.
        #[arg(long, default_value_t = 20)]
        per_point: usize,
        /// First phantom seed (case n uses seed + n; never a training seed by default).
        #[arg(long, default_value_t = e3pose_server::sensitivity::DEFAULT_BASE_SEED)]
        seed: u64,
        #[arg(long, value_enum, default_value = "cpu")]
        backend: BackendChoice,
        /// Voxel sizes (mm) of the voxel-size study, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = e3pose_server::sensitivity::VOXEL_SIZES_MM)]
        voxel_mm: Vec<f64>,
        /// Equal bins of the rotation angle (0–180°) of the orientation study.
        #[arg(long, default_value_t = e3pose_server::sensitivity::ORIENTATION_BINS)]
        orientation_bins: usize,
        /// Lesion diameters (mm; 0 = none) of the lesion study, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = e3pose_server::sensitivity::LESION_SIZES_MM)]
        lesion_mm: Vec<f64>,
    },
    /// Estimate head poses in NIfTI volumes (files or directories).
    Estimate {
        #[arg(long, default_value = "models/default")]
        model: PathBuf,
        #[arg(long, value_enum, default_value = "auto")]
        backend: BackendChoice,
        #[arg(long, value_enum, default_value = "json")]
        format: Format,
        /// Rotated E3CNN views for the confidence signals, in place of the
        /// bundle's count (for fitting a calibration; 0 runs none).
        #[arg(long, value_parser = clap::value_parser!(u8).range(0..=e3pose_engine::confidence::MAX_VIEWS as i64))]
        views: Option<u8>,
        /// Run this eye stage for the confidence's eye signals, in place of
        /// the one the bundle's calibration names (for fitting a calibration).
        #[arg(long)]
        eye_stage: Option<PathBuf>,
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
        Command::Serve { server } => {
            let cfg = server.config()?;
            init_logging(&cfg.logging.format, &cfg.logging.filter);
            // Secrets are checked before the model loads: a bad token file fails fast.
            let security = e3pose_server::security::Security::load(&cfg, env_token()?)?;
            let model = load_model(&cfg.model.dir, server.backend)?;
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .context("starting the async runtime")?;
            rt.block_on(serve(cfg, model, security))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Check {
            server,
            navigator,
            budget_ms,
            min_free_mib,
        } => {
            init_logging("text", "error");
            let origin = match &server.config {
                Some(p) => p.display().to_string(),
                None => "built-in defaults (no --config)".into(),
            };
            let options = e3pose_server::check::CheckOptions {
                // `{e}`: the config errors name their cause themselves.
                config: server.config().map_err(|e| e.to_string()),
                config_origin: origin,
                backend: server.backend.request(),
                navigator,
                budget_ms,
                min_free_mib,
                env_token: env_token()?,
            };
            let mut stdout = std::io::stdout();
            let passed = e3pose_server::check::run(&options, &mut stdout)?;
            Ok(if passed {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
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
            if let (Some(without), Some(ratio)) = (
                &report.stages_without_confidence,
                report.confidence_cost_ratio,
            ) {
                let mut dropped = Vec::new();
                if report.views > 0 {
                    dropped.push(format!("the {} confidence views", report.views));
                }
                if let Some(id) = &report.eye_stage {
                    dropped.push(format!("the eye stage {id}"));
                }
                text.push_str(&format!(
                    "without {} (interleaved):\n",
                    dropped.join(" and ")
                ));
                for s in without {
                    text.push_str(&format!(
                        "{:<11} {:>9.2} {:>9.2} {:>9.2}\n",
                        s.stage, s.min_ms, s.median_ms, s.max_ms
                    ));
                }
                text.push_str(&format!(
                    "confidence cost: {ratio:.2}× the median total without it\n"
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
        Command::Replay {
            recording,
            against,
            model,
            backend,
            config,
            pace,
            max_rot_deg,
            max_trans_mm,
            allow_status_changes,
            json,
            security,
        } => {
            init_logging("text", "warn");
            replay(ReplayArgs {
                recording,
                against,
                model,
                backend,
                config,
                pace,
                thresholds: e3pose_server::replay::Thresholds {
                    max_rot_deg,
                    max_trans_mm,
                    allow_status_changes,
                },
                json,
                security,
            })
        }
        Command::Demo {
            model,
            backend,
            out,
            slices,
            seed,
            scanner_pace,
            tr,
            workers,
        } => {
            init_logging("text", "warn");
            let model = load_model(&model, backend)
                .with_context(|| e3pose_server::demo::missing_model_hint(&model))?;
            let mut scan = e3pose_client_sim::scan::ScanConfig {
                slices,
                seed,
                pace: if scanner_pace {
                    e3pose_client_sim::scan::Pace::Scanner
                } else {
                    e3pose_client_sim::scan::Pace::Fast
                },
                record: Some(true),
                label: "e3pose demo".into(),
                ..Default::default()
            };
            scan.motion.tr_s = tr;
            let options = e3pose_server::demo::DemoOptions { out, workers, scan };
            let mut stdout = std::io::stdout();
            e3pose_server::demo::run(model, &options, &mut stdout)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Sensitivity {
            model,
            out,
            landmark_model,
            eye_stage,
            per_point,
            seed,
            backend,
            voxel_mm,
            orientation_bins,
            lesion_mm,
        } => {
            init_logging("text", "warn");
            let config = e3pose_server::sensitivity::SensitivityConfig {
                per_point,
                base_seed: seed,
                voxel_sizes_mm: voxel_mm,
                orientation_bins,
                lesion_sizes_mm: lesion_mm,
                ..Default::default()
            };
            // Refuse bad parameters before the model loads.
            config.validate()?;
            let model = load_model(&model, backend)?;
            let landmark_model = landmark_model
                .map(|dir| load_model(&dir, backend).context("loading --landmark-model"))
                .transpose()?;
            let eye_stage = eye_stage
                .map(|dir| {
                    e3pose_kernels::EyeStage::load(&dir)
                        .with_context(|| format!("loading --eye-stage {}", dir.display()))
                })
                .transpose()?;
            sensitivity(
                &model,
                landmark_model.as_ref(),
                eye_stage.as_ref(),
                &config,
                &out,
            )
        }
        Command::Estimate {
            model,
            backend,
            format,
            views,
            eye_stage,
            output,
            inputs,
        } => {
            init_logging("text", "warn");
            let mut model = load_model(&model, backend)?;
            if let Some(k) = views {
                model.preprocess.views = usize::from(k);
            }
            if let Some(dir) = eye_stage {
                let stage = e3pose_kernels::EyeStage::load(&dir)
                    .with_context(|| format!("loading the eye stage {}", dir.display()))?;
                model.eye_stage = Some(std::sync::Arc::new(stage));
            }
            let mut engine = (model.factory)().context("building the backend")?;
            let mut eyes = model.eye_segmenter();
            let limits = e3pose_engine::safety::SafetyLimits::default();
            let files = expand_inputs(&inputs).context("listing inputs")?;
            let records: Vec<_> = files
                .iter()
                .map(|f| estimate_file(engine.as_mut(), eyes.as_mut(), &model, &limits, f))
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

fn sensitivity(
    model: &e3pose_engine::model::Model,
    landmark_model: Option<&e3pose_engine::model::Model>,
    eye_stage: Option<&e3pose_kernels::EyeStage>,
    config: &e3pose_server::sensitivity::SensitivityConfig,
    out: &std::path::Path,
) -> anyhow::Result<ExitCode> {
    use e3pose_server::sensitivity;
    let total = (config.points().len() * config.per_point) as u64;
    let bar = indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template(
            "sensitivity {bar:30} {pos}/{len} navigators, {elapsed} (eta {eta})  {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut on_navigator = |p: sensitivity::Progress<'_>| {
        bar.set_position(p.done as u64);
        let show = |m: &str| {
            p.record
                .outcomes
                .iter()
                .find(|o| o.method == m)
                .and_then(|o| o.error_deg)
                .map_or("fail".to_string(), |e| format!("{e:.0}°"))
        };
        bar.set_message(format!(
            "{} {}: e3pose {}, landmark U-Net {}, oracle {}",
            p.point.study.name(),
            p.point.label(),
            show("e3pose"),
            show("landmark_unet"),
            show("landmark_oracle")
        ));
    };
    let report = sensitivity::run(model, landmark_model, eye_stage, config, &mut on_navigator)?;
    bar.finish_and_clear();
    let written = sensitivity::write_outputs(&report, out)?;
    let mut text = sensitivity::markdown(&report);
    text.push('\n');
    for w in &written {
        text.push_str(&format!("wrote {}\n", w.display()));
    }
    use std::io::Write;
    std::io::stdout().write_all(text.as_bytes())?;
    Ok(ExitCode::SUCCESS)
}

struct ReplayArgs {
    recording: PathBuf,
    against: Option<String>,
    model: PathBuf,
    backend: BackendChoice,
    config: Option<PathBuf>,
    pace: ReplayPace,
    thresholds: e3pose_server::replay::Thresholds,
    json: Option<PathBuf>,
    security: e3pose_client_sim::cli_security::ClientSecurityArgs,
}

fn replay(a: ReplayArgs) -> anyhow::Result<ExitCode> {
    use e3pose_server::replay::{Pace, Recording, ReplayReport, compare, recorded_outcome};
    let recording = Recording::read(&a.recording)?;
    let pace = match a.pace {
        ReplayPace::Recorded => Pace::Recorded,
        ReplayPace::Max => Pace::Max,
    };
    let total = recording.exchanges.len() as u64;
    let bar = indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template("replaying {bar:30} {pos}/{len} navigators")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let progress = |done: usize, _| bar.set_position(done as u64);
    let (outcomes, model_id) = match &a.against {
        Some(addr) => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .context("starting the async runtime")?;
            let target = a.security.target(addr)?;
            let o = rt.block_on(e3pose_server::replay::replay_live(
                &recording, target, pace, progress,
            ))?;
            let id = o
                .iter()
                .flatten()
                .find_map(|x| match x {
                    e3pose_server::replay::Outcome::Prescription(p) => Some(p.model_id.clone()),
                    _ => None,
                })
                .unwrap_or_else(|| format!("server at {addr}"));
            (o, id)
        }
        None => {
            let cfg = match &a.config {
                Some(p) => Config::load(p)?,
                None => Config::default(),
            };
            let model = load_model(&a.model, a.backend)?;
            let o = e3pose_server::replay::replay_offline(
                &recording,
                &model,
                &cfg.safety,
                cfg.limits.max_voxels,
                pace,
                progress,
            )?;
            (o, model.id.clone())
        }
    };
    bar.finish_and_clear();
    let comparisons = recording
        .exchanges
        .iter()
        .zip(&outcomes)
        .map(|(x, new)| {
            compare(
                x.navigator.index,
                recorded_outcome(&x.recorded).as_ref(),
                new.as_ref(),
                &a.thresholds,
            )
        })
        .collect();
    let report = ReplayReport::build(
        &a.recording.display().to_string(),
        &recording,
        &model_id,
        a.thresholds,
        comparisons,
    );
    use std::io::Write;
    std::io::stdout().write_all(report.text().as_bytes())?;
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(if report.passed() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

async fn serve(
    cfg: Config,
    model: Model,
    security: e3pose_server::security::Security,
) -> anyhow::Result<()> {
    let running = e3pose_server::serve::start_secured(&cfg, model, security).await?;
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
