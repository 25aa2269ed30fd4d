//! `e3pose bench`: the whole pipeline's latency on this machine, per stage;
//! with a calibrated bundle, interleaved with the same pipeline without its
//! confidence views, so the confidence's cost is a ratio from one run.

use std::time::Duration;

use e3pose_core::Volume;
use e3pose_kernels::Backend;
use serde::Serialize;

use e3pose_engine::model::Model;
use e3pose_engine::pipeline::{PreprocessConfig, StageTimings, estimate_pose_with_eyes};

#[derive(Debug, Clone, Serialize)]
pub struct StageSummary {
    pub stage: &'static str,
    pub min_ms: f64,
    pub median_ms: f64,
    pub max_ms: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub model_id: String,
    pub backend: String,
    pub reps: usize,
    pub failures: usize,
    /// The pipeline as the bundle configures it (with its confidence views).
    pub stages: Vec<StageSummary>,
    /// Confidence views run per navigator in `stages`.
    pub views: usize,
    /// The eye stage run per navigator in `stages`, if any.
    pub eye_stage: Option<String>,
    /// The same pipeline without confidence views and eye stage, interleaved
    /// rep by rep (absent when the bundle runs neither).
    pub stages_without_confidence: Option<Vec<StageSummary>>,
    /// Median total with confidence over the median total without.
    pub confidence_cost_ratio: Option<f64>,
}

fn summarise(stage: &'static str, mut v: Vec<f64>) -> StageSummary {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let median = if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    };
    StageSummary {
        stage,
        min_ms: v.first().copied().unwrap_or(f64::NAN),
        median_ms: median,
        max_ms: v.last().copied().unwrap_or(f64::NAN),
    }
}

/// Runs `warmup` untimed and `reps` timed pipeline passes on `volume`; a
/// bundle with confidence views or an eye stage also runs each rep without
/// them (and without the calibration), interleaved.
pub fn run(
    backend: &mut dyn Backend,
    model: &Model,
    volume: &Volume,
    warmup: usize,
    reps: usize,
) -> BenchReport {
    let with = &model.preprocess;
    let mut eyes = model.eye_segmenter();
    let without = (with.views > 0 || eyes.is_some()).then(|| PreprocessConfig {
        views: 0,
        calibration: None,
        ..with.clone()
    });
    let mut pass = |backend: &mut dyn Backend, confident: bool| {
        let mut timings = StageTimings::default();
        match (confident, &without) {
            (false, Some(w)) => estimate_pose_with_eyes(backend, None, w, volume, &mut timings),
            _ => estimate_pose_with_eyes(backend, eyes.as_mut(), with, volume, &mut timings),
        }
    };
    for _ in 0..warmup {
        let _ = pass(backend, true);
        if without.is_some() {
            let _ = pass(backend, false);
        }
    }
    let (mut timed, mut timed_without) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    let mut failures = 0;
    for _ in 0..reps {
        let runs = std::iter::once((true, &mut timed))
            .chain(without.is_some().then_some((false, &mut timed_without)));
        for (confident, into) in runs {
            match pass(backend, confident) {
                Ok(est) => into.push(est.timings),
                Err(e) => {
                    failures += 1;
                    tracing::warn!(error = %e, "pipeline failed during bench");
                }
            }
        }
    }
    let stages = summaries(&timed);
    let stages_without = without.is_some().then(|| summaries(&timed_without));
    let total = |s: &[StageSummary]| s.iter().find(|x| x.stage == "total").map(|x| x.median_ms);
    let ratio = stages_without
        .as_deref()
        .and_then(|w| Some(total(&stages)? / total(w)?));
    BenchReport {
        model_id: model.id.clone(),
        backend: backend.describe(),
        reps,
        failures,
        stages,
        views: with.views,
        eye_stage: model.eye_stage.as_ref().map(|s| s.model_id().to_owned()),
        stages_without_confidence: stages_without,
        confidence_cost_ratio: ratio,
    }
}

fn summaries(timings: &[StageTimings]) -> Vec<StageSummary> {
    let ms = |f: fn(&StageTimings) -> Duration| {
        timings
            .iter()
            .map(|t| f(t).as_secs_f64() * 1e3)
            .collect::<Vec<_>>()
    };
    vec![
        summarise("preprocess", ms(|t| t.preprocess)),
        summarise("segment", ms(|t| t.segment)),
        summarise("crop", ms(|t| t.crop)),
        summarise("rotate", ms(|t| t.rotate)),
        summarise("confidence", ms(|t| t.confidence)),
        summarise("total", ms(|t| t.total)),
    ]
}
