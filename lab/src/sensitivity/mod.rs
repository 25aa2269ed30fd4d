//! `e3pose-lab sensitivity`: rotation error against voxel size (with and without
//! the spin-history artifact), against the initial head orientation and
//! against the size of an asymmetric lesion, for E(3)-Pose and three
//! baselines, all on the same simulated navigators.
//!
//! It runs the pipeline in-process, because the landmark baseline needs the
//! U-Net's eye mask, which never travels over the wire; so it lives in the
//! lab, which links both the engine and the simulator.
//!
//! # Navigators
//! Case n (0 ≤ n < `per_point`) is one test phantom, seed `base_seed + n`
//! (default 800000: training used the hashed `derive_seed(1, i, 1)` seeds of
//! `e3pose-sim dataset --seed 1`, the held-out set `--seed 424242`, the study
//! 700000 + n; see [`training_phantom_seeds`] and its test), GA spread evenly
//! over [`GA_RANGE_WEEKS`], at its rest pose (a plausible position in the
//! uterus, orientation spread over SO(3)). Every point of a study images the
//! same cases with the same FOV jitter, bias field, noise seed and previous
//! slice, so the curves are paired: only the studied parameter changes.
//! A navigator is the default 324×324×120 mm FOV, axes along the scanner's
//! (LPS), centred on the true head centre plus N(0, 8 mm) per axis, SNR 15,
//! a random order-3 bias field (coefficients ≤ 0.3) and, "with artifact",
//! the spin-history band of the previous slice: a 3 mm slice of the case's
//! standard orientation (sagittal, coronal, axial by n mod 3) in the head
//! frame, offset up to ±0.4 of the half BPD, Δt = 2 s before the navigator
//! (slice 1 s after the previous navigator, TR 3 s), T1 = 4 s, so α = 0.61.
//!
//! # Studies
//! 1. voxel size 3–8 mm, each with and without the spin-history band;
//! 2. initial orientation: uniform SO(3) samples (rejection-sampled into
//!    equal quotas per bin) binned by their angle from the canonical
//!    orientation (head axes along the scanner axes, R = I), at 6 mm with
//!    the band; the head sits at the case's rest position;
//! 3. asymmetric lesion 0–70 mm (a cyst for even n, a haemorrhage for odd,
//!    side at random) at 6 mm with the band; lesions may cross the midline
//!    ([`LesionSpec::beyond_hemisphere`]) and are capped at 0.9 of the
//!    cerebrum's A–P semi-axis, so the effective size is reported too.
//!
//! # Methods
//! - `e3pose`: the full pipeline with the given model, in-process;
//! - `motion_blind`: the pose of the stack's reference navigator kept for
//!   every slice. The case's navigator is slice k of a [`STACK_SLICES`]-slice
//!   stack (k uniform in 1..STACK_SLICES), one navigator per TR of 3 s; the
//!   head moved under [`MotionModel::default`] for those k TRs. Its error is
//!   the angle of that motion, which the model (rotations compose as
//!   ΔR·R) makes independent of the absolute pose and of the image;
//! - `landmark_unet`: [`landmark::landmark_pose`] on the pipeline's own brain
//!   mask and eye mask (U-Net grid, thresholds of the bundle). A second
//!   bundle (`--landmark-model`) may supply these masks instead; E(3)-Pose
//!   still runs on `model`. The shipped U-Net's eye class is empty at 6 mm,
//!   so an eye stage (`--eye-stage`, [`eye_stage`]) may supply the eye mask:
//!   a second U-Net on a fine crop about that brain mask's centre of mass;
//! - `landmark_oracle`: the same on the simulator's true labels on the
//!   navigator grid (the method's best case).
//!
//! The error is the geodesic angle between estimated and true rotation (°).
//! A failure (the pipeline refuses or finds no brain; fewer than two eye
//! clusters) is counted per point, never dropped silently; mean ± sd and
//! median are over the navigators that gave a rotation.

pub mod landmark;

use std::path::{Path, PathBuf};
use std::time::Instant;

use e3pose_client_sim::chart::{self, Line, LineChart};
use e3pose_client_sim::phantom::{LABEL_BRAIN, LABEL_EYES};
use e3pose_client_sim::rng::{derive_seed, normal, rng_from_seed, uniform, uniform_rotation};
use e3pose_client_sim::stats::{mean_sd, percentile};
use e3pose_client_sim::{
    Acquisition, ArtifactSpec, BiasField, LesionKind, LesionSpec, MotionModel, NavigatorSpec,
    Phantom, PhantomOptions, RenderOptions, SimError, SpinHistory, acquire,
};
use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Point3, Rotation3, Vector3};
use e3pose_core::{Mask, Orientation, Plane, Pose};
use e3pose_kernels::{EyeStage, KernelError};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use e3pose_engine::eye_stage;
use e3pose_engine::model::Model;
use e3pose_engine::pipeline::estimate_pose;

/// Default first phantom seed (cases use `base_seed + n`).
pub const DEFAULT_BASE_SEED: u64 = 800_000;
pub const GA_RANGE_WEEKS: (f64, f64) = (20.0, 38.0);
pub const VOXEL_SIZES_MM: [f64; 6] = [3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
pub const LESION_SIZES_MM: [f64; 8] = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0];
pub const ORIENTATION_BINS: usize = 6;
/// Voxel size of the orientation and lesion studies.
pub const STUDY_VOXEL_MM: f64 = 6.0;
pub const SNR: f64 = 15.0;
pub const BIAS_MAX_COEFFICIENT: f64 = 0.3;
pub const FOV_JITTER_MM: f64 = 8.0;
pub const PREVIOUS_SLICE_MM: f64 = 3.0;
pub const SPIN_HISTORY_DT_S: f64 = 2.0;
pub const T1_S: f64 = 4.0;
/// Slices (one navigator each) of the motion-blind baseline's stack.
pub const STACK_SLICES: usize = 30;
/// Most uniform SO(3) draws the orientation quotas may take.
const MAX_ORIENTATION_DRAWS: usize = 50_000_000;

/// The methods, in report order.
pub const METHODS: [&str; 4] = ["e3pose", "motion_blind", "landmark_unet", "landmark_oracle"];

#[derive(Debug, Error)]
pub enum SensitivityError {
    #[error("invalid sensitivity parameter {name}: {reason}")]
    Param { name: &'static str, reason: String },
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("building the backend: {0}")]
    Backend(#[from] KernelError),
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("encoding the report: {0}")]
    Json(#[from] serde_json::Error),
    #[error("orientation bin {bin} got {got} of {want} samples in {draws} uniform draws")]
    OrientationQuota {
        bin: usize,
        got: usize,
        want: usize,
        draws: usize,
    },
}

fn param(name: &'static str, reason: impl Into<String>) -> SensitivityError {
    SensitivityError::Param {
        name,
        reason: reason.into(),
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct SensitivityConfig {
    /// Navigators (cases) per point.
    pub per_point: usize,
    pub base_seed: u64,
    pub voxel_sizes_mm: Vec<f64>,
    pub orientation_bins: usize,
    pub lesion_sizes_mm: Vec<f64>,
    pub motion: MotionModel,
}

impl Default for SensitivityConfig {
    fn default() -> Self {
        Self {
            per_point: 20,
            base_seed: DEFAULT_BASE_SEED,
            voxel_sizes_mm: VOXEL_SIZES_MM.to_vec(),
            orientation_bins: ORIENTATION_BINS,
            lesion_sizes_mm: LESION_SIZES_MM.to_vec(),
            motion: MotionModel::default(),
        }
    }
}

impl SensitivityConfig {
    pub fn validate(&self) -> Result<(), SensitivityError> {
        if self.per_point == 0 || self.per_point > 10_000 {
            return Err(param(
                "per-point",
                format!("{} is not in 1..=10000", self.per_point),
            ));
        }
        if self.base_seed.checked_add(self.per_point as u64).is_none() {
            return Err(param(
                "seed",
                format!("{} + per-point overflows 64 bits", self.base_seed),
            ));
        }
        if self.voxel_sizes_mm.is_empty()
            || self
                .voxel_sizes_mm
                .iter()
                .any(|v| !(v.is_finite() && (1.0..=12.0).contains(v)))
        {
            return Err(param(
                "voxel sizes",
                format!(
                    "{:?}: need at least one, each in 1..=12 mm",
                    self.voxel_sizes_mm
                ),
            ));
        }
        if self.orientation_bins == 0 || self.orientation_bins > 36 {
            return Err(param(
                "orientation bins",
                format!("{} is not in 1..=36", self.orientation_bins),
            ));
        }
        if self.lesion_sizes_mm.is_empty()
            || self
                .lesion_sizes_mm
                .iter()
                .any(|v| !(v.is_finite() && (0.0..=80.0).contains(v)) || (*v > 0.0 && *v < 0.5))
        {
            return Err(param(
                "lesion sizes",
                format!(
                    "{:?}: need at least one, each 0 (none) or in 0.5..=80 mm",
                    self.lesion_sizes_mm
                ),
            ));
        }
        self.motion.validate()?;
        Ok(())
    }

    /// Gestational age of case `n`.
    pub fn ga_of(&self, n: usize) -> f64 {
        let (lo, hi) = GA_RANGE_WEEKS;
        if self.per_point <= 1 {
            return 0.5 * (lo + hi);
        }
        lo + (hi - lo) * n as f64 / (self.per_point - 1) as f64
    }

    /// Every point of the three studies, in report order.
    pub fn points(&self) -> Vec<Point> {
        let mut v = Vec::new();
        for &mm in &self.voxel_sizes_mm {
            for spin in [false, true] {
                v.push(Point {
                    study: Study::VoxelSize,
                    voxel_mm: mm,
                    spin_history: spin,
                    orientation_bin: None,
                    lesion_mm: 0.0,
                });
            }
        }
        for b in 0..self.orientation_bins {
            v.push(Point {
                study: Study::Orientation,
                voxel_mm: STUDY_VOXEL_MM,
                spin_history: true,
                orientation_bin: Some(bin_range_deg(b, self.orientation_bins)),
                lesion_mm: 0.0,
            });
        }
        for &mm in &self.lesion_sizes_mm {
            v.push(Point {
                study: Study::Lesion,
                voxel_mm: STUDY_VOXEL_MM,
                spin_history: true,
                orientation_bin: None,
                lesion_mm: mm,
            });
        }
        v
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Study {
    VoxelSize,
    Orientation,
    Lesion,
}

impl Study {
    pub fn name(self) -> &'static str {
        match self {
            Study::VoxelSize => "voxel_size",
            Study::Orientation => "orientation",
            Study::Lesion => "lesion",
        }
    }
}

/// One point of a study: the parameters its navigators share.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub study: Study,
    pub voxel_mm: f64,
    pub spin_history: bool,
    /// [lo, hi) degrees from the canonical orientation (orientation study).
    pub orientation_bin: Option<[f64; 2]>,
    /// Requested lesion diameter (0: none).
    pub lesion_mm: f64,
}

impl Point {
    pub fn label(&self) -> String {
        match self.study {
            Study::VoxelSize => format!(
                "{} mm, {}",
                self.voxel_mm,
                if self.spin_history {
                    "spin history"
                } else {
                    "no spin history"
                }
            ),
            Study::Orientation => {
                let [a, b] = self.orientation_bin.unwrap_or([0.0, 180.0]);
                format!("{a:.0}–{b:.0}°")
            }
            Study::Lesion => format!("{} mm", self.lesion_mm),
        }
    }
}

/// [lo, hi) of bin `b` of `bins` equal bins over 0–180°.
pub fn bin_range_deg(b: usize, bins: usize) -> [f64; 2] {
    let w = 180.0 / bins.max(1) as f64;
    [b as f64 * w, (b + 1) as f64 * w]
}

/// The bin of a rotation angle (radians, 0..=π; π falls in the last bin).
/// `None` for a non-finite or out-of-range angle or no bins.
pub fn orientation_bin(angle_rad: f64, bins: usize) -> Option<usize> {
    let pi = std::f64::consts::PI;
    if bins == 0 || !angle_rad.is_finite() || !(0.0..=pi + 1e-12).contains(&angle_rad) {
        return None;
    }
    Some(((angle_rad / pi * bins as f64) as usize).min(bins - 1))
}

/// `per_bin` rotations per bin, drawn uniformly on SO(3) (rejection into
/// the bins of their angle), reproducible from `seed`.
pub fn orientation_samples(
    bins: usize,
    per_bin: usize,
    seed: u64,
) -> Result<Vec<Vec<Rotation3<f64>>>, SensitivityError> {
    if bins == 0 {
        return Err(param("orientation bins", "0"));
    }
    let mut rng = rng_from_seed(derive_seed(seed, 0, 0x4f52_4945));
    let mut out: Vec<Vec<Rotation3<f64>>> = vec![Vec::with_capacity(per_bin); bins];
    let mut draws = 0;
    while out.iter().any(|b| b.len() < per_bin) {
        if draws >= MAX_ORIENTATION_DRAWS {
            let (bin, got) = out
                .iter()
                .enumerate()
                .map(|(i, b)| (i, b.len()))
                .find(|(_, l)| *l < per_bin)
                .unwrap_or((0, 0));
            return Err(SensitivityError::OrientationQuota {
                bin,
                got,
                want: per_bin,
                draws,
            });
        }
        draws += 1;
        let r = uniform_rotation(&mut rng);
        if let Some(b) = orientation_bin(r.angle(), bins)
            && out[b].len() < per_bin
        {
            out[b].push(r);
        }
    }
    Ok(out)
}

/// The phantom seeds `e3pose-sim dataset --seed S --n N` uses.
pub fn training_phantom_seeds(dataset_seed: u64, n: usize) -> impl Iterator<Item = u64> {
    (0..n as u64).map(move |i| derive_seed(dataset_seed, i, 1))
}

/// One method's result on one navigator.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    pub method: &'static str,
    pub error_deg: Option<f64>,
    /// Why it gave no rotation.
    pub failure: Option<String>,
}

impl Outcome {
    fn of(method: &'static str, r: Result<f64, String>) -> Self {
        match r {
            Ok(e) => Outcome {
                method,
                error_deg: Some(e),
                failure: None,
            },
            Err(f) => Outcome {
                method,
                error_deg: None,
                failure: Some(f),
            },
        }
    }
}

/// One navigator and what every method made of it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NavigatorRecord {
    pub point: usize,
    pub study: Study,
    pub case: usize,
    pub phantom_seed: u64,
    pub ga_weeks: f64,
    pub voxel_mm: f64,
    pub spin_history: bool,
    /// Angle of the true head rotation from the canonical orientation (°).
    pub true_angle_deg: f64,
    pub lesion_mm: f64,
    /// Diameter of the lesion as drawn (after the anatomical cap).
    pub effective_lesion_mm: f64,
    /// TRs since the motion-blind reference navigator.
    pub motion_blind_trs: usize,
    pub e3pose_ms: Option<f64>,
    /// With an eye stage: the highest eye posterior in its crop (a miss
    /// that came close reads near the threshold).
    pub eye_stage_peak_posterior: Option<f64>,
    /// Where `landmark_unet` put the eyes, against the phantom's true eye
    /// centres (when it gave a frame): why the baseline erred.
    pub landmark_unet_eyes: Option<EyeCheck>,
    pub outcomes: Vec<Outcome>,
}

/// The landmark baseline's eyes against the truth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EyeCheck {
    /// Mean distance (mm) from the two estimated eye centroids to the true
    /// eye centres, each to the nearer one's pairing (side-blind).
    pub eye_error_mm: f64,
    /// The brain-shape cue named the eyes the wrong way round (the frame is
    /// then turned by ~180° about the brain → eye-midpoint axis).
    pub sides_swapped: bool,
}

impl EyeCheck {
    fn of(frame: &landmark::LandmarkFrame, truth: &[Point3<f64>; 2]) -> Self {
        let [l, r] = truth;
        let kept = (frame.left_eye - l).norm() + (frame.right_eye - r).norm();
        let swapped = (frame.left_eye - r).norm() + (frame.right_eye - l).norm();
        EyeCheck {
            eye_error_mm: kept.min(swapped) / 2.0,
            sides_swapped: swapped < kept,
        }
    }
}

/// One method at one point.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MethodSummary {
    pub method: &'static str,
    /// Navigators tried; `failures` of them gave no rotation; the statistics
    /// are over the other n − failures.
    pub n: usize,
    pub failures: usize,
    pub mean_deg: Option<f64>,
    pub sd_deg: Option<f64>,
    pub median_deg: Option<f64>,
}

impl MethodSummary {
    fn of(method: &'static str, outcomes: &[&Outcome]) -> Self {
        let ok: Vec<f64> = outcomes.iter().filter_map(|o| o.error_deg).collect();
        let ms = mean_sd(&ok);
        MethodSummary {
            method,
            n: outcomes.len(),
            failures: outcomes.len() - ok.len(),
            mean_deg: ms.map(|m| m.0),
            sd_deg: ms.map(|m| m.1),
            median_deg: percentile(&ok, 50.0),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PointResult {
    pub index: usize,
    #[serde(flatten)]
    pub point: Point,
    pub label: String,
    pub effective_lesion_mm_mean: Option<f64>,
    pub methods: Vec<MethodSummary>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensitivityReport {
    pub generator: String,
    pub model_id: String,
    /// The bundle whose U-Net masks `landmark_unet` used (`model_id` unless
    /// a separate landmark model was given).
    pub landmark_model_id: String,
    /// The eye stage whose eye mask `landmark_unet` used, if any.
    pub eye_stage_id: Option<String>,
    pub per_point: usize,
    pub base_seed: u64,
    pub ga_range_weeks: [f64; 2],
    pub methods: Vec<&'static str>,
    pub definitions: std::collections::BTreeMap<&'static str, &'static str>,
    pub elapsed_s: f64,
    pub points: Vec<PointResult>,
    pub navigators: Vec<NavigatorRecord>,
}

const DEFINITIONS: [(&str, &str); 9] = [
    (
        "error",
        "geodesic angle between estimated and true head rotation, degrees: arccos((trace(R_est R_true^T) - 1) / 2)",
    ),
    (
        "failure",
        "the method gave no rotation (pipeline refused or found no brain; fewer than two eye clusters); counted, not dropped; mean, sd and median are over the other navigators",
    ),
    (
        "navigator",
        "324x324x120 mm FOV along the scanner axes, centred on the head + N(0, 8 mm), SNR 15, order-3 bias field (coefficients <= 0.3); with spin history: the band of a 3 mm previous slice (sagittal/coronal/axial of the head by case), dt 2 s, T1 4 s (alpha 0.61)",
    ),
    (
        "cases",
        "case n: phantom seed base_seed + n, GA evenly over 20-38 weeks, rest pose; the same cases, FOV jitter, bias, noise seed and previous slice at every point of a study (paired)",
    ),
    (
        "motion_blind",
        "the pose of the stack's reference navigator kept: the navigator is slice k (uniform 1..29) of a 30-slice stack at TR 3 s, the head moved under the default motion model for k TRs; error = angle of that motion (independent of the absolute pose and of the image)",
    ),
    (
        "landmark_unet",
        "brain centre of mass + two eye centroids (2-means on the eye voxels within 90 mm of the brain centre) from the pipeline's own U-Net masks, head frame by the ground truth's rule; left/right from the brain shape (e_y along the brain's long A-P axis, not e_z)",
    ),
    (
        "eye_stage",
        "when eye_stage_id is set, landmark_unet's eye mask comes from that second-stage U-Net instead: its crop (its grid and spacing, the navigator's axes) centred on the brain mask's centre of mass, eye posterior above its threshold, the largest 26-connected component kept and the second largest when it has at least a quarter of the largest's voxels; the brain mask is still the first stage's",
    ),
    (
        "landmark_oracle",
        "the same landmark method on the simulator's true labels (1 brain, 2 eyes) on the navigator grid",
    ),
    (
        "orientation",
        "uniform SO(3) rotations rejection-sampled into equal quotas per bin of their angle from the canonical orientation (head axes = scanner axes), head at the case's rest position",
    ),
];

/// Progress after each navigator.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    pub done: usize,
    pub total: usize,
    pub point: &'a Point,
    pub record: &'a NavigatorRecord,
}

/// What a case shares across the points of a study.
struct Case {
    n: usize,
    seed: u64,
    ga: f64,
    rest: Pose,
    /// Rotation since the motion-blind reference, and its TR count.
    blind_deg: f64,
    blind_trs: usize,
}

fn case(config: &SensitivityConfig, n: usize) -> Result<Case, SensitivityError> {
    let seed = config.base_seed + n as u64;
    let ga = config.ga_of(n);
    let rest = Phantom::sample(ga, seed)?.rest_pose();
    let mut rng = rng_from_seed(derive_seed(config.base_seed, n as u64, 0x424c_494e));
    let k = (1 + uniform(&mut rng, 0.0, (STACK_SLICES - 1) as f64) as usize).min(STACK_SLICES - 1);
    let traj = config.motion.simulate(
        &Pose::identity(),
        k + 1,
        derive_seed(config.base_seed, n as u64, 0x4d4f_5449),
    )?;
    let blind = traj
        .samples
        .last()
        .map_or(0.0, |s| s.pose.rotation.angle().to_degrees());
    Ok(Case {
        n,
        seed,
        ga,
        rest,
        blind_deg: blind,
        blind_trs: k,
    })
}

/// Renders case `c`'s navigator of `point` with the head at `pose`.
fn navigator(
    config: &SensitivityConfig,
    c: &Case,
    phantom: &Phantom,
    pose: &Pose,
    point: &Point,
) -> Result<Acquisition, SensitivityError> {
    // Every random choice is drawn before anything depends on the point.
    let mut rng = rng_from_seed(derive_seed(config.base_seed, c.n as u64, 0x4e41_5601));
    let jitter = Vector3::new(normal(&mut rng), normal(&mut rng), normal(&mut rng)) * FOV_JITTER_MM;
    let orientation = [
        Orientation::Sagittal,
        Orientation::Coronal,
        Orientation::Axial,
    ][c.n % 3];
    let offset = uniform(&mut rng, -0.4, 0.4) * phantom.biometry.bpd_mm / 2.0;
    let spec =
        NavigatorSpec::new(Point3::from(pose.translation + jitter)).with_voxel_mm(point.voxel_mm);
    let grid = spec.grid()?;
    let bias = BiasField::random_for_grid(&mut rng, &grid, BIAS_MAX_COEFFICIENT)?;
    let r = pose.rotation * orientation.rotation();
    let normal_w: Vector3<f64> = r.matrix().column(2).into_owned();
    let plane = Plane::new(Pose::new(r, pose.translation + normal_w * offset));
    let spin = SpinHistory::new(plane, PREVIOUS_SLICE_MM, SPIN_HISTORY_DT_S, T1_S)?;
    let artifacts = ArtifactSpec {
        snr: Some(SNR),
        bias: Some(bias),
        spin_history: point.spin_history.then_some(spin),
        ..ArtifactSpec::none()
    };
    Ok(acquire(
        phantom,
        pose,
        &grid,
        &artifacts,
        &RenderOptions::default(),
        derive_seed(config.base_seed, c.n as u64, 0x4e4f_4953),
    )?)
}

fn deg(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    rotation_error(a, b).to_degrees()
}

/// Runs every point on every case; `progress` is called after each navigator.
/// `landmark_model`, when given, supplies the brain and eye masks of
/// `landmark_unet` (its pipeline runs on the same navigator); otherwise they
/// are `model`'s own. `eye_stage`, when given, supplies the eye mask instead,
/// about that brain mask's centre.
pub fn run(
    model: &Model,
    landmark_model: Option<&Model>,
    eye_stage: Option<&EyeStage>,
    config: &SensitivityConfig,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<SensitivityReport, SensitivityError> {
    config.validate()?;
    let t0 = Instant::now();
    let mut backend = (model.factory)()?;
    let mut landmark = match landmark_model {
        Some(m) => Some((m, (m.factory)()?)),
        None => None,
    };
    let mut eye_segmenter = eye_stage.map(eye_stage::EyeSegmenter::new);
    let points = config.points();
    let cases: Vec<Case> = (0..config.per_point)
        .map(|n| case(config, n))
        .collect::<Result<_, _>>()?;
    let rotations =
        orientation_samples(config.orientation_bins, config.per_point, config.base_seed)?;
    let total = points.len() * cases.len();
    let mut navigators = Vec::with_capacity(total);
    for (pi, point) in points.iter().enumerate() {
        for c in &cases {
            let options = PhantomOptions {
                lesion: (point.lesion_mm > 0.0).then_some(LesionSpec {
                    diameter_mm: point.lesion_mm,
                    kind: if c.n % 2 == 0 {
                        LesionKind::Cyst
                    } else {
                        LesionKind::Hemorrhage
                    },
                    side: None,
                    beyond_hemisphere: true,
                }),
                ..PhantomOptions::default()
            };
            let phantom = Phantom::sample_with(c.ga, c.seed, &options)?;
            let pose = match point.orientation_bin {
                Some(_) => {
                    let b = orientation_bin_index(point, config.orientation_bins);
                    Pose::new(rotations[b][c.n], c.rest.translation)
                }
                None => c.rest,
            };
            let acq = navigator(config, c, &phantom, &pose, point)?;
            let truth = acq.pose.rotation;
            let t = Instant::now();
            let est = estimate_pose(backend.as_mut(), &model.preprocess, &acq.volume);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let e3 = est
                .as_ref()
                .map(|e| deg(&e.pose.rotation, &truth))
                .map_err(|x| x.to_string());
            let landmark_est = landmark
                .as_mut()
                .map(|(m, b)| estimate_pose(b.as_mut(), &m.preprocess, &acq.volume));
            let mut eye_peak = None;
            let unet_frame = match landmark_est.as_ref().unwrap_or(&est) {
                Ok(e) => match eye_segmenter.as_mut() {
                    None => landmark::landmark_pose(&e.brain_mask, &e.eye_mask, &e.unet_grid)
                        .map_err(|x| x.to_string()),
                    Some(seg) => second_stage_landmarks(seg, e, &acq.volume, &mut eye_peak),
                },
                Err(x) => Err(format!("pipeline gave no masks: {x}")),
            };
            let true_eyes = phantom.eye_centres().map(|p| acq.pose.apply_point(&p));
            let eye_check = unet_frame
                .as_ref()
                .ok()
                .map(|f| EyeCheck::of(f, &true_eyes));
            let unet = unet_frame.map(|f| deg(&f.pose.rotation, &truth));
            let oracle = landmark::landmark_pose(
                &Mask::from_labels(&acq.labels, LABEL_BRAIN),
                &Mask::from_labels(&acq.labels, LABEL_EYES),
                acq.volume.grid(),
            )
            .map(|f| deg(&f.pose.rotation, &truth))
            .map_err(|x| x.to_string());
            let record = NavigatorRecord {
                point: pi,
                study: point.study,
                case: c.n,
                phantom_seed: c.seed,
                ga_weeks: c.ga,
                voxel_mm: point.voxel_mm,
                spin_history: point.spin_history,
                true_angle_deg: truth.angle().to_degrees(),
                lesion_mm: point.lesion_mm,
                effective_lesion_mm: phantom.lesion().map_or(0.0, |(_, r)| 2.0 * r),
                motion_blind_trs: c.blind_trs,
                e3pose_ms: est.is_ok().then_some(ms),
                eye_stage_peak_posterior: eye_peak,
                landmark_unet_eyes: eye_check,
                outcomes: vec![
                    Outcome::of(METHODS[0], e3),
                    Outcome::of(METHODS[1], Ok(c.blind_deg)),
                    Outcome::of(METHODS[2], unet),
                    Outcome::of(METHODS[3], oracle),
                ],
            };
            navigators.push(record);
            if let Some(record) = navigators.last() {
                progress(Progress {
                    done: navigators.len(),
                    total,
                    point,
                    record,
                });
            }
        }
    }
    let results = summarise(&points, &navigators);
    Ok(SensitivityReport {
        generator: concat!("e3pose sensitivity ", env!("CARGO_PKG_VERSION")).into(),
        model_id: model.id.clone(),
        landmark_model_id: landmark_model.unwrap_or(model).id.clone(),
        eye_stage_id: eye_segmenter.as_ref().map(|s| s.model_id().to_owned()),
        per_point: config.per_point,
        base_seed: config.base_seed,
        ga_range_weeks: [GA_RANGE_WEEKS.0, GA_RANGE_WEEKS.1],
        methods: METHODS.to_vec(),
        definitions: DEFINITIONS.into_iter().collect(),
        elapsed_s: t0.elapsed().as_secs_f64(),
        points: results,
        navigators,
    })
}

/// The landmark frame from the first stage's brain mask and the eye stage's
/// eyes about its centre; `peak` gets the stage's highest eye posterior.
fn second_stage_landmarks(
    stage: &mut eye_stage::EyeSegmenter,
    first: &e3pose_engine::pipeline::PoseEstimate,
    navigator: &e3pose_core::Volume,
    peak: &mut Option<f64>,
) -> Result<landmark::LandmarkFrame, String> {
    // The pose's origin is the kept brain component's centre of mass.
    let centre = Point3::from(first.pose.translation);
    let out = stage
        .segment(navigator, centre)
        .map_err(|x| x.to_string())?;
    *peak = Some(f64::from(out.peak_posterior));
    landmark::landmark_pose_on_grids(&first.brain_mask, &first.unet_grid, &out.eyes, &out.grid)
        .map_err(|x| format!("eye stage: {x}"))
}

fn orientation_bin_index(point: &Point, bins: usize) -> usize {
    let lo = point.orientation_bin.map_or(0.0, |b| b[0]);
    orientation_bin((lo + 0.5 * 180.0 / bins as f64).to_radians(), bins).unwrap_or(0)
}

/// Per-point, per-method summaries of the navigator records.
pub fn summarise(points: &[Point], navigators: &[NavigatorRecord]) -> Vec<PointResult> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let recs: Vec<&NavigatorRecord> = navigators.iter().filter(|r| r.point == i).collect();
            let lesions: Vec<f64> = recs.iter().map(|r| r.effective_lesion_mm).collect();
            PointResult {
                index: i,
                point: *p,
                label: p.label(),
                effective_lesion_mm_mean: (p.study == Study::Lesion)
                    .then(|| mean_sd(&lesions).map(|m| m.0))
                    .flatten(),
                methods: METHODS
                    .iter()
                    .map(|m| {
                        let o: Vec<&Outcome> = recs
                            .iter()
                            .flat_map(|r| r.outcomes.iter().filter(|o| o.method == *m))
                            .collect();
                        MethodSummary::of(m, &o)
                    })
                    .collect(),
            }
        })
        .collect()
}

fn cell(m: &MethodSummary) -> String {
    match (m.mean_deg, m.sd_deg, m.median_deg) {
        (Some(a), Some(s), Some(md)) => format!(
            "{a:.1} ± {s:.1} ({md:.1}) n={} f={}",
            m.n - m.failures,
            m.failures
        ),
        _ => format!("— n=0 f={}", m.failures),
    }
}

/// Where `landmark_unet` put the eyes, per voxel-size point: why the
/// baseline erred (localisation, or the left/right cue).
fn eye_diagnostics(report: &SensitivityReport) -> String {
    let mut s = String::from(
        "### Landmark (U-Net masks): where the eyes went (voxel-size study)\n\n\
         Over the navigators where it gave a frame: the eye centroids' mean distance from the \
         phantom's true eye centres (side-blind), and how often the brain-shape cue swapped the sides.\n\n\
         | voxel | spin history | frames | eye error, median (90th pct) | sides swapped |\n|---|---|---|---|---|\n",
    );
    for (pi, p) in report.points.iter().enumerate() {
        if p.point.study != Study::VoxelSize {
            continue;
        }
        let checks: Vec<EyeCheck> = report
            .navigators
            .iter()
            .filter(|n| n.point == pi)
            .filter_map(|n| n.landmark_unet_eyes)
            .collect();
        let errors: Vec<f64> = checks.iter().map(|c| c.eye_error_mm).collect();
        let err = match (percentile(&errors, 50.0), percentile(&errors, 90.0)) {
            (Some(m), Some(q)) => format!("{m:.1} mm ({q:.1} mm)"),
            _ => "—".to_owned(),
        };
        s.push_str(&format!(
            "| {} mm | {} | {} | {err} | {} |\n",
            p.point.voxel_mm,
            if p.point.spin_history { "yes" } else { "no" },
            checks.len(),
            checks.iter().filter(|c| c.sides_swapped).count()
        ));
    }
    s.push('\n');
    s
}

/// The report as markdown: one table per study.
pub fn markdown(report: &SensitivityReport) -> String {
    let mut s = String::from("## Sensitivity\n\n");
    s.push_str(&format!(
        "Model `{}`; {} navigators per point (test phantoms, seeds {}..{}, GA {}–{} weeks); {:.0} s. \
         Rotation error in degrees: mean ± sd (median), n = navigators that gave a rotation, \
         f = failures (no rotation: counted, not dropped).\n\n",
        report.model_id,
        report.per_point,
        report.base_seed,
        report.base_seed + report.per_point as u64 - 1,
        report.ga_range_weeks[0],
        report.ga_range_weeks[1],
        report.elapsed_s
    ));
    if report.landmark_model_id != report.model_id {
        s.push_str(&format!(
            "Landmark (U-Net masks) uses the brain and eye masks of `{}`; E(3)-Pose runs on `{}`.\n\n",
            report.landmark_model_id, report.model_id
        ));
    }
    if let Some(stage) = &report.eye_stage_id {
        s.push_str(&format!(
            "Landmark (U-Net masks) takes its eye mask from the eye stage `{stage}` (a second U-Net on a \
             fine crop about the brain mask's centre of mass); the brain mask is `{}`'s.\n\n",
            report.landmark_model_id
        ));
    }
    let header = "| E(3)-Pose | motion-blind | landmark (U-Net masks) | landmark (true labels) |";
    for (study, title, first) in [
        (Study::VoxelSize, "Voxel size", "| voxel | spin history "),
        (
            Study::Orientation,
            "Initial orientation (6 mm, spin history)",
            "| angle from canonical ",
        ),
        (
            Study::Lesion,
            "Asymmetric lesion (6 mm, spin history)",
            "| lesion (drawn) ",
        ),
    ] {
        s.push_str(&format!("### {title}\n\n{first}{header}\n"));
        let cols = first.matches('|').count() + 4;
        s.push_str(&"|---".repeat(cols));
        s.push_str("|\n");
        for p in report.points.iter().filter(|p| p.point.study == study) {
            let lead = match study {
                Study::VoxelSize => format!(
                    "| {} mm | {} ",
                    p.point.voxel_mm,
                    if p.point.spin_history { "yes" } else { "no" }
                ),
                Study::Orientation => format!("| {} ", p.label),
                Study::Lesion => format!(
                    "| {} mm ({:.0} mm) ",
                    p.point.lesion_mm,
                    p.effective_lesion_mm_mean.unwrap_or(0.0)
                ),
            };
            s.push_str(&lead);
            for m in &p.methods {
                s.push_str(&format!("| {} ", cell(m)));
            }
            s.push_str("|\n");
        }
        s.push('\n');
    }
    s.push_str(&eye_diagnostics(report));
    s.push_str("Definitions:\n\n");
    for (k, v) in &report.definitions {
        s.push_str(&format!("- **{k}**: {v}\n"));
    }
    s
}

const COLOURS: [[u8; 3]; 4] = [chart::BLUE, chart::GREY, chart::ORANGE, chart::GREEN];
const NAMES: [&str; 4] = [
    "E(3)-Pose",
    "motion-blind",
    "landmark (U-Net masks)",
    "landmark (true labels)",
];
/// Whether a method's answer depends on the navigator's intensities. Those
/// that do not (motion-blind reads the motion model, the true-label landmark
/// reads the labels) score the same with and without the spin-history band
/// on paired cases, so the voxel-size figure draws them once.
const READS_IMAGE: [bool; 4] = [true, false, true, false];

fn lines_for(
    report: &SensitivityReport,
    study: Study,
    filter: impl Fn(&PointResult) -> bool,
    x: impl Fn(&PointResult) -> f64,
    methods: impl Fn(usize) -> bool,
    dashed: bool,
    suffix: &str,
) -> Vec<Line> {
    let pts: Vec<&PointResult> = report
        .points
        .iter()
        .filter(|p| p.point.study == study && filter(p))
        .collect();
    (0..METHODS.len())
        .filter(|&m| methods(m))
        .map(|m| {
            let (n, f) = pts.iter().fold((0, 0), |(n, f), p| {
                (n + p.methods[m].n, f + p.methods[m].failures)
            });
            Line {
                name: format!("{}{suffix} (failed {f}/{n})", NAMES[m]),
                color: COLOURS[m],
                dashed,
                points: pts
                    .iter()
                    .map(|p| (x(p), p.methods[m].mean_deg, p.methods[m].sd_deg))
                    .collect(),
            }
        })
        .collect()
}

/// The three figures.
pub fn charts(report: &SensitivityReport) -> Vec<(&'static str, LineChart)> {
    let caption = format!(
        "Mean ± SD over the navigators that gave a rotation, {} per point; model {}.",
        report.per_point, report.model_id
    );
    let mut voxel = lines_for(
        report,
        Study::VoxelSize,
        |p| p.point.spin_history,
        |p| p.point.voxel_mm,
        |_| true,
        false,
        "",
    );
    voxel.extend(lines_for(
        report,
        Study::VoxelSize,
        |p| !p.point.spin_history,
        |p| p.point.voxel_mm,
        |m| READS_IMAGE[m],
        true,
        ", no spin history",
    ));
    let orient = lines_for(
        report,
        Study::Orientation,
        |_| true,
        |p| p.point.orientation_bin.map_or(0.0, |b| 0.5 * (b[0] + b[1])),
        |_| true,
        false,
        "",
    );
    let bins: Vec<(f64, String)> = report
        .points
        .iter()
        .filter_map(|p| p.point.orientation_bin)
        .map(|b| (0.5 * (b[0] + b[1]), format!("{:.0}–{:.0}", b[0], b[1])))
        .collect();
    let lesion = lines_for(
        report,
        Study::Lesion,
        |_| true,
        |p| p.point.lesion_mm,
        |_| true,
        false,
        "",
    );
    // ticks at the values a study was run at
    let ticks_at = |study: Study, x: fn(&PointResult) -> f64| -> Vec<(f64, String)> {
        let mut v: Vec<f64> = report
            .points
            .iter()
            .filter(|p| p.point.study == study)
            .map(x)
            .collect();
        v.sort_by(f64::total_cmp);
        v.dedup();
        v.into_iter().map(|t| (t, format!("{t}"))).collect()
    };
    let chart =
        |title: &str, note: &str, x_label: &str, lines: Vec<Line>, x_ticks: Vec<(f64, String)>| {
            LineChart {
                title: title.into(),
                x_label: x_label.into(),
                y_label: "rotation error (°)".into(),
                caption: if note.is_empty() {
                    caption.clone()
                } else {
                    format!("{note}\n{caption}")
                },
                x_ticks,
                y_range: Some((0.0, 180.0)),
                y_step: Some(30.0),
                lines,
            }
        };
    vec![
        (
            "error_vs_voxel_size.png",
            chart(
                "Rotation error against navigator voxel size",
                "Solid: with the spin-history band of the previous slice; dashed: without (the methods that read the image).",
                "navigator voxel size (mm, isotropic)",
                voxel,
                ticks_at(Study::VoxelSize, |p| p.point.voxel_mm),
            ),
        ),
        (
            "error_vs_orientation.png",
            chart(
                "Rotation error against initial head orientation (6 mm, spin-history band)",
                "",
                "rotation angle from the canonical orientation (°, bin)",
                orient,
                bins,
            ),
        ),
        (
            "error_vs_lesion_size.png",
            chart(
                "Rotation error against asymmetric lesion diameter (6 mm, spin-history band)",
                "",
                "lesion diameter requested (mm)",
                lesion,
                ticks_at(Study::Lesion, |p| p.point.lesion_mm),
            ),
        ),
    ]
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), SensitivityError> {
    std::fs::write(path, bytes).map_err(|source| SensitivityError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Writes `sensitivity.json`, `sensitivity.md` and the figures under `out`.
pub fn write_outputs(
    report: &SensitivityReport,
    out: &Path,
) -> Result<Vec<PathBuf>, SensitivityError> {
    std::fs::create_dir_all(out).map_err(|source| SensitivityError::Io {
        path: out.display().to_string(),
        source,
    })?;
    let mut written = Vec::new();
    let json = out.join("sensitivity.json");
    write(&json, serde_json::to_string_pretty(report)?.as_bytes())?;
    written.push(json);
    let md = out.join("sensitivity.md");
    write(&md, markdown(report).as_bytes())?;
    written.push(md);
    written.extend(write_figures(report, out)?);
    Ok(written)
}

/// What the figures read of a written `sensitivity.json`.
#[derive(Debug, Deserialize)]
struct SavedReport {
    generator: String,
    model_id: String,
    landmark_model_id: String,
    eye_stage_id: Option<String>,
    per_point: usize,
    base_seed: u64,
    ga_range_weeks: [f64; 2],
    elapsed_s: f64,
    points: Vec<SavedPoint>,
}

#[derive(Debug, Deserialize)]
struct SavedPoint {
    index: usize,
    #[serde(flatten)]
    point: Point,
    label: String,
    effective_lesion_mm_mean: Option<f64>,
    methods: Vec<SavedMethod>,
}

#[derive(Debug, Deserialize)]
struct SavedMethod {
    method: String,
    n: usize,
    failures: usize,
    mean_deg: Option<f64>,
    sd_deg: Option<f64>,
    median_deg: Option<f64>,
}

/// The report of a written `sensitivity.json` (points and summaries; no
/// navigators or definitions), enough to draw its figures again.
pub fn read_report(path: &Path) -> Result<SensitivityReport, SensitivityError> {
    let text = std::fs::read_to_string(path).map_err(|source| SensitivityError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let saved: SavedReport = serde_json::from_str(&text)?;
    let method = |name: &str| {
        METHODS
            .iter()
            .copied()
            .find(|m| *m == name)
            .ok_or_else(|| param("method", format!("{name:?} in {}", path.display())))
    };
    let points = saved
        .points
        .into_iter()
        .map(|p| {
            let methods = p
                .methods
                .into_iter()
                .map(|m| {
                    Ok(MethodSummary {
                        method: method(&m.method)?,
                        n: m.n,
                        failures: m.failures,
                        mean_deg: m.mean_deg,
                        sd_deg: m.sd_deg,
                        median_deg: m.median_deg,
                    })
                })
                .collect::<Result<Vec<_>, SensitivityError>>()?;
            // the figures index methods in METHODS order
            if methods.iter().map(|m| m.method).ne(METHODS) {
                return Err(param(
                    "methods",
                    format!("point {} of {} is not {METHODS:?}", p.index, path.display()),
                ));
            }
            Ok(PointResult {
                index: p.index,
                point: p.point,
                label: p.label,
                effective_lesion_mm_mean: p.effective_lesion_mm_mean,
                methods,
            })
        })
        .collect::<Result<Vec<_>, SensitivityError>>()?;
    Ok(SensitivityReport {
        generator: saved.generator,
        model_id: saved.model_id,
        landmark_model_id: saved.landmark_model_id,
        eye_stage_id: saved.eye_stage_id,
        per_point: saved.per_point,
        base_seed: saved.base_seed,
        ga_range_weeks: saved.ga_range_weeks,
        methods: METHODS.to_vec(),
        definitions: Default::default(),
        elapsed_s: saved.elapsed_s,
        points,
        navigators: Vec::new(),
    })
}

/// Draws the figures of an earlier run's `sensitivity.json` into `out`
/// (nothing else is written).
pub fn replot(json: &Path, out: &Path) -> Result<Vec<PathBuf>, SensitivityError> {
    let report = read_report(json)?;
    std::fs::create_dir_all(out).map_err(|source| SensitivityError::Io {
        path: out.display().to_string(),
        source,
    })?;
    write_figures(&report, out)
}

fn write_figures(report: &SensitivityReport, out: &Path) -> Result<Vec<PathBuf>, SensitivityError> {
    let mut written = Vec::new();
    for (name, c) in charts(report) {
        let p = out.join(name);
        chart::line_chart(&c)?.write_png(&p)?;
        written.push(p);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angles_fall_in_their_bins() {
        let d = |x: f64| x.to_radians();
        assert_eq!(orientation_bin(0.0, 6), Some(0));
        assert_eq!(orientation_bin(d(29.9), 6), Some(0));
        assert_eq!(orientation_bin(d(30.0), 6), Some(1));
        assert_eq!(orientation_bin(d(179.9), 6), Some(5));
        assert_eq!(orientation_bin(std::f64::consts::PI, 6), Some(5));
        assert_eq!(orientation_bin(d(90.0), 1), Some(0));
        assert_eq!(orientation_bin(-0.1, 6), None);
        assert_eq!(orientation_bin(d(181.0), 6), None);
        assert_eq!(orientation_bin(f64::NAN, 6), None);
        assert_eq!(orientation_bin(1.0, 0), None);
        assert_eq!(bin_range_deg(2, 6), [60.0, 90.0]);
    }

    #[test]
    fn orientation_samples_fill_every_bin_with_angles_inside_it() {
        let s = orientation_samples(6, 5, 9).expect("quotas");
        assert_eq!(s.len(), 6);
        for (b, rs) in s.iter().enumerate() {
            assert_eq!(rs.len(), 5);
            let [lo, hi] = bin_range_deg(b, 6);
            for r in rs {
                let a = r.angle().to_degrees();
                assert!(a >= lo && a < hi + 1e-9, "bin {b}: {a}°");
            }
        }
        assert_eq!(
            orientation_samples(6, 5, 9).expect("quotas")[0][0],
            s[0][0],
            "reproducible"
        );
        assert!(orientation_samples(0, 5, 9).is_err());
    }

    #[test]
    fn malformed_parameters_are_refused_with_their_name() {
        let ok = SensitivityConfig::default();
        assert!(ok.validate().is_ok());
        let bad = [
            SensitivityConfig {
                per_point: 0,
                ..ok.clone()
            },
            SensitivityConfig {
                base_seed: u64::MAX,
                ..ok.clone()
            },
            SensitivityConfig {
                voxel_sizes_mm: vec![6.0, f64::NAN],
                ..ok.clone()
            },
            SensitivityConfig {
                voxel_sizes_mm: vec![],
                ..ok.clone()
            },
            SensitivityConfig {
                orientation_bins: 0,
                ..ok.clone()
            },
            SensitivityConfig {
                lesion_sizes_mm: vec![-10.0],
                ..ok.clone()
            },
            SensitivityConfig {
                lesion_sizes_mm: vec![100.0],
                ..ok.clone()
            },
        ];
        for c in bad {
            match c.validate() {
                Err(SensitivityError::Param { name, reason }) => {
                    assert!(!name.is_empty() && !reason.is_empty())
                }
                other => panic!("{c:?} gave {other:?}"),
            }
        }
    }

    #[test]
    fn default_cases_never_reuse_a_training_or_test_phantom_seed() {
        let c = SensitivityConfig::default();
        let ours = c.base_seed..c.base_seed + 1000;
        // the default model's training set and its held-out set (MODEL_CARD.md)
        for s in training_phantom_seeds(1, 2400).chain(training_phantom_seeds(424242, 240)) {
            assert!(!ours.contains(&s), "seed {s}");
        }
        // and the study's stacks (700000 + n)
        assert!(ours.start >= 700_000 + 10_000);
    }

    #[test]
    fn points_cover_the_three_studies() {
        let p = SensitivityConfig::default().points();
        assert_eq!(p.len(), 12 + 6 + 8);
        assert_eq!(
            p.iter()
                .filter(|p| p.study == Study::VoxelSize && p.spin_history)
                .count(),
            6
        );
        assert!(
            p.iter()
                .filter(|p| p.study != Study::VoxelSize)
                .all(|p| p.spin_history && p.voxel_mm == 6.0)
        );
        assert_eq!(p[12].orientation_bin, Some([0.0, 30.0]));
        assert_eq!(orientation_bin_index(&p[17], 6), 5);
    }

    #[test]
    fn voxel_figure_draws_image_blind_methods_once() {
        let summary = |m: usize| MethodSummary {
            method: METHODS[m],
            n: 2,
            failures: 0,
            mean_deg: Some(10.0 * m as f64),
            sd_deg: Some(1.0),
            median_deg: Some(10.0 * m as f64),
        };
        let points = SensitivityConfig::default()
            .points()
            .into_iter()
            .enumerate()
            .map(|(index, point)| PointResult {
                index,
                label: point.label(),
                point,
                effective_lesion_mm_mean: None,
                methods: (0..METHODS.len()).map(summary).collect(),
            })
            .collect();
        let report = SensitivityReport {
            generator: "test".into(),
            model_id: "test".into(),
            landmark_model_id: "test".into(),
            eye_stage_id: None,
            per_point: 2,
            base_seed: 0,
            ga_range_weeks: [20.0, 38.0],
            methods: METHODS.to_vec(),
            definitions: Default::default(),
            elapsed_s: 0.0,
            points,
            navigators: Vec::new(),
        };
        let figures = charts(&report);
        let voxel = &figures[0].1;
        let solid: Vec<&str> = voxel
            .lines
            .iter()
            .filter(|l| !l.dashed)
            .map(|l| l.name.as_str())
            .collect();
        let dashed: Vec<&str> = voxel
            .lines
            .iter()
            .filter(|l| l.dashed)
            .map(|l| l.name.as_str())
            .collect();
        assert_eq!(solid.len(), METHODS.len(), "{solid:?}");
        assert_eq!(dashed.len(), 2, "{dashed:?}");
        assert!(
            dashed[0].starts_with("E(3)-Pose") && dashed[1].starts_with("landmark (U-Net"),
            "{dashed:?}"
        );
        assert!(voxel.lines.iter().all(|l| l.points.len() == 6));
        for (_, c) in &figures[1..] {
            assert!(c.lines.iter().all(|l| !l.dashed) && c.lines.len() == METHODS.len());
        }
    }
}
