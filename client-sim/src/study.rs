//! The slice-prescription simulation study: many closed-loop stacks on test
//! phantoms across gestational age, each scored for E(3)-Pose prescriptions
//! and for motion-blind ones on the same head trajectory.
//!
//! Per stack and method:
//! - coverage gap: the fraction of the phantom's true brain voxels (1 mm grid
//!   in the head frame over the brain's bounding box) where the summed slice
//!   PSFs are exactly 0;
//! - coverage irregularity: KL(p_C ‖ U) in nats, where p_C(v) = C(v) / Σ C
//!   over brain voxels v, C the summed PSF, and U uniform over the brain
//!   voxels; voxels with C = 0 contribute 0 (0 ln 0 = 0), so gaps raise it
//!   by concentrating the mass; undefined (None) when C is 0 everywhere;
//! - obliqueness (°) and slice offset (mm) against the true target, the mean
//!   over the slices scored both ways (core `obliqueness`, `slice_offset`).
//!
//! Slice PSF: a Gaussian along the slice normal with FWHM = the slice
//! thickness, set to 0 where it is below [`PSF_FLOOR`] of its peak (at
//! |d| > σ·√(2 ln 1000) ≈ 1.58 × FWHM/2), and 0 outside the slice's square
//! in-plane FOV. Each slice sits where it was acquired relative to the moving
//! head: the prescribed world plane taken into the head frame by the true
//! head pose at that slice's acquisition time.

use nalgebra::{Point3, Vector3};
use serde::Serialize;
use thiserror::Error;

use crate::link::{LinkError, PoseLink};
use crate::phantom::LABEL_BRAIN;
use crate::scan::{Pace, ScanConfig, ScanError, ScanReport, run_scan};
use crate::stats::{StatsError, Wilcoxon, mean_sd, wilcoxon_signed_rank};
use crate::{MotionModel, Phantom, SimError};
use e3pose_core::Plane;
use e3pose_core::geometry::Orientation;

/// The PSF is cut where it falls below this fraction of its peak.
pub const PSF_FLOOR: f64 = 1e-3;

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
        self.motion.validate()?;
        Ok(())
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
        let brain = BrainGrid::of(&phantom).ok_or(StudyError::NoBrain { seed })?;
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
            ..Default::default()
        };
        Ok((config, brain))
    }
}

/// The phantom's true brain (label 1) on a 1 mm grid in the head frame,
/// cropped to its bounding box.
#[derive(Debug, Clone, PartialEq)]
pub struct BrainGrid {
    /// Head-frame position (mm) of voxel [0, 0, 0].
    pub origin: [f64; 3],
    pub dims: [usize; 3],
    /// Row-major [i][j][k] (k fastest): inside the brain.
    pub inside: Vec<bool>,
}

impl BrainGrid {
    /// Samples the phantom's brain; `None` when it has no brain voxel.
    pub fn of(phantom: &Phantom) -> Option<BrainGrid> {
        let r = phantom.head_radius_mm().ceil() as i64;
        let side = (2 * r + 1) as usize;
        Self::from_fn(
            [-r as f64; 3],
            [side; 3],
            |p| matches!(phantom.fetal_tissue(&p), Some(t) if t.label() == LABEL_BRAIN),
        )
        .cropped()
    }

    /// A grid whose voxel v is inside when `inside(position of v)`.
    pub fn from_fn(
        origin: [f64; 3],
        dims: [usize; 3],
        inside: impl Fn(Point3<f64>) -> bool,
    ) -> BrainGrid {
        let mut bits = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for i in 0..dims[0] {
            for j in 0..dims[1] {
                for k in 0..dims[2] {
                    bits.push(inside(Point3::new(
                        origin[0] + i as f64 * BRAIN_GRID_MM,
                        origin[1] + j as f64 * BRAIN_GRID_MM,
                        origin[2] + k as f64 * BRAIN_GRID_MM,
                    )));
                }
            }
        }
        BrainGrid {
            origin,
            dims,
            inside: bits,
        }
    }

    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.dims[1] + j) * self.dims[2] + k
    }

    /// Head-frame position of voxel [i, j, k].
    pub fn position(&self, i: usize, j: usize, k: usize) -> Point3<f64> {
        Point3::new(
            self.origin[0] + i as f64 * BRAIN_GRID_MM,
            self.origin[1] + j as f64 * BRAIN_GRID_MM,
            self.origin[2] + k as f64 * BRAIN_GRID_MM,
        )
    }

    /// The grid cut to the bounding box of its inside voxels; `None` if none.
    pub fn cropped(&self) -> Option<BrainGrid> {
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for i in 0..self.dims[0] {
            for j in 0..self.dims[1] {
                for k in 0..self.dims[2] {
                    if self.inside[self.index(i, j, k)] {
                        for (a, v) in [i, j, k].into_iter().enumerate() {
                            lo[a] = lo[a].min(v);
                            hi[a] = hi[a].max(v);
                        }
                    }
                }
            }
        }
        if lo[0] == usize::MAX {
            return None;
        }
        let dims = [0, 1, 2].map(|a| hi[a] - lo[a] + 1);
        let origin = self.position(lo[0], lo[1], lo[2]);
        let mut inside = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
        for i in lo[0]..=hi[0] {
            for j in lo[1]..=hi[1] {
                for k in lo[2]..=hi[2] {
                    inside.push(self.inside[self.index(i, j, k)]);
                }
            }
        }
        Some(BrainGrid {
            origin: [origin.x, origin.y, origin.z],
            dims,
            inside,
        })
    }

    pub fn brain_voxels(&self) -> usize {
        self.inside.iter().filter(|b| **b).count()
    }

    /// Head-frame positions of the brain voxels, in grid order.
    fn brain_points(&self) -> impl Iterator<Item = (usize, Point3<f64>)> + '_ {
        (0..self.dims[0]).flat_map(move |i| {
            (0..self.dims[1]).flat_map(move |j| {
                (0..self.dims[2]).filter_map(move |k| {
                    let idx = self.index(i, j, k);
                    self.inside[idx].then(|| (idx, self.position(i, j, k)))
                })
            })
        })
    }

    /// Extent (mm) of the brain along a unit direction, voxel widths included.
    pub fn extent_along(&self, dir: &Vector3<f64>) -> f64 {
        let (lo, hi) = self
            .brain_points()
            .map(|(_, p)| p.coords.dot(dir))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            });
        if lo.is_finite() {
            hi - lo + BRAIN_GRID_MM
        } else {
            0.0
        }
    }
}

/// The through-plane and in-plane profile of one slice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlicePsf {
    pub fwhm_mm: f64,
    /// Side of the square in-plane FOV.
    pub fov_mm: f64,
}

impl SlicePsf {
    fn sigma(&self) -> f64 {
        self.fwhm_mm / (8.0 * std::f64::consts::LN_2).sqrt()
    }

    /// Distance from the slice plane beyond which the PSF is cut to 0.
    pub fn cutoff_mm(&self) -> f64 {
        self.sigma() * (-2.0 * PSF_FLOOR.ln()).sqrt()
    }

    /// The PSF (peak 1) at a point, for a slice plane in the same frame.
    pub fn weight(&self, plane: &Plane, p: &Point3<f64>) -> f64 {
        let rel = p - plane.origin();
        let d = rel.dot(&plane.normal());
        let half = 0.5 * self.fov_mm;
        if d.abs() > self.cutoff_mm()
            || rel.dot(&plane.read()).abs() > half
            || rel.dot(&plane.phase()).abs() > half
        {
            return 0.0;
        }
        let s = self.sigma();
        (-d * d / (2.0 * s * s)).exp()
    }
}

/// The summed PSF of `slices` (head frame) at every grid voxel (0 outside the brain).
pub fn summed_psf(grid: &BrainGrid, slices: &[Plane], psf: &SlicePsf) -> Vec<f64> {
    let mut sum = vec![0.0; grid.inside.len()];
    for (idx, p) in grid.brain_points() {
        sum[idx] = slices.iter().map(|s| psf.weight(s, &p)).sum();
    }
    sum
}

/// Coverage gap and irregularity of a summed PSF over the brain.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Coverage {
    /// Fraction of brain voxels with summed PSF 0.
    pub gap: f64,
    /// KL(p_C ‖ uniform) in nats; None when nothing is covered.
    pub irregularity_kl: Option<f64>,
}

/// See the module header for the definitions.
pub fn coverage(grid: &BrainGrid, summed: &[f64]) -> Coverage {
    let values: Vec<f64> = grid
        .inside
        .iter()
        .zip(summed)
        .filter(|(b, _)| **b)
        .map(|(_, v)| *v)
        .collect();
    let n = values.len();
    if n == 0 {
        return Coverage {
            gap: 0.0,
            irregularity_kl: None,
        };
    }
    let zeros = values.iter().filter(|v| **v <= 0.0).count();
    let total: f64 = values.iter().sum();
    let kl = (total > 0.0).then(|| {
        values
            .iter()
            .filter(|v| **v > 0.0)
            .map(|v| {
                let p = v / total;
                p * (p * n as f64).ln()
            })
            .sum::<f64>()
            .max(0.0)
    });
    Coverage {
        gap: zeros as f64 / n as f64,
        irregularity_kl: kl,
    }
}

/// One method's numbers on one stack.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MethodMetrics {
    pub coverage_gap: f64,
    pub irregularity_kl: Option<f64>,
    /// Mean over the slices scored both ways.
    pub obliqueness_deg: Option<f64>,
    pub offset_mm: Option<f64>,
}

/// One stack of the study.
#[derive(Debug, Clone, Serialize)]
pub struct StackResult {
    pub index: usize,
    pub seed: u64,
    pub ga_weeks: f64,
    pub orientation: &'static str,
    pub slices: usize,
    /// Slices scored both ways (the server had sent a pose by then).
    pub scored_slices: usize,
    pub unprescribed: usize,
    pub brain_voxels: usize,
    pub e3pose: MethodMetrics,
    pub motion_blind: MethodMetrics,
    pub session_id: String,
    pub model_id: String,
    pub extra_replies: usize,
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

/// Everything study.json holds.
#[derive(Debug, Clone, Serialize)]
pub struct StudyReport {
    pub definitions: StudyDefinitions,
    pub comparisons: Vec<MetricComparison>,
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

/// Scores one finished stack.
pub fn score_stack(
    index: usize,
    config: &ScanConfig,
    brain: &BrainGrid,
    report: &ScanReport,
    fov_mm: f64,
) -> (StackResult, CoverageMap) {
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
    let result = StackResult {
        index,
        seed: config.seed,
        ga_weeks: config.ga_weeks,
        orientation: config.orientation.name(),
        slices: config.slices,
        scored_slices: s.obliqueness_deg.map_or(0, |o| o.n),
        unprescribed: s.unprescribed,
        brain_voxels: brain.brain_voxels(),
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
        session_id: report.session_id.clone(),
        model_id: report.model_id.clone(),
        extra_replies: report.extra_replies,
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

type Getter = fn(&MethodMetrics) -> Option<f64>;

/// The per-metric table over stacks.
pub fn compare(stacks: &[StackResult]) -> Result<Vec<MetricComparison>, StatsError> {
    let metrics: [(&'static str, &'static str, Getter); 4] = [
        ("coverage gap", "fraction", |m| Some(m.coverage_gap)),
        ("obliqueness", "deg", |m| m.obliqueness_deg),
        ("coverage irregularity KL", "nats", |m| m.irregularity_kl),
        ("slice offset", "mm", |m| m.offset_mm),
    ];
    metrics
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
    }
}

/// Progress of a running study.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StudyProgress {
    /// A stack starts: its index and slice count.
    Stack { index: usize, slices: usize },
    /// One more slice is done.
    Slice,
}

/// Runs every stack over a fresh link from `connect(stack index)`, scores
/// it, and builds the comparison.
pub async fn run_slice_study<L, F, Fut>(
    connect: F,
    config: &StudyConfig,
    mut progress: impl FnMut(StudyProgress),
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
        let mut link = connect(n).await?;
        let report = run_scan(&mut link, &scan, |_| progress(StudyProgress::Slice)).await?;
        let (result, map) = score_stack(n, &scan, &brain, &report, config.fov_mm);
        stacks.push(result);
        if maps.len() < MAPS_KEPT {
            maps.push(map);
        }
    }
    Ok(StudyReport {
        definitions: definitions(config),
        comparisons: compare(&stacks)?,
        stacks,
        maps,
    })
}

/// The markdown table (and a few lines around it).
pub fn markdown(report: &StudyReport) -> String {
    let ms = |m: Option<f64>, sd: Option<f64>| match (m, sd) {
        (Some(m), Some(s)) => format!("{} ± {}", sig(m), sig(s)),
        _ => "–".into(),
    };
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
    out.push_str(
        "| metric | e3pose mean ± sd | motion-blind mean ± sd | Wilcoxon p | n |\n\
         |---|---|---|---|---|\n",
    );
    for c in &report.comparisons {
        out.push_str(&format!(
            "| {} ({}) | {} | {} | {} | {} |\n",
            c.metric,
            c.unit,
            ms(c.e3pose_mean, c.e3pose_sd),
            ms(c.blind_mean, c.blind_sd),
            c.wilcoxon.map_or("–".into(), |w| format!(
                "{} ({})",
                sig(w.p_value),
                match w.method {
                    crate::stats::WilcoxonMethod::Exact => "exact",
                    crate::stats::WilcoxonMethod::Normal => "normal approx.",
                }
            )),
            c.n
        ));
    }
    out.push_str(&format!(
        "\nDefinitions. PSF: {}. Coverage gap: {}. Irregularity: {}. Obliqueness: {}. \
         Offset: {}. Wilcoxon: {}.\n\nEvery per-stack number is in study.json.\n",
        d.psf, d.coverage_gap, d.irregularity, d.obliqueness, d.offset, d.wilcoxon
    ));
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
    use e3pose_core::Pose;
    use e3pose_core::geometry::StackPlan;

    fn sphere(radius: f64) -> BrainGrid {
        let r = radius.ceil() + 1.0;
        let side = (2.0 * r) as usize + 1;
        BrainGrid::from_fn([-r; 3], [side; 3], |p| p.coords.norm() <= radius)
            .cropped()
            .expect("sphere")
    }

    fn psf() -> SlicePsf {
        SlicePsf {
            fwhm_mm: 3.0,
            fov_mm: 256.0,
        }
    }

    #[test]
    fn a_dense_stack_covers_a_sphere() {
        let grid = sphere(20.0);
        let plan = StackPlan::parallel(Orientation::Axial, 15, 3.0, 3.0).expect("plan");
        let sum = summed_psf(&grid, &plan.slices, &psf());
        let c = coverage(&grid, &sum);
        assert_eq!(c.gap, 0.0);
        assert!(c.irregularity_kl.expect("covered") > 0.0);
    }

    #[test]
    fn a_missing_slice_leaves_a_gap() {
        let grid = sphere(20.0);
        let plan = StackPlan::parallel(Orientation::Axial, 15, 3.0, 3.0).expect("plan");
        // Drop the middle three slices: a 9 mm slab at z ≈ 0 gets no PSF
        // beyond the cutoff (≈ 2.4 mm from the neighbours' planes).
        let mut slices = plan.slices.clone();
        slices.drain(6..9);
        let sum = summed_psf(&grid, &slices, &psf());
        let c = coverage(&grid, &sum);
        assert!(c.gap > 0.02, "{}", c.gap);
        let dense = coverage(&grid, &summed_psf(&grid, &plan.slices, &psf()));
        assert!(c.irregularity_kl > dense.irregularity_kl);
        // The gap is the voxels with |z| beyond the cutoff from every plane.
        let cut = psf().cutoff_mm();
        let sigma = 3.0 / (8.0 * std::f64::consts::LN_2).sqrt();
        assert!((cut - sigma * (2.0 * 1000f64.ln()).sqrt()).abs() < 1e-9);
    }

    #[test]
    fn kl_is_zero_for_uniform_coverage() {
        let grid = sphere(5.0);
        let flat = vec![2.5; grid.inside.len()];
        let c = coverage(&grid, &flat);
        assert_eq!(c.gap, 0.0);
        assert!(c.irregularity_kl.expect("covered").abs() < 1e-12);
        let none = coverage(&grid, &vec![0.0; grid.inside.len()]);
        assert_eq!((none.gap, none.irregularity_kl), (1.0, None));
    }

    #[test]
    fn the_psf_respects_the_in_plane_fov_and_the_floor() {
        let plane = Plane::new(Pose::identity());
        let p = SlicePsf {
            fwhm_mm: 3.0,
            fov_mm: 10.0,
        };
        assert_eq!(p.weight(&plane, &Point3::origin()), 1.0);
        assert!((p.weight(&plane, &Point3::new(0.0, 0.0, 1.5)) - 0.5).abs() < 1e-12);
        assert_eq!(p.weight(&plane, &Point3::new(6.0, 0.0, 0.0)), 0.0);
        let edge = p.cutoff_mm();
        assert!(p.weight(&plane, &Point3::new(0.0, 0.0, edge * 0.999)) >= PSF_FLOOR * 0.99);
        assert_eq!(p.weight(&plane, &Point3::new(0.0, 0.0, edge * 1.001)), 0.0);
    }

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

    #[test]
    fn sig_formats() {
        assert_eq!(sig(0.012345), "0.01235");
        assert_eq!(sig(97.31), "97.31");
        assert_eq!(sig(0.0), "0");
    }
}
