//! One navigator's trip through E(3)-Pose: preprocess, segment, centre of
//! mass, crop, equivariant rotation, pose. Pure computation on a backend;
//! no I/O and no async, so the server runs it on its worker threads.

use std::time::{Duration, Instant};

use e3pose_core::axes::{AxisError, AxisEstimate, RotationRule, rotation_by_rule};
use e3pose_core::mask::Mask;
use e3pose_core::nalgebra::{Matrix3, Matrix4, Vector3};
use e3pose_core::{Connectivity, Grid, Pose, Volume, VolumeError};
use e3pose_kernels::{Backend, KernelError};
use ndarray::Axis;
use serde::Serialize;
use thiserror::Error;

use crate::confidence::{
    BrainShape, Calibration, Confidence, EYE_SOFT_THRESHOLD, EyeEvidence, Signals, ViewEstimate,
    view_rotation,
};
use crate::eye_stage::{EyeSegmenter, EyeStageError};

/// Preprocessing parameters; they travel with the model bundle.
#[derive(Debug, Clone, PartialEq)]
pub struct PreprocessConfig {
    /// Grid the U-Net runs on (voxels) and its isotropic spacing (mm).
    pub unet_dims: [usize; 3],
    pub unet_spacing_mm: f64,
    /// Brain posterior threshold (the method uses 0.9) and eyes (0.8); a
    /// voxel belongs to a class when its posterior exceeds the threshold.
    pub brain_threshold: f32,
    pub eye_threshold: f32,
    /// Connectivity of the kept brain component.
    pub connectivity: Connectivity,
    /// The brain's share of the rotation crop's side (0.6 in the method).
    pub crop_fraction: f64,
    /// Side of the cubic E3CNN input (64 for the paper model).
    pub e3cnn_size: usize,
    /// How the network's three axes become a rotation.
    pub rotation_rule: RotationRule,
    /// Rotated E3CNN views run for the confidence signals (the calibration's
    /// count when the bundle has one; 0 runs none).
    pub views: usize,
    /// The bundle's confidence calibration, if it has one.
    pub calibration: Option<Calibration>,
}

/// Sanity limits on what the pipeline accepts as input.
pub const MAX_AXIS_SKEW: f64 = 1e-3;

#[derive(Debug, Error)]
pub enum PipelineError {
    #[error("navigator voxel axes are not orthogonal (skew {0:.2e}); an MRI volume's must be")]
    SkewedAxes(f64),
    #[error("no brain found: no voxel reached the brain threshold {0}")]
    NoBrain(f32),
    #[error("network failed: {0}")]
    Network(#[from] KernelError),
    #[error("rotation could not be recovered: {0}")]
    Axes(#[from] AxisError),
    #[error("invalid geometry: {0}")]
    Geometry(#[from] VolumeError),
    #[error("eye stage failed: {0}")]
    EyeStage(#[from] EyeStageError),
    #[error("network input grid {backend:?} differs from the preprocessing grid {config:?}")]
    GridMismatch {
        backend: [usize; 3],
        config: [usize; 3],
    },
}

/// Wall time of each stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    pub preprocess: Duration,
    pub segment: Duration,
    pub crop: Duration,
    pub rotate: Duration,
    /// The rotated views and the confidence model.
    pub confidence: Duration,
    pub total: Duration,
}

/// What the pipeline learnt from one navigator.
#[derive(Debug, Clone)]
pub struct PoseEstimate {
    /// Head frame → world (LPS mm).
    pub pose: Pose,
    /// Brain voxels kept (largest component) on the U-Net grid, and their volume.
    pub brain_voxels: usize,
    pub brain_volume_ml: f64,
    /// Eye voxels above the eye threshold on the U-Net grid, and their mask
    /// (all of them, no component selection: the landmark baseline of
    /// `e3pose sensitivity` splits it into two eyes itself).
    pub eye_voxels: usize,
    pub eye_mask: Mask,
    /// Rotation recovery diagnostics (raw output norms, sign flip, residual).
    pub axes: AxisEstimate,
    /// Grid of the U-Net input and the brain mask on it.
    pub unet_grid: Grid,
    pub brain_mask: Mask,
    /// Grid of the E3CNN crop.
    pub crop_grid: Grid,
    /// The confidence signals and, with a calibration, the miss probabilities.
    pub confidence: Confidence,
    pub timings: StageTimings,
}

/// Runs the whole method on one volume, without an eye stage: the pose is
/// the same, but a model whose calibration names an eye stage gets its eye
/// signals from the U-Net instead. What answers a scanner (the workers,
/// replay, `estimate`, `check`, `bench`) calls [`estimate_pose_with_eyes`]
/// with `Model::eye_segmenter`.
pub fn estimate_pose(
    backend: &mut dyn Backend,
    config: &PreprocessConfig,
    volume: &Volume,
) -> Result<PoseEstimate, PipelineError> {
    let mut timings = StageTimings::default();
    estimate_pose_timed(backend, config, volume, &mut timings)
}

/// [`estimate_pose`], with the time of every stage that ran written to
/// `timings` as it finishes, so a failed estimate still says where its time
/// went (a "no brain found" has its preprocess and segment times; `total`
/// is the time until the failure).
pub fn estimate_pose_timed(
    backend: &mut dyn Backend,
    config: &PreprocessConfig,
    volume: &Volume,
    timings: &mut StageTimings,
) -> Result<PoseEstimate, PipelineError> {
    estimate_pose_with_eyes(backend, None, config, volume, timings)
}

/// [`estimate_pose_timed`], with the eye stage (when given) looking for the
/// eyes at its finer resolution about the brain centre for the confidence's
/// eye signal, in place of the pose U-Net's own eye posterior.
pub fn estimate_pose_with_eyes(
    backend: &mut dyn Backend,
    eye_stage: Option<&mut EyeSegmenter>,
    config: &PreprocessConfig,
    volume: &Volume,
    timings: &mut StageTimings,
) -> Result<PoseEstimate, PipelineError> {
    let t0 = Instant::now();
    *timings = StageTimings::default();
    let result = run_stages(backend, eye_stage, config, volume, t0, timings);
    timings.total = t0.elapsed();
    result.map(|mut est| {
        est.timings = *timings;
        est
    })
}

fn run_stages(
    backend: &mut dyn Backend,
    eye_stage: Option<&mut EyeSegmenter>,
    config: &PreprocessConfig,
    volume: &Volume,
    t0: Instant,
    timings: &mut StageTimings,
) -> Result<PoseEstimate, PipelineError> {
    if backend.unet_input_dims() != config.unet_dims {
        return Err(PipelineError::GridMismatch {
            backend: backend.unet_input_dims(),
            config: config.unet_dims,
        });
    }
    let skew = volume.grid().axis_skew();
    if skew > MAX_AXIS_SKEW {
        return Err(PipelineError::SkewedAxes(skew));
    }
    let direction = volume.direction();

    // 1. Intensities to [0, 1], resample onto the U-Net grid about the FOV
    //    centre (this is the method's resample + crop/pad), rescale again.
    let normalised = normalised(volume);
    let unet_grid = Grid::centred(
        config.unet_dims,
        &direction,
        [config.unet_spacing_mm; 3],
        volume.grid().centre(),
    )?;
    let unet_input = unit_resample(&normalised, &unet_grid);
    let t1 = Instant::now();
    timings.preprocess = t1 - t0;

    // 2. Segment; brain = posterior ≥ threshold, largest 6-connected component.
    let seg = backend.segment(unet_input.data());
    timings.segment = t1.elapsed();
    let seg = seg?;
    let brain_p = seg.probabilities.index_axis(Axis(0), 1);
    let brain_mask = Mask::new(brain_p.mapv(|p| p > config.brain_threshold))
        .largest_component_with(config.connectivity);
    let eye_mask = Mask::new(
        seg.probabilities
            .index_axis(Axis(0), 2)
            .mapv(|p| p > config.eye_threshold),
    );
    let eye_voxels = eye_mask.count();
    let unet_eyes = eye_evidence(&seg.probabilities.index_axis(Axis(0), 2), &unet_grid);
    let found = (
        brain_mask.centre_of_mass_world(&unet_grid),
        brain_mask.bounding_box(),
    );
    let t2 = Instant::now();
    timings.segment = t2 - t1;
    let (Some(com), Some(bbox)) = found else {
        return Err(PipelineError::NoBrain(config.brain_threshold));
    };
    let brain_voxels = brain_mask.count();
    let brain_volume_ml = brain_voxels as f64 * config.unet_spacing_mm.powi(3) / 1000.0;

    // 3. A cube about the brain, the brain filling `crop_fraction` of its side,
    //    resampled from the full-resolution normalised volume.
    let extent_mm = bbox.extent().iter().sum::<usize>() as f64 / 3.0 * config.unet_spacing_mm;
    let side_mm = extent_mm / config.crop_fraction;
    let n = config.e3cnn_size;
    let crop_grid = Grid::centred([n; 3], &direction, [side_mm / n as f64; 3], com)?;
    let crop = unit_resample(&normalised, &crop_grid);
    let t3 = Instant::now();
    timings.crop = t3 - t2;

    // 4. Equivariant CNN. Its vectors live in the crop's tensor axes; the
    //    crop's direction cosines take them to world.
    let raw = backend.rotation_axes(crop.data());
    timings.rotate = t3.elapsed();
    let raw = raw?;
    let axes = world_axes(config.rotation_rule, &crop_grid.direction(), &raw);
    let t4 = Instant::now();
    timings.rotate = t4 - t3;
    let axes = axes?;

    // 5. Confidence: the same crop seen under rotations between the cube's
    //    symmetries, and where the eyes are against where the pose puts them.
    let mut views = Vec::with_capacity(config.views);
    for k in 0..config.views {
        let direction = crop_grid.direction() * view_rotation(k).matrix();
        let grid = Grid::centred([n; 3], &direction, [side_mm / n as f64; 3], com)?;
        let input = unit_resample(&normalised, &grid);
        let raw = backend.rotation_axes(input.data())?;
        // A view whose axes cannot be recovered has found no head at all:
        // it counts as a half-turn away, the widest disagreement.
        let view = match world_axes(config.rotation_rule, &direction, &raw) {
            Ok(a) => ViewEstimate {
                rotation: a.rotation,
                min_vector_norm: a.norms[1].min(a.norms[2]),
            },
            Err(_) => ViewEstimate {
                rotation: axes.rotation
                    * e3pose_core::nalgebra::Rotation3::from_axis_angle(
                        &Vector3::z_axis(),
                        std::f64::consts::PI,
                    ),
                min_vector_norm: 0.0,
            },
        };
        views.push(view);
    }
    let eyes = match eye_stage {
        Some(stage) => stage_eye_evidence(stage.segment_normalised(&normalised, com)?),
        None => unet_eyes,
    };
    let signals = Signals::new(
        &axes.rotation,
        axes.norms,
        axes.orthogonality_residual,
        &views,
        &com,
        eyes,
        brain_volume_ml,
        brain_shape(&brain_mask, &unet_grid),
    );
    let confidence = match &config.calibration {
        Some(cal) => cal.assess(signals),
        None => Confidence::uncalibrated(signals),
    };
    let t5 = Instant::now();
    timings.confidence = t5 - t4;

    Ok(PoseEstimate {
        pose: Pose::new(axes.rotation, com.coords),
        brain_voxels,
        brain_volume_ml,
        eye_voxels,
        eye_mask,
        axes,
        unet_grid,
        brain_mask,
        crop_grid,
        confidence,
        timings: StageTimings {
            total: t5 - t0,
            ..*timings
        },
    })
}

/// The eyes' posterior-weighted centre over [`EYE_SOFT_THRESHOLD`] on the
/// U-Net grid, in world coordinates, and the summed posterior.
fn eye_evidence(p: &ndarray::ArrayView3<f32>, grid: &Grid) -> Option<EyeEvidence> {
    let (mut mass, mut sum) = (0.0f64, Vector3::zeros());
    for ((i, j, k), &v) in p.indexed_iter() {
        if v > EYE_SOFT_THRESHOLD {
            let w = f64::from(v);
            mass += w;
            sum += w * Vector3::new(i as f64, j as f64, k as f64);
        }
    }
    (mass > 0.0).then(|| EyeEvidence {
        centre: grid.voxel_to_world(e3pose_core::nalgebra::Point3::from(sum / mass)),
        mass,
    })
}

/// The eye stage's two-eye mask as evidence: its centre (world) and its
/// voxel count.
fn stage_eye_evidence(found: crate::eye_stage::EyeStageOutput) -> Option<EyeEvidence> {
    let mass = found.eyes.count() as f64;
    found
        .eyes
        .centre_of_mass_world(&found.grid)
        .map(|centre| EyeEvidence { centre, mass })
}

/// The principal axes of the brain mask's voxels in world coordinates.
fn brain_shape(mask: &Mask, grid: &Grid) -> Option<BrainShape> {
    let mut n = 0.0;
    let mut sum = Vector3::zeros();
    let mut outer = Matrix3::zeros();
    for ((i, j, k), &b) in mask.bits().indexed_iter() {
        if b {
            let p = grid
                .voxel_to_world(e3pose_core::nalgebra::Point3::new(
                    i as f64, j as f64, k as f64,
                ))
                .coords;
            n += 1.0;
            sum += p;
            outer += p * p.transpose();
        }
    }
    if n < 4.0 {
        return None;
    }
    let mean = sum / n;
    let cov = outer / n - mean * mean.transpose();
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (largest, middle) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
    (middle > 0.0 && largest.is_finite()).then(|| BrainShape {
        long_axis: eig.eigenvectors.column(order[0]).into_owned(),
        elongation: (largest / middle).sqrt(),
    })
}

/// The network's axes, which live in a crop's tensor axes, taken to world by
/// the crop's direction cosines and made a rotation by `rule`.
fn world_axes(
    rule: RotationRule,
    crop_direction: &Matrix3<f64>,
    raw: &e3pose_kernels::RawAxes,
) -> Result<AxisEstimate, AxisError> {
    let to_world = |v: [f32; 3]| -> Vector3<f64> {
        crop_direction * Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
    };
    rotation_by_rule(
        rule,
        to_world(raw.e_x),
        to_world(raw.e_y),
        to_world(raw.e_z),
    )
}

/// The volume min-max scaled to [0, 1]: what every network input is cut from.
pub fn normalised(volume: &Volume) -> Volume {
    let mut v = volume.clone();
    v.rescale_unit();
    v
}

/// A network input: the normalised volume resampled onto `grid` (antialiased,
/// 0 outside) and scaled to [0, 1] again (`train/BUNDLE.md` §3).
pub fn unit_resample(normalised: &Volume, grid: &Grid) -> Volume {
    let mut out = normalised.resample_antialiased(grid, 0.0);
    out.rescale_unit();
    out
}

/// The pose in voxel terms: head frame (mm) → the input volume's voxel indices.
pub fn pose_in_voxels(volume: &Volume, pose: &Pose) -> Matrix4<f64> {
    volume.grid().inverse_affine() * pose.to_matrix()
}
