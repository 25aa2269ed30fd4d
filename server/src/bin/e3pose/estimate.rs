//! `e3pose estimate`: poses of NIfTI navigators, as JSON or CSV.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use e3pose_server::cli::{ModelArgs, exit_code, init_logging};
use e3pose_server::estimate::{CSV_HEADER, csv_row, estimate_file, expand_inputs};

#[derive(Clone, Copy, Debug, clap::ValueEnum, PartialEq, Eq)]
enum Format {
    Json,
    Csv,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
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
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        init_logging("text", "warn");
        let mut model = self.model.load()?;
        if let Some(k) = self.views {
            model.preprocess.views = usize::from(k);
        }
        if let Some(dir) = &self.eye_stage {
            let stage = e3pose_kernels::EyeStage::load(dir)
                .with_context(|| format!("loading the eye stage {}", dir.display()))?;
            model.eye_stage = Some(std::sync::Arc::new(stage));
        }
        let mut engine = (model.factory)().context("building the backend")?;
        let mut eyes = model.eye_segmenter();
        let limits = e3pose_engine::safety::SafetyLimits::default();
        let files = expand_inputs(&self.inputs).context("listing inputs")?;
        let records: Vec<_> = files
            .iter()
            .map(|f| estimate_file(engine.as_mut(), eyes.as_mut(), &model, &limits, f))
            .collect();
        let text = match self.format {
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
        match &self.output {
            Some(p) => {
                std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?
            }
            None => {
                use std::io::Write;
                std::io::stdout().write_all(text.as_bytes())?;
            }
        }
        let failed: Vec<_> = records
            .iter()
            .filter(|r| r.status == e3pose_engine::prescription::ReplyStatus::Error)
            .collect();
        for r in &failed {
            eprintln!("{}: {}", r.file, r.reason);
        }
        Ok(exit_code(failed.is_empty()))
    }
}
