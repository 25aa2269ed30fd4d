//! The slice-prescription simulation study: many closed-loop stacks on test
//! phantoms across gestational age, each scored for E(3)-Pose prescriptions
//! and for motion-blind ones on the same head trajectory.
//!
//! Per stack and method (coverage as defined in `e3pose_core::coverage`, on
//! the phantom's true brain at 1 mm):
//! - coverage gap and coverage irregularity (KL against uniform);
//! - obliqueness (°) and slice offset (mm) against the true target, the mean
//!   over the slices scored both ways (core `obliqueness`, `slice_offset`).
//!
//! Each slice sits where it was acquired relative to the moving head: the
//! prescribed world plane taken into the head frame by the true head pose at
//! that slice's acquisition time.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::link::{FlipInjection, FlipLink, LinkError, PoseLink};
use crate::phantom::LABEL_BRAIN;
use crate::scan::{Pace, ScanConfig, ScanError, ScanReport, run_scan};
use crate::stats::{StatsError, Wilcoxon, mean_sd, wilcoxon_signed_rank};
use crate::{MotionModel, Phantom, SimError};
use e3pose_core::Plane;
use e3pose_core::geometry::Orientation;
use e3pose_proto::v1;

pub use e3pose_core::coverage::{
    BrainGrid, Coverage, PSF_FLOOR, SlicePsf, add_slice, coverage, summed_psf,
};

/// Brain-grid spacing (mm).
pub const BRAIN_GRID_MM: f64 = 1.0;

#[derive(Debug, Error)]
pub enum StudyError {
    #[error(transparent)]
    Scan(#[from] ScanError),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error(transparent)]
    Stats(#[from] StatsError),
    #[error("invalid study parameter {name}: {reason}")]
    Param { name: &'static str, reason: String },
    #[error("phantom (seed {seed}) has no brain voxels on the 1 mm grid")]
    NoBrain { seed: u64 },
}

fn param(name: &'static str, reason: impl Into<String>) -> StudyError {
    StudyError::Param {
        name,
        reason: reason.into(),
    }
}

/// How the server follows the head in one arm of the study: each arm is one
/// closed-loop run of every stack with `ScanConfig.tracking` set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arm {
    /// No tracking option sent: the server's `[tracking]` configuration decides
    /// (the study as it was before arms).
    ServerDefault,
    /// Each navigator's own estimate (the safety table's reference pose).
    Raw,
    /// The SE(3) constant-velocity filter at navigator time.
    Tracked,
    /// The filter extrapolated to navigator time + slice delay.
    Predicted,
}

impl Arm {
    pub fn name(self) -> &'static str {
        match self {
            Arm::ServerDefault => "server default",
            Arm::Raw => "raw",
            Arm::Tracked => "tracked",
            Arm::Predicted => "tracked + predicted",
        }
    }

    /// The `SessionOptions.tracking` this arm sends.
    pub fn tracking(self) -> Option<v1::Tracking> {
        match self {
            Arm::ServerDefault => None,
            Arm::Raw => Some(v1::Tracking::Raw),
            Arm::Tracked => Some(v1::Tracking::Tracked),
            Arm::Predicted => Some(v1::Tracking::Predicted),
        }
    }
}

impl std::str::FromStr for Arm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "default" | "server" => Ok(Arm::ServerDefault),
            "raw" => Ok(Arm::Raw),
            "tracked" => Ok(Arm::Tracked),
            "predicted" => Ok(Arm::Predicted),
            other => Err(format!(
                "unknown arm {other:?} (default, raw, tracked, predicted)"
            )),
        }
    }
}

/// What the study runs.
#[derive(Debug, Clone)]
pub struct StudyConfig {
    pub stacks: usize,
    /// Stack n uses seed `base_seed + n` (test seeds: never used for training).
    pub base_seed: u64,
    /// Gestational ages are spread evenly over [ga_min, ga_max].
    pub ga_min_weeks: f64,
    pub ga_max_weeks: f64,
    pub thickness_mm: f64,
    /// Centre-to-centre slice spacing (contiguous when equal to the thickness).
    pub spacing_mm: f64,
    /// Slice counts are sized to the brain's extent along the stack normal,
    /// then clamped to [min_slices, max_slices].
    pub min_slices: usize,
    pub max_slices: usize,
    /// Side of the square in-plane FOV of each slice (1 mm pixels).
    pub fov_mm: f64,
    pub motion: MotionModel,
    pub slice_delay_s: f64,
    pub pace: Pace,
    pub record: Option<bool>,
    /// The arms, each run on every stack (same seed: same phantom and
    /// trajectory); the first is the one the single-arm table reports.
    pub arms: Vec<Arm>,
    /// Per-navigator probability of an injected half-turned affine
    /// ([`FlipInjection`]); 0: none.
    pub inject_flips: f64,
    /// Slices re-acquired after each stack by each selection rule (0: none;
    /// see [`crate::scan::Reacquisition`]).
    pub reacquire: usize,
}

impl Default for StudyConfig {
    fn default() -> Self {
        Self {
            stacks: 60,
            base_seed: 700_000,
            ga_min_weeks: 20.0,
            ga_max_weeks: 38.0,
            thickness_mm: 3.0,
            spacing_mm: 3.0,
            min_slices: 23,
            max_slices: 40,
            fov_mm: 256.0,
            motion: MotionModel::default(),
            slice_delay_s: 1.0,
            pace: Pace::Fast,
            record: None,
            arms: vec![Arm::ServerDefault],
            inject_flips: 0.0,
            reacquire: 0,
        }
    }
}

impl StudyConfig {
    pub fn validate(&self) -> Result<(), StudyError> {
        if self.stacks == 0 || self.stacks > 10_000 {
            return Err(param(
                "stacks",
                format!("{} is not in 1..=10000", self.stacks),
            ));
        }
        let finite_pos = |name, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(param(name, format!("{v} must be finite and positive")))
            }
        };
        finite_pos("thickness (mm)", self.thickness_mm)?;
        finite_pos("spacing (mm)", self.spacing_mm)?;
        finite_pos("in-plane FOV (mm)", self.fov_mm)?;
        if !(self.ga_min_weeks.is_finite()
            && self.ga_max_weeks.is_finite()
            && self.ga_min_weeks <= self.ga_max_weeks)
        {
            return Err(param(
                "gestational age",
                format!(
                    "range {}..{} must be finite and ordered",
                    self.ga_min_weeks, self.ga_max_weeks
                ),
            ));
        }
        if self.min_slices == 0 || self.min_slices > self.max_slices {
            return Err(param(
                "slices",
                format!(
                    "range {}..={} must be non-empty and start at 1 or more",
                    self.min_slices, self.max_slices
                ),
            ));
        }
        if self.arms.is_empty() {
            return Err(param("arms", "at least one arm is needed"));
        }
        for (i, a) in self.arms.iter().enumerate() {
            if self.arms[..i].contains(a) {
                return Err(param("arms", format!("{} is given twice", a.name())));
            }
        }
        if self.reacquire > self.min_slices {
            return Err(param(
                "reacquire",
                format!(
                    "{} is more than the fewest slices per stack ({})",
                    self.reacquire, self.min_slices
                ),
            ));
        }
        if !(0.0..=1.0).contains(&self.inject_flips) {
            return Err(param(
                "inject flips",
                format!("{} is not a probability in [0, 1]", self.inject_flips),
            ));
        }
        self.motion.validate()?;
        Ok(())
    }

    /// The flips injected into stack `n`'s navigators: decided from the
    /// stack's seed and the navigator index, so every arm gets the same.
    pub fn injection_of(&self, n: usize) -> FlipInjection {
        FlipInjection {
            probability: self.inject_flips,
            seed: crate::rng::derive_seed(self.base_seed.wrapping_add(n as u64), 3, 0x464c_4950),
        }
    }

    /// Gestational age of stack `n`.
    pub fn ga_of(&self, n: usize) -> f64 {
        if self.stacks <= 1 {
            return 0.5 * (self.ga_min_weeks + self.ga_max_weeks);
        }
        self.ga_min_weeks
            + (self.ga_max_weeks - self.ga_min_weeks) * n as f64 / (self.stacks - 1) as f64
    }

    /// Orientation of stack `n`: sagittal, coronal, axial, sagittal, ...
    pub fn orientation_of(n: usize) -> Orientation {
        [
            Orientation::Sagittal,
            Orientation::Coronal,
            Orientation::Axial,
        ][n % 3]
    }

    /// The scan of stack `n` and its brain grid (the phantom's brain
    /// decides the slice count).
    pub fn stack(&self, n: usize) -> Result<(ScanConfig, BrainGrid), StudyError> {
        let ga = self.ga_of(n);
        let seed = self.base_seed.wrapping_add(n as u64);
        let phantom = Phantom::sample(ga, seed)?;
        let brain = brain_grid(&phantom).ok_or(StudyError::NoBrain { seed })?;
        let orientation = Self::orientation_of(n);
        let normal: Vector3<f64> = orientation.rotation().matrix().column(2).into();
        let extent = brain.extent_along(&normal);
        let slices =
            ((extent / self.spacing_mm).ceil() as usize).clamp(self.min_slices, self.max_slices);
        let config = ScanConfig {
            ga_weeks: ga,
            seed,
            slices,
            orientation,
            thickness_mm: self.thickness_mm,
            spacing_mm: self.spacing_mm,
            motion: self.motion,
            slice_delay_s: self.slice_delay_s,
            pace: self.pace,
            record: self.record,
            label: format!("e3pose-sim study stack {n}"),
            reacquire: self.reacquire,
            ..Default::default()
        };
        Ok((config, brain))
    }
}

/// The phantom's true brain (label 1) on a 1 mm grid in the head frame,
/// cropped to its bounding box; `None` when it has no brain voxel.
pub fn brain_grid(phantom: &Phantom) -> Option<BrainGrid> {
    let r = phantom.head_radius_mm().ceil() as i64;
    let side = (2 * r + 1) as usize;
    BrainGrid::from_fn(
        [-r as f64; 3],
        BRAIN_GRID_MM,
        [side; 3],
        |p| matches!(phantom.fetal_tissue(&p), Some(t) if t.label() == LABEL_BRAIN),
    )
    .cropped()
}

/// One method's numbers on one stack.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MethodMetrics {
    pub coverage_gap: f64,
    pub irregularity_kl: Option<f64>,
    /// Mean over the slices scored both ways.
    pub obliqueness_deg: Option<f64>,
    pub offset_mm: Option<f64>,
}

/// One stack of the study.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StackResult {
    pub index: usize,
    pub seed: u64,
    pub ga_weeks: f64,
    pub orientation: String,
    pub slices: usize,
    /// Slices scored both ways (the server had sent a pose by then), first arm.
    pub scored_slices: usize,
    pub unprescribed: usize,
    pub brain_voxels: usize,
    /// The first arm's numbers (the single-arm report).
    pub e3pose: MethodMetrics,
    pub motion_blind: MethodMetrics,
    pub session_id: String,
    pub model_id: String,
    pub extra_replies: usize,
    /// Navigators sent with a half-turned affine (the same in every arm);
    /// their slices are scored as acquired, with what the server prescribed.
    pub injected_flips: Vec<u32>,
    /// Every arm on this stack, in the configured order.
    pub arms: Vec<ArmResult>,
}

/// One arm's run of one stack.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ArmResult {
    pub arm: String,
    pub e3pose: MethodMetrics,
    /// Motion-blind prescriptions from this run's first returned pose.
    pub motion_blind: MethodMetrics,
    pub scored_slices: usize,
    pub unprescribed: usize,
    pub status_counts: std::collections::BTreeMap<String, usize>,
    /// Mean pose error of the replies against the true pose at navigator time.
    pub pose_error_deg: Option<f64>,
    pub pose_error_mm: Option<f64>,
    /// The slices after injected flips, as acquired.
    pub flipped_slices: Vec<FlippedSlice>,
    /// Per slice, in order: the reply's status and the slice's obliqueness
    /// (° against the true target; None while unprescribed).
    pub slice_statuses: Vec<String>,
    pub slice_obliqueness_deg: Vec<Option<f64>>,
    pub session_id: String,
    pub extra_replies: usize,
    /// The end-of-stack re-acquisition, scored on the true brain.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reacquisition: Option<ReacquisitionScore>,
}

/// The coverage gap after the stack and after each rule's re-acquisition,
/// on the phantom's true brain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReacquisitionScore {
    pub count: usize,
    pub listed: Vec<u32>,
    pub reasons: Vec<String>,
    pub random: Vec<u32>,
    pub worst_motion: Vec<u32>,
    /// The server's own estimates (its brain, its poses).
    pub server_gap: Option<f64>,
    pub server_gap_after: Option<f64>,
    pub gap_none: f64,
    pub gap_listed: f64,
    pub gap_random: f64,
    pub gap_worst_motion: f64,
}

/// What became of the slice after an injected flip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlippedSlice {
    pub index: u32,
    pub status: String,
    pub reason: String,
    pub pose_error_deg: Option<f64>,
    pub obliqueness_deg: Option<f64>,
    pub offset_mm: Option<f64>,
}

/// One metric over the stacks, both ways, with the paired test.
#[derive(Debug, Clone, Serialize)]
pub struct MetricComparison {
    pub metric: &'static str,
    pub unit: &'static str,
    /// Stacks with the metric defined both ways.
    pub n: usize,
    pub e3pose_mean: Option<f64>,
    pub e3pose_sd: Option<f64>,
    pub blind_mean: Option<f64>,
    pub blind_sd: Option<f64>,
    pub wilcoxon: Option<Wilcoxon>,
}

/// One metric, one arm against motion-blind or against another arm, paired
/// over the stacks where both are defined.
#[derive(Debug, Clone, Serialize)]
pub struct ArmComparison {
    pub metric: &'static str,
    pub unit: &'static str,
    /// "raw", "tracked", ...
    pub a: &'static str,
    /// "motion-blind" (a's own run) or another arm's name.
    pub b: &'static str,
    pub n: usize,
    pub a_mean: Option<f64>,
    pub a_sd: Option<f64>,
    pub b_mean: Option<f64>,
    pub b_sd: Option<f64>,
    /// Mean of a − b over the pairs.
    pub mean_difference: Option<f64>,
    pub wilcoxon: Option<Wilcoxon>,
}

/// Everything study.json holds.
#[derive(Debug, Clone, Serialize)]
pub struct StudyReport {
    pub definitions: StudyDefinitions,
    /// The first arm against motion-blind (the single-arm table).
    pub comparisons: Vec<MetricComparison>,
    /// With more than one arm or injected flips: every arm against
    /// motion-blind, then tracked and tracked + predicted against raw.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub arm_comparisons: Vec<ArmComparison>,
    /// With re-acquisition: the first arm's coverage gap after each rule,
    /// paired over the stacks.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub reacquisition_comparisons: Vec<ArmComparison>,
    pub stacks: Vec<StackResult>,
    #[serde(skip)]
    pub maps: Vec<CoverageMap>,
}

/// The study's settings as run, for the reader of study.json.
#[derive(Debug, Clone, Serialize)]
pub struct StudyDefinitions {
    pub stacks: usize,
    pub base_seed: u64,
    pub ga_range_weeks: [f64; 2],
    pub thickness_mm: f64,
    pub spacing_mm: f64,
    pub slice_range: [usize; 2],
    pub in_plane_fov_mm: f64,
    pub in_plane_pixel_mm: f64,
    pub tr_s: f64,
    pub slice_delay_s: f64,
    pub navigator_voxel_mm: f64,
    pub psf: String,
    pub coverage_gap: String,
    pub irregularity: String,
    pub obliqueness: String,
    pub offset: String,
    pub wilcoxon: String,
    pub arms: Vec<&'static str>,
    pub inject_flips: f64,
    pub injection: String,
    pub reacquire: usize,
    pub reacquisition: String,
}

/// A coverage map kept for the pictures (first stacks only).
#[derive(Debug, Clone)]
pub struct CoverageMap {
    pub stack: usize,
    pub orientation: Orientation,
    pub grid: BrainGrid,
    pub e3pose: Vec<f64>,
    pub blind: Vec<f64>,
}

/// Pictures are kept for this many stacks (one per orientation).
pub const MAPS_KEPT: usize = 3;

/// Scores one finished run of a stack: the arm's numbers and its coverage map.
pub fn score_arm(
    arm: Arm,
    index: usize,
    config: &ScanConfig,
    brain: &BrainGrid,
    report: &ScanReport,
    fov_mm: f64,
    injected: &[u32],
) -> (ArmResult, CoverageMap) {
    let psf = SlicePsf {
        fwhm_mm: config.thickness_mm,
        fov_mm,
    };
    let e3: Vec<Plane> = report.acquired.iter().map(|a| a.e3pose_head).collect();
    let bl: Vec<Plane> = report.acquired.iter().map(|a| a.blind_head).collect();
    let e3_sum = summed_psf(brain, &e3, &psf);
    let bl_sum = summed_psf(brain, &bl, &psf);
    let (ce, cb) = (coverage(brain, &e3_sum), coverage(brain, &bl_sum));
    let s = &report.summary;
    let mean = |x: &Option<crate::stats::Summary>| x.map(|v| v.mean);
    let flipped_slices = injected
        .iter()
        .filter_map(|&k| report.slices.iter().find(|r| r.index == k))
        .map(|r| FlippedSlice {
            index: r.index,
            status: r.status.to_string(),
            reason: r.reason.clone(),
            pose_error_deg: r.pose_error_deg,
            obliqueness_deg: r.obliqueness_deg,
            offset_mm: r.offset_mm,
        })
        .collect();
    let result = ArmResult {
        arm: arm.name().to_string(),
        e3pose: MethodMetrics {
            coverage_gap: ce.gap,
            irregularity_kl: ce.irregularity_kl,
            obliqueness_deg: mean(&s.obliqueness_deg),
            offset_mm: mean(&s.offset_mm),
        },
        motion_blind: MethodMetrics {
            coverage_gap: cb.gap,
            irregularity_kl: cb.irregularity_kl,
            obliqueness_deg: mean(&s.blind_obliqueness_deg),
            offset_mm: mean(&s.blind_offset_mm),
        },
        scored_slices: s.obliqueness_deg.map_or(0, |o| o.n),
        unprescribed: s.unprescribed,
        status_counts: s.status_counts.clone(),
        pose_error_deg: mean(&s.pose_error_deg),
        pose_error_mm: mean(&s.pose_error_mm),
        flipped_slices,
        slice_statuses: report.slices.iter().map(|r| r.status.to_string()).collect(),
        slice_obliqueness_deg: report.slices.iter().map(|r| r.obliqueness_deg).collect(),
        session_id: report.session_id.clone(),
        extra_replies: report.extra_replies,
        reacquisition: report.reacquisition.as_ref().map(|r| {
            let gap_with = |extra: &[Plane]| {
                let mut sum = e3_sum.clone();
                for p in extra {
                    add_slice(brain, &mut sum, p, &psf);
                }
                coverage(brain, &sum).gap
            };
            ReacquisitionScore {
                count: r.count,
                listed: r.listed.clone(),
                reasons: r.reasons.clone(),
                random: r.random.clone(),
                worst_motion: r.worst_motion.clone(),
                server_gap: r.server_gap,
                server_gap_after: r.server_gap_after,
                gap_none: ce.gap,
                gap_listed: gap_with(&r.landed[0]),
                gap_random: gap_with(&r.landed[1]),
                gap_worst_motion: gap_with(&r.landed[2]),
            }
        }),
    };
    let map = CoverageMap {
        stack: index,
        orientation: config.orientation,
        grid: brain.clone(),
        e3pose: e3_sum,
        blind: bl_sum,
    };
    (result, map)
}

/// Scores one finished stack run in a single arm.
pub fn score_stack(
    index: usize,
    config: &ScanConfig,
    brain: &BrainGrid,
    report: &ScanReport,
    fov_mm: f64,
) -> (StackResult, CoverageMap) {
    let arm = match config.tracking {
        None | Some(v1::Tracking::Unspecified) => Arm::ServerDefault,
        Some(v1::Tracking::Raw) => Arm::Raw,
        Some(v1::Tracking::Tracked) => Arm::Tracked,
        Some(v1::Tracking::Predicted) => Arm::Predicted,
    };
    let (result, map) = score_arm(arm, index, config, brain, report, fov_mm, &[]);
    (
        stack_result(
            index,
            config,
            brain,
            &report.model_id,
            Vec::new(),
            vec![result],
        ),
        map,
    )
}

/// A stack's record from its arms (the first arm fills the single-arm fields).
fn stack_result(
    index: usize,
    config: &ScanConfig,
    brain: &BrainGrid,
    model_id: &str,
    injected_flips: Vec<u32>,
    arms: Vec<ArmResult>,
) -> StackResult {
    let first = &arms[0];
    StackResult {
        index,
        seed: config.seed,
        ga_weeks: config.ga_weeks,
        orientation: config.orientation.name().to_string(),
        slices: config.slices,
        scored_slices: first.scored_slices,
        unprescribed: first.unprescribed,
        brain_voxels: brain.brain_voxels(),
        e3pose: first.e3pose,
        motion_blind: first.motion_blind,
        session_id: first.session_id.clone(),
        model_id: model_id.to_string(),
        extra_replies: arms.iter().map(|a| a.extra_replies).sum(),
        injected_flips,
        arms,
    }
}

/// Reads one metric of one method.
pub type Getter = fn(&MethodMetrics) -> Option<f64>;

/// The per-metric table over stacks.
pub fn compare(stacks: &[StackResult]) -> Result<Vec<MetricComparison>, StatsError> {
    METRICS
        .into_iter()
        .map(|(metric, unit, get)| {
            let (e, b): (Vec<f64>, Vec<f64>) = stacks
                .iter()
                .filter_map(|s| Some((get(&s.e3pose)?, get(&s.motion_blind)?)))
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .unzip();
            let (em, bm) = (mean_sd(&e), mean_sd(&b));
            let wilcoxon = if e.is_empty() {
                None
            } else {
                Some(wilcoxon_signed_rank(&e, &b)?)
            };
            Ok(MetricComparison {
                metric,
                unit,
                n: e.len(),
                e3pose_mean: em.map(|m| m.0),
                e3pose_sd: em.map(|m| m.1),
                blind_mean: bm.map(|m| m.0),
                blind_sd: bm.map(|m| m.1),
                wilcoxon,
            })
        })
        .collect()
}

/// The study's four metrics: name, unit, getter.
pub const METRICS: [(&str, &str, Getter); 4] = [
    ("coverage gap", "fraction", |m| Some(m.coverage_gap)),
    ("obliqueness", "deg", |m| m.obliqueness_deg),
    ("coverage irregularity KL", "nats", |m| m.irregularity_kl),
    ("slice offset", "mm", |m| m.offset_mm),
];

/// Which side of a paired arm comparison.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The named arm's closed-loop prescriptions.
    Arm(&'static str),
    /// The named arm's own motion-blind prescriptions.
    BlindOf(&'static str),
}

impl Side {
    fn get(self, stack: &StackResult, get: Getter) -> Option<f64> {
        let (name, blind) = match self {
            Side::Arm(n) => (n, false),
            Side::BlindOf(n) => (n, true),
        };
        let arm = stack.arms.iter().find(|a| a.arm == name)?;
        get(if blind {
            &arm.motion_blind
        } else {
            &arm.e3pose
        })
    }
}

/// The values of one metric on both sides, paired by stack: only stacks where
/// both sides ran and the metric is finite both ways, in stack order.
pub fn paired(stacks: &[StackResult], a: Side, b: Side, get: Getter) -> (Vec<f64>, Vec<f64>) {
    stacks
        .iter()
        .filter_map(|s| Some((a.get(s, get)?, b.get(s, get)?)))
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .unzip()
}

/// One paired comparison of one metric.
pub fn compare_sides(
    stacks: &[StackResult],
    (metric, unit, get): (&'static str, &'static str, Getter),
    a: Side,
    b: Side,
) -> Result<ArmComparison, StatsError> {
    let (x, y) = paired(stacks, a, b, get);
    let (xm, ym) = (mean_sd(&x), mean_sd(&y));
    let wilcoxon = if x.is_empty() {
        None
    } else {
        Some(wilcoxon_signed_rank(&x, &y)?)
    };
    let name = |s: Side| match s {
        Side::Arm(n) => n,
        Side::BlindOf(_) => "motion-blind",
    };
    Ok(ArmComparison {
        metric,
        unit,
        a: name(a),
        b: name(b),
        n: x.len(),
        a_mean: xm.map(|m| m.0),
        a_sd: xm.map(|m| m.1),
        b_mean: ym.map(|m| m.0),
        b_sd: ym.map(|m| m.1),
        mean_difference: (!x.is_empty())
            .then(|| x.iter().zip(&y).map(|(p, q)| p - q).sum::<f64>() / x.len() as f64),
        wilcoxon,
    })
}

/// Per metric: every arm against its motion-blind, then tracked and
/// tracked + predicted against raw (where those arms ran).
pub fn compare_arms(
    stacks: &[StackResult],
    arms: &[Arm],
) -> Result<Vec<ArmComparison>, StatsError> {
    let mut out = Vec::new();
    for metric in METRICS {
        for a in arms {
            out.push(compare_sides(
                stacks,
                metric,
                Side::Arm(a.name()),
                Side::BlindOf(a.name()),
            )?);
        }
        if arms.contains(&Arm::Raw) {
            for a in [Arm::Predicted, Arm::Tracked] {
                if arms.contains(&a) {
                    out.push(compare_sides(
                        stacks,
                        metric,
                        Side::Arm(a.name()),
                        Side::Arm(Arm::Raw.name()),
                    )?);
                }
            }
        }
    }
    Ok(out)
}

/// A re-acquisition rule's name and its coverage gap.
pub type RuleGap = (&'static str, fn(&ReacquisitionScore) -> f64);

/// The re-acquisition rules' coverage gaps.
pub const REACQUISITION_RULES: [RuleGap; 4] = [
    ("server list", |r| r.gap_listed),
    ("random", |r| r.gap_random),
    ("worst motion", |r| r.gap_worst_motion),
    ("no re-acquisition", |r| r.gap_none),
];

/// The first arm's coverage gap after re-acquisition: the server's list
/// against random, worst-motion and none, and those against none, paired
/// over the stacks that re-acquired.
pub fn compare_reacquisition(stacks: &[StackResult]) -> Result<Vec<ArmComparison>, StatsError> {
    let scores: Vec<&ReacquisitionScore> = stacks
        .iter()
        .filter_map(|s| s.arms.first()?.reacquisition.as_ref())
        .collect();
    if scores.is_empty() {
        return Ok(Vec::new());
    }
    let [listed, random, worst, none] = REACQUISITION_RULES;
    let mut out = Vec::new();
    for (a, b) in [
        (listed, random),
        (listed, worst),
        (listed, none),
        (random, none),
        (worst, none),
    ] {
        let x: Vec<f64> = scores.iter().map(|r| a.1(r)).collect();
        let y: Vec<f64> = scores.iter().map(|r| b.1(r)).collect();
        let (xm, ym) = (mean_sd(&x), mean_sd(&y));
        out.push(ArmComparison {
            metric: "coverage gap after re-acquisition",
            unit: "fraction",
            a: a.0,
            b: b.0,
            n: x.len(),
            a_mean: xm.map(|m| m.0),
            a_sd: xm.map(|m| m.1),
            b_mean: ym.map(|m| m.0),
            b_sd: ym.map(|m| m.1),
            mean_difference: Some(
                x.iter().zip(&y).map(|(p, q)| p - q).sum::<f64>() / x.len() as f64,
            ),
            wilcoxon: Some(wilcoxon_signed_rank(&x, &y)?),
        });
    }
    Ok(out)
}

fn definitions(c: &StudyConfig) -> StudyDefinitions {
    StudyDefinitions {
        stacks: c.stacks,
        base_seed: c.base_seed,
        ga_range_weeks: [c.ga_min_weeks, c.ga_max_weeks],
        thickness_mm: c.thickness_mm,
        spacing_mm: c.spacing_mm,
        slice_range: [c.min_slices, c.max_slices],
        in_plane_fov_mm: c.fov_mm,
        in_plane_pixel_mm: 1.0,
        tr_s: c.motion.tr_s,
        slice_delay_s: c.slice_delay_s,
        navigator_voxel_mm: crate::acquisition::NAVIGATOR_VOXEL_MM,
        psf: format!(
            "Gaussian along the slice normal, FWHM = slice thickness, 0 below {PSF_FLOOR} of \
             peak and outside the square in-plane FOV"
        ),
        coverage_gap: "fraction of true-brain voxels (1 mm head-frame grid over the brain's \
                       bounding box) whose summed slice PSF is 0; slices placed where \
                       acquired relative to the moving head"
            .into(),
        irregularity: "KL(p_C || uniform) in nats over brain voxels, p_C = summed PSF / its \
                       sum; zero-coverage voxels contribute 0"
            .into(),
        obliqueness: "full rotation between acquired and target slice frames (core \
                      obliqueness), mean over slices scored both ways"
            .into(),
        offset: "distance between acquired and target slice centres, mean over slices \
                 scored both ways"
            .into(),
        wilcoxon: "paired two-sided signed-rank test over stacks; zero differences dropped; \
                   exact when <= 50 pairs remain with no zeros and no ties, else normal \
                   approximation with tie-corrected variance, no continuity correction"
            .into(),
        arms: c.arms.iter().map(|a| a.name()).collect(),
        inject_flips: c.inject_flips,
        injection: "with this probability per navigator (seeded by the stack, the same in \
                    every arm), the navigator is sent with its affine turned by 180 degrees \
                    about the axis through its FOV centre along its third voxel axis; the \
                    voxels are unchanged, the head did not move, and the slice it prescribes \
                    is scored as acquired"
            .into(),
        reacquire: c.reacquire,
        reacquisition: "after the stack, N more navigators (at (K + i) TR, the head still \
                        moving); navigator i carries the server's i-th listed slice (its \
                        Reacquisition call, made with the last slice's plane), and each rule's \
                        i-th slice is prescribed with the pose that navigator returned and \
                        acquired a slice delay later at the head's then-pose; rules: the \
                        server's list, N distinct random slices (seeded by the stack), and the \
                        N slices with the largest true head rotation between navigator and \
                        slice (ties: translation); the gap is the coverage gap of the stack's \
                        slices plus the rule's, on the phantom's true brain"
            .into(),
    }
}

/// Progress of a running study.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StudyProgress {
    /// A stack starts: its index and slice count.
    Stack { index: usize, slices: usize },
    /// An arm of stack `index` starts (only with more than one arm).
    Arm { index: usize, arm: Arm },
    /// One more slice is done.
    Slice,
}

/// Runs every stack in every arm over a fresh link from `connect(stack
/// index)` (wrapped to inject the configured flips), scores it, and builds
/// the comparisons.
pub async fn run_slice_study<L, F, Fut>(
    connect: F,
    config: &StudyConfig,
    progress: impl FnMut(StudyProgress),
) -> Result<StudyReport, StudyError>
where
    L: PoseLink,
    F: Fn(usize) -> Fut,
    Fut: std::future::Future<Output = Result<L, LinkError>>,
{
    run_slice_study_with(connect, config, progress, |_| {}).await
}

/// [`run_slice_study`], handing each stack's result to `on_stack` as soon
/// as it is scored (for a partial record of a long study).
pub async fn run_slice_study_with<L, F, Fut>(
    connect: F,
    config: &StudyConfig,
    mut progress: impl FnMut(StudyProgress),
    mut on_stack: impl FnMut(&StackResult),
) -> Result<StudyReport, StudyError>
where
    L: PoseLink,
    F: Fn(usize) -> Fut,
    Fut: std::future::Future<Output = Result<L, LinkError>>,
{
    config.validate()?;
    let mut stacks = Vec::with_capacity(config.stacks);
    let mut maps = Vec::new();
    for n in 0..config.stacks {
        let (scan, brain) = config.stack(n)?;
        progress(StudyProgress::Stack {
            index: n,
            slices: scan.slices,
        });
        let mut arms = Vec::with_capacity(config.arms.len());
        let mut injected_flips: Option<Vec<u32>> = None;
        let mut model_id = String::new();
        for (a, &arm) in config.arms.iter().enumerate() {
            if config.arms.len() > 1 {
                progress(StudyProgress::Arm { index: n, arm });
            }
            let mut scan = scan.clone();
            scan.tracking = arm.tracking();
            if arm != Arm::ServerDefault {
                scan.label = format!("{} ({})", scan.label, arm.name());
            }
            let mut link = FlipLink::new(connect(n).await?, config.injection_of(n));
            let report = run_scan(&mut link, &scan, |_| progress(StudyProgress::Slice)).await?;
            let injected = link.injected().to_vec();
            match &injected_flips {
                None => injected_flips = Some(injected.clone()),
                Some(first) if *first != injected => {
                    return Err(param(
                        "inject flips",
                        format!("stack {n}: arms flipped different navigators"),
                    ));
                }
                Some(_) => {}
            }
            let (result, map) = score_arm(arm, n, &scan, &brain, &report, config.fov_mm, &injected);
            if a == 0 {
                model_id = report.model_id.clone();
                if maps.len() < MAPS_KEPT {
                    maps.push(map);
                }
            }
            arms.push(result);
        }
        stacks.push(stack_result(
            n,
            &scan,
            &brain,
            &model_id,
            injected_flips.unwrap_or_default(),
            arms,
        ));
        on_stack(&stacks[stacks.len() - 1]);
    }
    let mut report = report_from_stacks(config, stacks)?;
    report.maps = maps;
    Ok(report)
}

/// The report (without coverage maps) of stacks already run under `config`,
/// e.g. read back from a study's stacks.partial.jsonl.
pub fn report_from_stacks(
    config: &StudyConfig,
    stacks: Vec<StackResult>,
) -> Result<StudyReport, StudyError> {
    let arm_comparisons = if config.arms.len() > 1 || config.inject_flips > 0.0 {
        compare_arms(&stacks, &config.arms)?
    } else {
        Vec::new()
    };
    let mut definitions = definitions(config);
    definitions.stacks = stacks.len();
    Ok(StudyReport {
        definitions,
        comparisons: compare(&stacks)?,
        arm_comparisons,
        reacquisition_comparisons: compare_reacquisition(&stacks)?,
        stacks,
        maps: Vec::new(),
    })
}

/// The markdown table (and a few lines around it).
pub fn markdown(report: &StudyReport) -> String {
    let d = &report.definitions;
    let models: std::collections::BTreeSet<&str> =
        report.stacks.iter().map(|s| s.model_id.as_str()).collect();
    let mut out = String::from("# Slice-prescription simulation study\n\n");
    out.push_str(&format!(
        "{} stacks (sagittal/coronal/axial in turn), seeds {}.., GA {}–{} weeks, {} mm thick \
         slices every {} mm, {}–{} slices sized to the brain, {} mm in-plane FOV at 1 mm, \
         {} mm navigator before each slice, TR {} s, navigator → slice {} s. Model: {}.\n\n",
        d.stacks,
        d.base_seed,
        d.ga_range_weeks[0],
        d.ga_range_weeks[1],
        d.thickness_mm,
        d.spacing_mm,
        d.slice_range[0],
        d.slice_range[1],
        d.in_plane_fov_mm,
        d.navigator_voxel_mm,
        d.tr_s,
        d.slice_delay_s,
        models.into_iter().collect::<Vec<_>>().join(", ")
    ));
    if d.arms.len() > 1 || d.arms.first() != Some(&Arm::ServerDefault.name()) {
        out.push_str(&format!("Arms: {}. ", d.arms.join(", ")));
    }
    if d.inject_flips > 0.0 {
        let flips: usize = report.stacks.iter().map(|s| s.injected_flips.len()).sum();
        let navs: usize = report.stacks.iter().map(|s| s.slices).sum();
        out.push_str(&format!(
            "Injected flips: probability {} per navigator, {} of {} navigators ({} of {} \
             stacks had at least one); {}.",
            d.inject_flips,
            flips,
            navs,
            report
                .stacks
                .iter()
                .filter(|s| !s.injected_flips.is_empty())
                .count(),
            report.stacks.len(),
            d.injection
        ));
    }
    if !out.ends_with("\n\n") {
        out.push_str("\n\n");
    }
    if let Some(first) = d.arms.first() {
        out.push_str(&format!("## First arm ({first}) against motion-blind\n\n"));
    }
    out.push_str(
        "| metric | e3pose mean ± sd | motion-blind mean ± sd | Wilcoxon p | n |\n\
         |---|---|---|---|---|\n",
    );
    for c in &report.comparisons {
        out.push_str(&format!(
            "| {} ({}) | {} | {} | {} | {} |\n",
            c.metric,
            c.unit,
            mean_sd_text(c.e3pose_mean, c.e3pose_sd),
            mean_sd_text(c.blind_mean, c.blind_sd),
            wilcoxon_text(c.wilcoxon),
            c.n
        ));
    }
    if !report.arm_comparisons.is_empty() {
        out.push_str(
            "\n## Arms\n\nPaired over the stacks (n) where both sides are defined; each arm \
             against the motion-blind prescriptions of its own run, and tracked arms against \
             raw. Δ = mean of (a − b).\n\n\
             | metric | a | b | a mean ± sd | b mean ± sd | Δ | Wilcoxon p | n |\n\
             |---|---|---|---|---|---|---|---|\n",
        );
        for c in &report.arm_comparisons {
            out.push_str(&comparison_row(c));
        }
        out.push_str(&arm_status_table(report));
    }
    if !report.reacquisition_comparisons.is_empty() {
        out.push_str(&format!(
            "\n## Re-acquisition of {} slices after each stack (first arm)\n\n\
             Paired over the stacks; Δ = mean of (a − b); a negative Δ is a smaller gap \
             for a.\n\n\
             | metric | a | b | a mean ± sd | b mean ± sd | Δ | Wilcoxon p | n |\n\
             |---|---|---|---|---|---|---|---|\n",
            d.reacquire
        ));
        for c in &report.reacquisition_comparisons {
            out.push_str(&comparison_row(c));
        }
        out.push_str(&reacquisition_reasons(report));
    }
    out.push_str(&format!(
        "\nDefinitions. PSF: {}. Coverage gap: {}. Irregularity: {}. Obliqueness: {}. \
         Offset: {}. Wilcoxon: {}.\n\nEvery per-stack number is in study.json.\n",
        d.psf, d.coverage_gap, d.irregularity, d.obliqueness, d.offset, d.wilcoxon
    ));
    out
}

fn mean_sd_text(m: Option<f64>, sd: Option<f64>) -> String {
    match (m, sd) {
        (Some(m), Some(s)) => format!("{} ± {}", sig(m), sig(s)),
        _ => "–".into(),
    }
}

fn wilcoxon_text(w: Option<Wilcoxon>) -> String {
    w.map_or("–".into(), |w| {
        format!(
            "{} ({})",
            sig(w.p_value),
            match w.method {
                crate::stats::WilcoxonMethod::Exact => "exact",
                crate::stats::WilcoxonMethod::Normal => "normal approx.",
            }
        )
    })
}

/// One row of a paired-comparison table.
fn comparison_row(c: &ArmComparison) -> String {
    format!(
        "| {} ({}) | {} | {} | {} | {} | {} | {} | {} |\n",
        c.metric,
        c.unit,
        c.a,
        c.b,
        mean_sd_text(c.a_mean, c.a_sd),
        mean_sd_text(c.b_mean, c.b_sd),
        c.mean_difference.map_or("–".into(), sig),
        wilcoxon_text(c.wilcoxon),
        c.n
    )
}

/// What the server listed, by reason, and how its own gap estimate compares.
fn reacquisition_reasons(report: &StudyReport) -> String {
    let scores: Vec<&ReacquisitionScore> = report
        .stacks
        .iter()
        .filter_map(|s| s.arms.first()?.reacquisition.as_ref())
        .collect();
    let mut reasons = std::collections::BTreeMap::<&str, usize>::new();
    for r in &scores {
        for why in &r.reasons {
            *reasons.entry(why.as_str()).or_default() += 1;
        }
    }
    let listed: usize = scores.iter().map(|r| r.listed.len()).sum();
    let asked: usize = scores.iter().map(|r| r.count).sum();
    let est: Vec<(f64, f64)> = scores
        .iter()
        .filter_map(|r| Some((r.server_gap?, r.gap_none)))
        .collect();
    let mae = (!est.is_empty())
        .then(|| est.iter().map(|(a, b)| (a - b).abs()).sum::<f64>() / est.len() as f64);
    format!(
        "\nThe server listed {listed} of the {asked} slices asked for ({}); where it listed \
         fewer, the extra navigators carried random slices. Its own gap estimate (its brain, \
         its poses) was known on {} stacks, {} from the true gap on average.\n",
        reasons
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", "),
        est.len(),
        mae.map_or("–".into(), |m| format!("{} (absolute)", sig(m)))
    )
}

/// Per arm: the reply statuses over all navigators, the mean pose error, and
/// what the slices after injected flips looked like.
fn arm_status_table(report: &StudyReport) -> String {
    let Some(first) = report.stacks.first() else {
        return String::new();
    };
    let mut out = String::from(
        "\n| arm | statuses (all navigators) | pose error ° (mean of stack means) | \
         slices after a flip: obliqueness ° mean (max) | their statuses |\n\
         |---|---|---|---|---|\n",
    );
    for (i, arm) in first.arms.iter().enumerate() {
        let runs: Vec<&ArmResult> = report.stacks.iter().filter_map(|s| s.arms.get(i)).collect();
        let mut statuses = std::collections::BTreeMap::<String, usize>::new();
        let mut flip_statuses = std::collections::BTreeMap::<&str, usize>::new();
        for r in &runs {
            for (k, v) in &r.status_counts {
                *statuses.entry(k.clone()).or_default() += v;
            }
            for f in &r.flipped_slices {
                *flip_statuses.entry(f.status.as_str()).or_default() += 1;
            }
        }
        let pose: Vec<f64> = runs.iter().filter_map(|r| r.pose_error_deg).collect();
        let flips: Vec<f64> = runs
            .iter()
            .flat_map(|r| r.flipped_slices.iter().filter_map(|f| f.obliqueness_deg))
            .collect();
        let join = |m: Vec<String>| {
            if m.is_empty() {
                "–".into()
            } else {
                m.join(", ")
            }
        };
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} |\n",
            arm.arm,
            join(statuses.iter().map(|(k, v)| format!("{k} {v}")).collect()),
            mean_sd(&pose).map_or("–".into(), |m| sig(m.0)),
            mean_sd(&flips).map_or("–".into(), |m| format!(
                "{} ({})",
                sig(m.0),
                sig(flips.iter().cloned().fold(f64::NEG_INFINITY, f64::max))
            )),
            join(
                flip_statuses
                    .iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect()
            ),
        ));
    }
    out
}

/// Four significant digits, without scientific notation for ordinary sizes.
fn sig(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let mag = v.abs().log10().floor() as i32;
    if !(-4..6).contains(&mag) {
        return format!("{v:.3e}");
    }
    let decimals = (3 - mag).max(0) as usize;
    format!("{v:.decimals$}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_checks_give_errors() {
        let bad = StudyConfig {
            stacks: 0,
            ..Default::default()
        };
        assert!(matches!(bad.validate(), Err(StudyError::Param { .. })));
        let bad = StudyConfig {
            ga_min_weeks: 30.0,
            ga_max_weeks: 20.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let bad = StudyConfig {
            thickness_mm: f64::NAN,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let c = StudyConfig::default();
        assert_eq!(c.ga_of(0), 20.0);
        assert_eq!(c.ga_of(59), 38.0);
        assert_eq!(StudyConfig::orientation_of(4), Orientation::Coronal);
    }

    fn metrics(gap: f64, obl: Option<f64>) -> MethodMetrics {
        MethodMetrics {
            coverage_gap: gap,
            irregularity_kl: Some(gap),
            obliqueness_deg: obl,
            offset_mm: Some(1.0),
        }
    }

    fn arm_result(arm: Arm, e3: MethodMetrics, blind: MethodMetrics) -> ArmResult {
        ArmResult {
            arm: arm.name().to_string(),
            e3pose: e3,
            motion_blind: blind,
            scored_slices: 1,
            unprescribed: 0,
            status_counts: Default::default(),
            pose_error_deg: None,
            pose_error_mm: None,
            flipped_slices: Vec::new(),
            slice_statuses: Vec::new(),
            slice_obliqueness_deg: Vec::new(),
            session_id: String::new(),
            extra_replies: 0,
            reacquisition: None,
        }
    }

    fn stack(index: usize, arms: Vec<ArmResult>) -> StackResult {
        StackResult {
            index,
            seed: index as u64,
            ga_weeks: 30.0,
            orientation: "axial".into(),
            slices: 1,
            scored_slices: 1,
            unprescribed: 0,
            brain_voxels: 1,
            e3pose: arms[0].e3pose,
            motion_blind: arms[0].motion_blind,
            session_id: String::new(),
            model_id: String::new(),
            extra_replies: 0,
            injected_flips: Vec::new(),
            arms,
        }
    }

    #[test]
    fn arms_are_paired_by_stack_and_only_where_both_are_defined() {
        let blind = |g| metrics(g, Some(50.0));
        // The arms are stored in different orders on different stacks: the
        // pairing goes by name, not by position.
        let stacks = vec![
            stack(
                0,
                vec![
                    arm_result(Arm::Raw, metrics(0.1, Some(10.0)), blind(0.5)),
                    arm_result(Arm::Tracked, metrics(0.2, Some(3.0)), blind(0.6)),
                ],
            ),
            stack(
                1,
                vec![
                    arm_result(Arm::Tracked, metrics(0.4, Some(4.0)), blind(0.7)),
                    arm_result(Arm::Raw, metrics(0.3, None), blind(0.8)),
                ],
            ),
            // No tracked run on this stack.
            stack(
                2,
                vec![arm_result(Arm::Raw, metrics(0.9, Some(30.0)), blind(0.9))],
            ),
            stack(
                3,
                vec![
                    arm_result(Arm::Raw, metrics(0.05, Some(20.0)), blind(0.4)),
                    arm_result(Arm::Tracked, metrics(0.15, Some(f64::NAN)), blind(0.3)),
                ],
            ),
        ];
        let gap: Getter = |m| Some(m.coverage_gap);
        let obl: Getter = |m| m.obliqueness_deg;
        let (t, r) = (Side::Arm("tracked"), Side::Arm("raw"));
        assert_eq!(
            paired(&stacks, t, r, gap),
            (vec![0.2, 0.4, 0.15], vec![0.1, 0.3, 0.05])
        );
        // Stack 1 has no raw obliqueness, stack 3 a non-finite tracked one.
        assert_eq!(paired(&stacks, t, r, obl), (vec![3.0], vec![10.0]));
        // Each arm against the motion-blind of its own run.
        assert_eq!(
            paired(&stacks, t, Side::BlindOf("tracked"), gap),
            (vec![0.2, 0.4, 0.15], vec![0.6, 0.7, 0.3])
        );
        assert_eq!(
            paired(&stacks, r, Side::BlindOf("raw"), gap).1,
            vec![0.5, 0.8, 0.9, 0.4]
        );
        let c = compare_sides(&stacks, METRICS[0], t, r).expect("compare");
        assert_eq!((c.a, c.b, c.n), ("tracked", "raw", 3));
        assert!((c.mean_difference.expect("diff") - 0.1).abs() < 1e-12);
        let all = compare_arms(&stacks, &[Arm::Raw, Arm::Tracked]).expect("arms");
        // Per metric: raw and tracked against blind, tracked against raw.
        assert_eq!(all.len(), 4 * 3);
        assert_eq!(
            all[..3].iter().map(|c| (c.a, c.b)).collect::<Vec<_>>(),
            [
                ("raw", "motion-blind"),
                ("tracked", "motion-blind"),
                ("tracked", "raw")
            ]
        );
        // Without a raw arm there is nothing to compare against raw.
        assert_eq!(
            compare_arms(&stacks, &[Arm::Tracked]).expect("arms").len(),
            4
        );
    }

    #[test]
    fn arms_parse_and_map_to_the_tracking_option() {
        let arms: Vec<Arm> = ["raw", "tracked", "predicted", "default"]
            .iter()
            .map(|s| s.parse().expect("arm"))
            .collect();
        assert_eq!(
            arms.iter().map(|a| a.tracking()).collect::<Vec<_>>(),
            [
                Some(v1::Tracking::Raw),
                Some(v1::Tracking::Tracked),
                Some(v1::Tracking::Predicted),
                None
            ]
        );
        assert!("kalman".parse::<Arm>().is_err());
        let twice = StudyConfig {
            arms: vec![Arm::Raw, Arm::Raw],
            ..Default::default()
        };
        assert!(twice.validate().is_err());
        let bad = StudyConfig {
            inject_flips: 1.5,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        // The injection depends on the stack only: every arm gets the same.
        let c = StudyConfig {
            inject_flips: 0.2,
            ..Default::default()
        };
        assert_eq!(c.injection_of(3), c.injection_of(3));
        assert_ne!(c.injection_of(3).seed, c.injection_of(4).seed);
    }

    #[test]
    fn sig_formats() {
        assert_eq!(sig(0.012345), "0.01235");
        assert_eq!(sig(97.31), "97.31");
        assert_eq!(sig(0.0), "0");
    }
}
