//! `e3pose estimate`: NIfTI navigators in, poses out (JSON or CSV).

use std::path::{Path, PathBuf};

use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Matrix4, Rotation3};
use e3pose_core::nifti;
use e3pose_kernels::Backend;
use serde::Serialize;

use e3pose_engine::confidence::Confidence;
use e3pose_engine::eye_stage::EyeSegmenter;
use e3pose_engine::model::Model;
use e3pose_engine::pipeline::{
    PoseEstimate, StageTimings, estimate_pose_with_eyes, pose_in_voxels,
};
use e3pose_engine::prescription::ReplyStatus;
use e3pose_engine::safety::{SafetyLimits, implausibilities};

/// One input's result, as written out.
#[derive(Debug, Clone, Serialize)]
pub struct EstimateRecord {
    pub file: String,
    /// OK, LOW_CONFIDENCE or ERROR.
    pub status: ReplyStatus,
    pub reason: String,
    pub model_id: String,
    /// Head frame → world (LPS mm), row-major 4×4.
    pub pose_world: Option<[[f64; 4]; 4]>,
    /// Head frame (mm) → the input's voxel indices, row-major 4×4.
    pub pose_voxel: Option<[[f64; 4]; 4]>,
    /// Rotation angle from the scanner axes, degrees (a quick read of the orientation).
    pub rotation_angle_deg: Option<f64>,
    pub brain_centre_lps_mm: Option<[f64; 3]>,
    pub brain_volume_ml: Option<f64>,
    pub axis_norms: Option<[f64; 3]>,
    /// The confidence signals and, with a calibrated bundle, the miss probabilities.
    pub confidence: Option<Confidence>,
    /// The eye stage whose eyes the eye signals come from (absent: the pose
    /// U-Net's own eye posterior).
    pub eye_stage: Option<String>,
    pub timings_ms: Option<Timings>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timings {
    pub read: f64,
    pub preprocess: f64,
    pub segment: f64,
    pub crop: f64,
    pub rotate: f64,
    pub confidence: f64,
    pub total: f64,
}

fn rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// Estimates the pose in one file; failures become an ERROR record.
pub fn estimate_file(
    backend: &mut dyn Backend,
    eye_stage: Option<&mut EyeSegmenter>,
    model: &Model,
    limits: &SafetyLimits,
    path: &Path,
) -> EstimateRecord {
    let mut rec = EstimateRecord {
        file: path.display().to_string(),
        status: ReplyStatus::Error,
        reason: String::new(),
        model_id: model.id.clone(),
        pose_world: None,
        pose_voxel: None,
        rotation_angle_deg: None,
        brain_centre_lps_mm: None,
        brain_volume_ml: None,
        axis_norms: None,
        confidence: None,
        eye_stage: eye_stage.as_ref().map(|s| s.model_id().to_owned()),
        timings_ms: None,
    };
    let t0 = std::time::Instant::now();
    let volume = match nifti::read_volume(path) {
        Ok(v) => v,
        Err(e) => {
            rec.reason = e.to_string();
            return rec;
        }
    };
    let read_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut stages = StageTimings::default();
    match estimate_pose_with_eyes(backend, eye_stage, &model.preprocess, &volume, &mut stages) {
        Ok(est) => fill(&mut rec, &est, &volume, limits, read_ms),
        Err(e) => rec.reason = e.to_string(),
    }
    // A failed estimate still says where its time went.
    rec.timings_ms = Some(timings_ms(&stages, read_ms));
    rec
}

fn timings_ms(tm: &StageTimings, read_ms: f64) -> Timings {
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    Timings {
        read: read_ms,
        preprocess: ms(tm.preprocess),
        segment: ms(tm.segment),
        crop: ms(tm.crop),
        rotate: ms(tm.rotate),
        confidence: ms(tm.confidence),
        total: read_ms + ms(tm.total),
    }
}

fn fill(
    rec: &mut EstimateRecord,
    est: &PoseEstimate,
    volume: &e3pose_core::Volume,
    limits: &SafetyLimits,
    read_ms: f64,
) {
    let why = implausibilities(limits, est);
    rec.status = if why.is_empty() {
        ReplyStatus::Ok
    } else {
        ReplyStatus::LowConfidence
    };
    rec.reason = why.join("; ");
    rec.pose_world = Some(rows(&est.pose.to_matrix()));
    rec.pose_voxel = Some(rows(&pose_in_voxels(volume, &est.pose)));
    rec.rotation_angle_deg =
        Some(rotation_error(&est.pose.rotation, &Rotation3::identity()).to_degrees());
    let t = est.pose.translation;
    rec.brain_centre_lps_mm = Some([t.x, t.y, t.z]);
    rec.brain_volume_ml = Some(est.brain_volume_ml);
    rec.axis_norms = Some(est.axes.norms);
    rec.confidence = Some(est.confidence);
    rec.timings_ms = Some(timings_ms(&est.timings, read_ms));
}

/// CSV header matching [`csv_row`].
pub const CSV_HEADER: &str = "file,status,model_id,r00,r01,r02,r10,r11,r12,r20,r21,r22,tx_mm,ty_mm,tz_mm,brain_volume_ml,total_ms,reason";

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

pub fn csv_row(r: &EstimateRecord) -> String {
    let mut f: Vec<String> = vec![
        csv_field(&r.file),
        r.status.name().to_string(),
        csv_field(&r.model_id),
    ];
    match r.pose_world {
        Some(m) => {
            for row in m.iter().take(3) {
                f.extend(row.iter().take(3).map(|v| format!("{v:.9}")));
            }
            f.extend((0..3).map(|i| format!("{:.4}", m[i][3])));
        }
        None => f.extend(std::iter::repeat_n(String::new(), 12)),
    }
    f.push(
        r.brain_volume_ml
            .map(|v| format!("{v:.2}"))
            .unwrap_or_default(),
    );
    f.push(
        r.timings_ms
            .map(|t| format!("{:.2}", t.total))
            .unwrap_or_default(),
    );
    f.push(csv_field(&r.reason));
    f.join(",")
}

/// Inputs, expanded: directories contribute their `.nii`/`.nii.gz` files in name order.
pub fn expand_inputs(inputs: &[PathBuf]) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    let n = f.to_string_lossy();
                    n.ends_with(".nii") || n.ends_with(".nii.gz")
                })
                .collect();
            files.sort();
            out.extend(files);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}
