//! What the command-line tools share (the daemon's `e3pose` and the
//! `e3pose-lab` tools): the backend flag, logging to stderr, and how a
//! replay report is printed and judged.

use std::path::Path;
use std::process::ExitCode;

use anyhow::Context;
use e3pose_engine::model::{BackendRequest, Model};

use crate::replay::ReplayReport;

/// `--backend`: which engine runs the networks.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum BackendChoice {
    /// A hardware GPU when there is one (never a software rasteriser), else the CPU.
    Auto,
    Cpu,
    /// The GPU backend on the best adapter there is, a software one included; fails without one.
    Gpu,
}

impl BackendChoice {
    pub fn request(self) -> BackendRequest {
        match self {
            BackendChoice::Auto => BackendRequest::Auto,
            BackendChoice::Cpu => BackendRequest::Cpu,
            BackendChoice::Gpu => BackendRequest::Gpu,
        }
    }
}

/// `--pace` of a replay.
#[derive(Clone, Copy, Debug, clap::ValueEnum, PartialEq, Eq)]
pub enum ReplayPace {
    /// Navigators spaced as recorded.
    Recorded,
    /// As fast as they can be processed.
    Max,
}

impl From<ReplayPace> for crate::replay::Pace {
    fn from(p: ReplayPace) -> Self {
        match p {
            ReplayPace::Recorded => crate::replay::Pace::Recorded,
            ReplayPace::Max => crate::replay::Pace::Max,
        }
    }
}

/// `--max-rot-deg`, `--max-trans-mm`, `--allow-status-changes`: when a
/// replayed prescription counts as moved.
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct ThresholdArgs {
    #[arg(long, default_value_t = 1.0)]
    pub max_rot_deg: f64,
    #[arg(long, default_value_t = 1.0)]
    pub max_trans_mm: f64,
    /// Do not fail on status changes (OK → FALLBACK, ...).
    #[arg(long)]
    pub allow_status_changes: bool,
}

impl From<ThresholdArgs> for crate::replay::Thresholds {
    fn from(a: ThresholdArgs) -> Self {
        crate::replay::Thresholds {
            max_rot_deg: a.max_rot_deg,
            max_trans_mm: a.max_trans_mm,
            allow_status_changes: a.allow_status_changes,
        }
    }
}

/// `--model` and `--backend`: the bundle and the engine that runs it.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelArgs {
    /// Model bundle directory.
    #[arg(long, default_value = "models/default")]
    pub model: std::path::PathBuf,
    #[arg(long, value_enum, default_value = "auto")]
    pub backend: BackendChoice,
}

impl ModelArgs {
    pub fn load(&self) -> anyhow::Result<Model> {
        load_model(&self.model, self.backend)
    }
}

/// What every replay shares: its pace, when a prescription counts as moved,
/// and where the JSON report goes.
#[derive(clap::Args, Debug, Clone)]
pub struct ReplayArgs {
    #[arg(long, value_enum, default_value = "max")]
    pub pace: ReplayPace,
    #[command(flatten)]
    pub thresholds: ThresholdArgs,
    /// Also write the report as JSON here.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
}

/// Loads the model on the chosen backend (the rule is `model::load_model`'s).
pub fn load_model(dir: &Path, choice: BackendChoice) -> anyhow::Result<Model> {
    Ok(e3pose_engine::model::load_model(dir, choice.request())?)
}

/// Logs to stderr (`format` "json" or text), filtered by `RUST_LOG` or `filter`.
pub fn init_logging(format: &str, filter: &str) {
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

/// Prints the report (and writes it as JSON to `json`); fails when a
/// prescription moved beyond the limits.
pub fn finish_replay(report: &ReplayReport, json: Option<&Path>) -> anyhow::Result<ExitCode> {
    use std::io::Write;
    std::io::stdout().write_all(report.text().as_bytes())?;
    if let Some(p) = json {
        std::fs::write(p, serde_json::to_string_pretty(report)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(exit_code(report.passed()))
}

pub fn exit_code(passed: bool) -> ExitCode {
    if passed {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// A progress bar on stderr with `template` (indicatif's syntax).
pub fn progress_bar(total: u64, template: &str) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(total).with_style(
        indicatif::ProgressStyle::with_template(template)
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    )
}
