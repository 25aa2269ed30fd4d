//! `e3pose-lab sensitivity`: the rotation-error sensitivity study.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use e3pose_lab::sensitivity::{self, SensitivityConfig};
use e3pose_server::cli::{BackendChoice, init_logging, load_model, progress_bar};

#[derive(clap::Args, Debug)]
pub struct Args {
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
    #[arg(long, default_value_t = sensitivity::DEFAULT_BASE_SEED)]
    seed: u64,
    #[arg(long, value_enum, default_value = "cpu")]
    backend: BackendChoice,
    /// Voxel sizes (mm) of the voxel-size study, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = sensitivity::VOXEL_SIZES_MM)]
    voxel_mm: Vec<f64>,
    /// Equal bins of the rotation angle (0–180°) of the orientation study.
    #[arg(long, default_value_t = sensitivity::ORIENTATION_BINS)]
    orientation_bins: usize,
    /// Lesion diameters (mm; 0 = none) of the lesion study, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = sensitivity::LESION_SIZES_MM)]
    lesion_mm: Vec<f64>,
    /// Run nothing: draw the three figures again from an earlier run's
    /// sensitivity.json into --out (its JSON and markdown are left alone).
    #[arg(long)]
    replot: Option<PathBuf>,
}

impl Args {
    pub fn run(self) -> anyhow::Result<ExitCode> {
        init_logging("text", "warn");
        if let Some(json) = &self.replot {
            let written = sensitivity::replot(json, &self.out)
                .with_context(|| format!("replotting {}", json.display()))?;
            let mut text = String::new();
            for w in &written {
                text.push_str(&format!("wrote {}\n", w.display()));
            }
            use std::io::Write;
            std::io::stdout().write_all(text.as_bytes())?;
            return Ok(ExitCode::SUCCESS);
        }
        let config = SensitivityConfig {
            per_point: self.per_point,
            base_seed: self.seed,
            voxel_sizes_mm: self.voxel_mm,
            orientation_bins: self.orientation_bins,
            lesion_sizes_mm: self.lesion_mm,
            ..Default::default()
        };
        // Refuse bad parameters before the model loads.
        config.validate()?;
        let model = load_model(&self.model, self.backend)?;
        let landmark_model = self
            .landmark_model
            .map(|dir| load_model(&dir, self.backend).context("loading --landmark-model"))
            .transpose()?;
        let eye_stage = self
            .eye_stage
            .map(|dir| {
                e3pose_kernels::EyeStage::load(&dir)
                    .with_context(|| format!("loading --eye-stage {}", dir.display()))
            })
            .transpose()?;
        let bar = progress_bar(
            (config.points().len() * config.per_point) as u64,
            "sensitivity {bar:30} {pos}/{len} navigators, {elapsed} (eta {eta})  {msg}",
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
        let report = sensitivity::run(
            &model,
            landmark_model.as_ref(),
            eye_stage.as_ref(),
            &config,
            &mut on_navigator,
        )?;
        bar.finish_and_clear();
        let written = sensitivity::write_outputs(&report, &self.out)?;
        let mut text = sensitivity::markdown(&report);
        text.push('\n');
        for w in &written {
            text.push_str(&format!("wrote {}\n", w.display()));
        }
        use std::io::Write;
        std::io::stdout().write_all(text.as_bytes())?;
        Ok(ExitCode::SUCCESS)
    }
}
