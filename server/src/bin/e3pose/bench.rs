//! `e3pose bench`: the whole pipeline timed per stage on one navigator.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use e3pose_server::bench::StageSummary;
use e3pose_server::cli::{ModelArgs, exit_code, init_logging};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    model: ModelArgs,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    #[arg(long, default_value_t = 20)]
    reps: usize,
    /// Override the bundle's brain threshold: set 0 to time an untrained
    /// bundle, whose U-Net finds no brain, through every stage.
    #[arg(long)]
    brain_threshold: Option<f32>,
    navigator: PathBuf,
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        init_logging("text", "warn");
        let mut model = self.model.load()?;
        if let Some(t) = self.brain_threshold {
            model.preprocess.brain_threshold = t;
        }
        let volume = e3pose_core::nifti::read_volume(&self.navigator)
            .with_context(|| format!("reading {}", self.navigator.display()))?;
        let mut engine = (model.factory)().context("building the backend")?;
        let report =
            e3pose_server::bench::run(engine.as_mut(), &model, &volume, self.warmup, self.reps);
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
        push_stages(&mut text, &report.stages);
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
            push_stages(&mut text, without);
            text.push_str(&format!(
                "confidence cost: {ratio:.2}× the median total without it\n"
            ));
        }
        text.push_str(&serde_json::to_string(&report)?);
        text.push('\n');
        use std::io::Write;
        std::io::stdout().write_all(text.as_bytes())?;
        Ok(exit_code(report.failures == 0))
    }
}

fn push_stages(text: &mut String, stages: &[StageSummary]) {
    for s in stages {
        text.push_str(&format!(
            "{:<11} {:>9.2} {:>9.2} {:>9.2}\n",
            s.stage, s.min_ms, s.median_ms, s.max_ms
        ));
    }
}
