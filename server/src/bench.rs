//! `e3pose bench`: the whole pipeline's latency on this machine, per stage.

use std::time::Duration;

use e3pose_core::Volume;
use e3pose_kernels::Backend;
use serde::Serialize;

use crate::model::Model;
use crate::pipeline::{StageTimings, estimate_pose};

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
    pub stages: Vec<StageSummary>,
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

/// Runs `warmup` untimed and `reps` timed pipeline passes on `volume`.
pub fn run(
    backend: &mut dyn Backend,
    model: &Model,
    volume: &Volume,
    warmup: usize,
    reps: usize,
) -> BenchReport {
    for _ in 0..warmup {
        let _ = estimate_pose(backend, &model.preprocess, volume);
    }
    let mut timings: Vec<StageTimings> = Vec::with_capacity(reps);
    let mut failures = 0;
    for _ in 0..reps {
        match estimate_pose(backend, &model.preprocess, volume) {
            Ok(est) => timings.push(est.timings),
            Err(e) => {
                failures += 1;
                tracing::warn!(error = %e, "pipeline failed during bench");
            }
        }
    }
    let ms = |f: fn(&StageTimings) -> Duration| {
        timings
            .iter()
            .map(|t| f(t).as_secs_f64() * 1e3)
            .collect::<Vec<_>>()
    };
    BenchReport {
        model_id: model.id.clone(),
        backend: backend.describe(),
        reps,
        failures,
        stages: vec![
            summarise("preprocess", ms(|t| t.preprocess)),
            summarise("segment", ms(|t| t.segment)),
            summarise("crop", ms(|t| t.crop)),
            summarise("rotate", ms(|t| t.rotate)),
            summarise("total", ms(|t| t.total)),
        ],
    }
}
