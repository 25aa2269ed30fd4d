//! Where a session's slices landed in the head, how much of the brain they
//! cover, and which slices to re-acquire at the end of the stack.
//!
//! Each slice is acquired about `slice_delay_s` after its navigator, while
//! the head keeps moving; the navigators *after* it show where the head went.
//! So a slice's place in the head frame is its world plane (as the scanner
//! reported it in the next navigator's `previous_slice`, else as prescribed)
//! carried back by the head pose at the slice's time, interpolated on SE(3)
//! between the trusted estimates around it. The brain is the majority vote of
//! the first trusted navigators' brain masks, carried into the head frame by
//! their own estimates. Coverage is the study's definition
//! (`e3pose_core::coverage`), on that estimated brain.
//!
//! Re-acquisition ranks the planned slices greedily by the brain voxels of
//! the current gap they would cover if re-acquired where they were planned;
//! once no slice restores anything, slices prescribed on an untrusted pose and
//! slices acquired during large head motion follow, worst first.

use e3pose_core::coverage::{BrainGrid, SlicePsf, add_slice, coverage};
use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Point3, UnitQuaternion, Vector3};
use e3pose_core::{Grid, Mask, Plane, Pose, StackPlan};

/// How coverage is estimated (`[coverage]` in the server's configuration).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoverageConfig {
    /// Keep coverage and answer re-acquisition queries.
    pub enabled: bool,
    /// Head-frame grid spacing of the estimated brain (mm).
    pub grid_mm: f64,
    /// Side of each slice's square in-plane field of view (mm).
    pub in_plane_fov_mm: f64,
    /// Time from a navigator to its slice (s): the server takes
    /// `[tracking] slice_delay_s`.
    #[serde(skip)]
    pub slice_delay_s: f64,
    /// How many trusted navigators' brain masks vote for the brain.
    pub mask_navigators: usize,
    /// Head motion between a navigator and its slice beyond which a listed
    /// slice's reason is MOTION.
    pub motion_deg: f64,
    pub motion_mm: f64,
    /// Slices that landed at least this far from their planned place (over
    /// the brain) are listed after those that restore coverage (mm).
    pub misplaced_mm: f64,
    /// Slices listed when the request names no count.
    pub default_count: usize,
}

impl Default for CoverageConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            grid_mm: 2.0,
            in_plane_fov_mm: 256.0,
            slice_delay_s: 1.0,
            mask_navigators: 3,
            motion_deg: 5.0,
            motion_mm: 3.0,
            misplaced_mm: 1.0,
            default_count: 3,
        }
    }
}

impl CoverageConfig {
    /// What is wrong with these settings (empty when they are usable).
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        // The brain grid spans the head at this spacing: a fine one would ask
        // for more voxels than any machine has (0.01 mm: about 10^12).
        if !(self.grid_mm.is_finite() && (0.5..=10.0).contains(&self.grid_mm)) {
            out.push(format!(
                "grid_mm must be in [0.5, 10], got {}",
                self.grid_mm
            ));
        }
        let mut positive = |name: &str, v: f64, hi: f64| {
            if !(v.is_finite() && v > 0.0 && v <= hi) {
                out.push(format!("{name} must be in (0, {hi}], got {v}"));
            }
        };
        positive("in_plane_fov_mm", self.in_plane_fov_mm, 1000.0);
        positive("motion_deg", self.motion_deg, 180.0);
        positive("motion_mm", self.motion_mm, 100.0);
        positive("misplaced_mm", self.misplaced_mm, 100.0);
        if !(self.slice_delay_s.is_finite() && (0.0..=60.0).contains(&self.slice_delay_s)) {
            out.push(format!(
                "slice_delay_s must be in [0, 60], got {}",
                self.slice_delay_s
            ));
        }
        if !(1..=16).contains(&self.mask_navigators) {
            out.push(format!(
                "mask_navigators must be in 1..=16, got {}",
                self.mask_navigators
            ));
        }
        if !(1..=64).contains(&self.default_count) {
            out.push(format!(
                "default_count must be in 1..=64, got {}",
                self.default_count
            ));
        }
        out
    }
}

/// What one answered navigator tells coverage.
#[derive(Debug, Clone, PartialEq)]
pub struct NavigatorObservation {
    /// The plan slice it precedes.
    pub index: u32,
    pub time_s: f64,
    /// Its own estimate, when it passed every check (status OK).
    pub trusted_pose: Option<Pose>,
    /// Its own estimate, when the reply sent it flagged as the session's
    /// first, unconfirmed estimate; a later [`Self::vouches_for`] makes it
    /// trusted.
    pub unconfirmed_pose: Option<Pose>,
    /// An earlier navigator whose unconfirmed estimate this one's OK reply
    /// confirmed.
    pub vouches_for: Option<u32>,
    /// The world plane prescribed for slice `index` (absent for ERROR replies).
    pub prescribed: Option<Plane>,
    /// The reply's pose was not a trusted estimate of this navigator
    /// (LOW_CONFIDENCE, FALLBACK, ERROR).
    pub untrusted_reply: bool,
    /// The slice acquired just before this navigator, as the scanner reported it (world).
    pub previous_slice: Option<Plane>,
}

/// A brain mask with its grid and the pose that carries the head frame into it.
#[derive(Debug, Clone)]
pub struct BrainEvidence {
    pub mask: Mask,
    pub grid: Grid,
    pub pose: Pose,
}

/// Why a slice is on the list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReacquireReason {
    /// It covers brain the acquired slices missed.
    CoverageGap,
    /// It was prescribed on a pose that was not a trusted estimate.
    LowConfidence,
    /// The head moved more than the limits around its acquisition.
    Motion,
    /// It landed away from its planned place in the head.
    Misplaced,
}

/// One slice to re-acquire.
#[derive(Debug, Clone, PartialEq)]
pub struct SliceToReacquire {
    pub slice_index: u32,
    pub reason: ReacquireReason,
    /// Fraction of the estimated brain it would cover that is now uncovered.
    pub restores_fraction: f64,
    /// The estimated head motion around its last acquisition (°, mm), if acquired.
    pub motion_deg: Option<f64>,
    pub motion_mm: Option<f64>,
    /// How far its best landing is from its planned place over the brain (mm).
    pub misplaced_mm: Option<f64>,
}

/// The state of a session's coverage and the slices to re-acquire.
#[derive(Debug, Clone, PartialEq)]
pub struct ReacquisitionList {
    /// Estimated fraction of the brain no acquired slice covers (None before a brain is known).
    pub coverage_gap: Option<f64>,
    /// The same after re-acquiring the listed slices where they were planned.
    pub gap_after: Option<f64>,
    /// Brain voxels of the estimated brain, and the grid spacing.
    pub brain_voxels: usize,
    pub grid_mm: f64,
    /// Slices placed in the head frame.
    pub slices_acquired: usize,
    pub slices: Vec<SliceToReacquire>,
    /// Why the list is empty or partial, for the operator (empty otherwise).
    pub note: String,
}

/// The coverage of the estimated brain, seen along the stack: cell (r, c)
/// holds the fraction of the brain voxels at depth r (along the stack
/// normal) and in-plane position c (along the first slice's read direction)
/// that no acquired slice covers; negative where there is no brain.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CoverageView {
    pub rows: usize,
    pub cols: usize,
    pub cell_mm: f64,
    /// Head-frame position (mm) of row 0 along the normal, column 0 along read.
    pub normal_origin_mm: f64,
    pub read_origin_mm: f64,
    pub uncovered: Vec<f32>,
    /// Each planned slice's position along the normal (mm), by plan index.
    pub planned_mm: Vec<f64>,
}

/// A slice as it landed in the head frame.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LandedSlice {
    index: u32,
    plane_head: Plane,
    untrusted: bool,
    motion_deg: f64,
    motion_mm: f64,
}

/// One session's coverage bookkeeping.
#[derive(Debug, Clone)]
pub struct SessionCoverage {
    config: CoverageConfig,
    plan: StackPlan,
    navigators: Vec<NavigatorObservation>,
    /// Votes per head-frame voxel, and how many masks voted.
    votes: Option<(BrainGrid, Vec<u16>)>,
    masks: usize,
    /// Navigators not accounted (their observation was lost upstream).
    missed: usize,
}

impl SessionCoverage {
    pub fn new(config: CoverageConfig, plan: StackPlan) -> Self {
        Self {
            config,
            plan,
            navigators: Vec::new(),
            votes: None,
            masks: 0,
            missed: 0,
        }
    }

    /// Whether a trusted navigator's brain mask would still vote.
    pub fn wants_brain(&self) -> bool {
        self.masks < self.config.mask_navigators
    }

    pub fn observe(&mut self, nav: NavigatorObservation) {
        if let Some(earlier) = nav.vouches_for
            && let Some(n) = self
                .navigators
                .iter_mut()
                .rev()
                .find(|n| n.index == earlier)
            && let Some(pose) = n.unconfirmed_pose.take()
        {
            n.trusted_pose = Some(pose);
            n.untrusted_reply = false;
        }
        self.navigators.push(nav);
    }

    /// Counts navigators whose observations never arrived.
    pub fn add_missed(&mut self, navigators: usize) {
        self.missed += navigators;
    }

    /// Adds one trusted navigator's brain mask to the vote.
    pub fn add_brain(&mut self, evidence: &BrainEvidence) {
        if !self.wants_brain() || evidence.mask.is_empty() {
            return;
        }
        let to_head = evidence.pose.inverse();
        let world = |ijk: [usize; 3]| {
            evidence
                .grid
                .voxel_to_world(Point3::new(ijk[0] as f64, ijk[1] as f64, ijk[2] as f64))
        };
        if self.votes.is_none() {
            // The box of the first mask in the head frame, plus a margin for
            // what later masks (and pose errors) add.
            let mut lo = Vector3::repeat(f64::INFINITY);
            let mut hi = Vector3::repeat(f64::NEG_INFINITY);
            for ((i, j, k), &b) in evidence.mask.bits().indexed_iter() {
                if b {
                    let p = to_head.apply_point(&world([i, j, k])).coords;
                    lo = lo.inf(&p);
                    hi = hi.sup(&p);
                }
            }
            let margin = 10.0 + evidence.grid.spacing().iter().cloned().fold(0.0, f64::max);
            let s = self.config.grid_mm;
            let origin = lo.add_scalar(-margin);
            let dims = (hi - lo)
                .add_scalar(2.0 * margin)
                .map(|e| (e / s).ceil() as usize + 1);
            let grid = BrainGrid {
                origin: [origin.x, origin.y, origin.z],
                spacing_mm: s,
                dims: [dims.x, dims.y, dims.z],
                inside: vec![false; dims.x * dims.y * dims.z],
            };
            let n = grid.inside.len();
            self.votes = Some((grid, vec![0; n]));
        }
        let Some((grid, votes)) = self.votes.as_mut() else {
            return;
        };
        let bits = evidence.mask.bits();
        let d = evidence.mask.dims();
        for i in 0..grid.dims[0] {
            for j in 0..grid.dims[1] {
                for k in 0..grid.dims[2] {
                    let w = evidence.pose.apply_point(&grid.position(i, j, k));
                    let v = evidence.grid.world_to_voxel(w);
                    let r = [v.x.round(), v.y.round(), v.z.round()];
                    if r.iter().zip(d).all(|(x, n)| *x >= 0.0 && *x < n as f64)
                        && bits[[r[0] as usize, r[1] as usize, r[2] as usize]]
                    {
                        votes[grid.index(i, j, k)] += 1;
                    }
                }
            }
        }
        self.masks += 1;
        let masks = self.masks as u16;
        for (inside, v) in grid.inside.iter_mut().zip(votes.iter()) {
            *inside = *v > 0 && 2 * *v >= masks;
        }
    }

    /// The estimated brain (None before any trusted mask voted).
    pub fn brain(&self) -> Option<&BrainGrid> {
        self.votes.as_ref().map(|(g, _)| g)
    }

    /// The trusted head pose at `t`: SE(3) interpolation between the trusted
    /// estimates around it, the nearest one beyond the ends.
    fn pose_at(&self, t: f64) -> Option<Pose> {
        let trusted = || {
            self.navigators
                .iter()
                .filter_map(|n| n.trusted_pose.map(|p| (n.time_s, p)))
        };
        let before = trusted()
            .filter(|(ti, _)| *ti <= t)
            .max_by(|a, b| a.0.total_cmp(&b.0));
        let after = trusted()
            .filter(|(ti, _)| *ti > t)
            .min_by(|a, b| a.0.total_cmp(&b.0));
        match (before, after) {
            (Some((ta, a)), Some((tb, b))) => Some(interpolate(&a, &b, (t - ta) / (tb - ta))),
            (Some((_, p)), None) | (None, Some((_, p))) => Some(p),
            (None, None) => None,
        }
    }

    /// Every acquired slice as it landed in the head frame. `last_slice` is
    /// the world plane of the final slice when the scanner reports it.
    fn landed(&self, last_slice: Option<&Plane>) -> Vec<LandedSlice> {
        let mut out = Vec::with_capacity(self.navigators.len());
        for (n, nav) in self.navigators.iter().enumerate() {
            let reported = match self.navigators.get(n + 1) {
                Some(next) => next.previous_slice,
                None => last_slice.copied(),
            };
            let Some(world) = reported.or(nav.prescribed) else {
                continue;
            };
            let t = nav.time_s + self.config.slice_delay_s;
            let Some(pose) = self.pose_at(t) else {
                continue;
            };
            let (motion_deg, motion_mm) = self.motion_around(nav.time_s, t);
            out.push(LandedSlice {
                index: nav.index,
                plane_head: world.transformed(&pose.inverse()),
                untrusted: nav.untrusted_reply,
                motion_deg,
                motion_mm,
            });
        }
        out
    }

    /// Head motion between the navigator and its slice, from the trusted
    /// poses at both times (0 while only one is known).
    fn motion_around(&self, t_nav: f64, t_slice: f64) -> (f64, f64) {
        match (self.pose_at(t_nav), self.pose_at(t_slice)) {
            (Some(a), Some(b)) => (
                rotation_error(&a.rotation, &b.rotation).to_degrees(),
                (a.translation - b.translation).norm(),
            ),
            _ => (0.0, 0.0),
        }
    }

    fn psf(&self) -> SlicePsf {
        SlicePsf {
            fwhm_mm: self.plan.thickness_mm,
            fov_mm: self.config.in_plane_fov_mm,
        }
    }

    /// The summed PSF of `landed` on the estimated brain.
    fn summed(&self, brain: &BrainGrid, landed: &[LandedSlice]) -> Vec<f64> {
        let psf = self.psf();
        let mut sum = vec![0.0; brain.inside.len()];
        for s in landed {
            add_slice(brain, &mut sum, &s.plane_head, &psf);
        }
        sum
    }

    /// The coverage seen along the stack (None before a brain is known).
    pub fn view(&self, last_slice: Option<&Plane>) -> Option<CoverageView> {
        let brain = self.brain()?;
        self.view_of(brain, &self.summed(brain, &self.landed(last_slice)))
    }

    /// The list and the view together, each slice placed and summed once
    /// (what the live dashboard takes after every navigator).
    pub fn snapshot(
        &self,
        count: usize,
        last_slice: Option<&Plane>,
    ) -> (ReacquisitionList, Option<CoverageView>) {
        let landed = self.landed(last_slice);
        let Some(brain) = self.brain() else {
            return (self.list(count, &landed, None), None);
        };
        let sum = self.summed(brain, &landed);
        (
            self.list(count, &landed, Some((brain, &sum))),
            self.view_of(brain, &sum),
        )
    }

    fn view_of(&self, brain: &BrainGrid, sum: &[f64]) -> Option<CoverageView> {
        let first = self.plan.slices.first()?;
        let (n, u) = (first.normal(), first.read());
        let cell = brain.spacing_mm;
        let points: Vec<(f64, f64, bool)> = brain
            .brain_points()
            .map(|(i, p)| (p.coords.dot(&n), p.coords.dot(&u), sum[i] <= 0.0))
            .collect();
        let lo =
            |f: fn(&(f64, f64, bool)) -> f64| points.iter().map(f).fold(f64::INFINITY, f64::min);
        let hi = |f: fn(&(f64, f64, bool)) -> f64| {
            points.iter().map(f).fold(f64::NEG_INFINITY, f64::max)
        };
        let (a0, b0) = (lo(|p| p.0), lo(|p| p.1));
        if !a0.is_finite() {
            return None;
        }
        let rows = ((hi(|p| p.0) - a0) / cell).floor() as usize + 1;
        let cols = ((hi(|p| p.1) - b0) / cell).floor() as usize + 1;
        let mut counts = vec![(0u32, 0u32); rows * cols];
        for (a, b, gap) in &points {
            let r = (((a - a0) / cell).floor() as usize).min(rows - 1);
            let c = (((b - b0) / cell).floor() as usize).min(cols - 1);
            let cnt = &mut counts[r * cols + c];
            cnt.0 += 1;
            cnt.1 += *gap as u32;
        }
        Some(CoverageView {
            rows,
            cols,
            cell_mm: cell,
            normal_origin_mm: a0,
            read_origin_mm: b0,
            uncovered: counts
                .iter()
                .map(|(t, g)| if *t == 0 { -1.0 } else { *g as f32 / *t as f32 })
                .collect(),
            planned_mm: self
                .plan
                .slices
                .iter()
                .map(|p| p.origin().coords.dot(&n))
                .collect(),
        })
    }

    /// Ranks up to `count` (0: the configured default) slices to re-acquire.
    pub fn reacquisition(&self, count: usize, last_slice: Option<&Plane>) -> ReacquisitionList {
        let landed = self.landed(last_slice);
        let brain = self.brain();
        let sum = brain.map(|b| self.summed(b, &landed));
        self.list(count, &landed, brain.zip(sum.as_deref()))
    }

    /// The list for `landed`, whose summed PSF on the brain is `covered`.
    fn list(
        &self,
        count: usize,
        landed: &[LandedSlice],
        covered: Option<(&BrainGrid, &[f64])>,
    ) -> ReacquisitionList {
        let count = if count == 0 {
            self.config.default_count
        } else {
            count.min(self.plan.len())
        };
        let mut notes = Vec::new();
        if self.missed > 0 {
            notes.push(format!(
                "{} navigators were not accounted (coverage observer overloaded)",
                self.missed
            ));
        }
        let Some((brain, sum)) = covered else {
            notes.push("no trusted brain mask yet: coverage unknown".to_string());
            return ReacquisitionList {
                coverage_gap: None,
                gap_after: None,
                brain_voxels: 0,
                grid_mm: self.config.grid_mm,
                slices_acquired: landed.len(),
                slices: self.flagged(landed, count, &[], DEFAULT_BRAIN_RADIUS_MM),
                note: notes.join("; "),
            };
        };
        let psf = self.psf();
        let radius = brain_radius(brain);
        let n_brain = brain.brain_voxels();
        let gap = coverage(brain, sum).gap;
        // Which gap voxels each planned slice would cover.
        let mut uncovered: Vec<bool> = brain
            .inside
            .iter()
            .zip(sum)
            .map(|(b, v)| *b && *v <= 0.0)
            .collect();
        let reach: Vec<Vec<usize>> = self
            .plan
            .slices
            .iter()
            .map(|p| {
                brain
                    .brain_points()
                    .filter(|(_, x)| psf.weight(p, x) > 0.0)
                    .map(|(i, _)| i)
                    .collect()
            })
            .collect();
        let mut picked: Vec<SliceToReacquire> = Vec::new();
        while picked.len() < count {
            let best = reach
                .iter()
                .enumerate()
                .filter(|(j, _)| !picked.iter().any(|s| s.slice_index as usize == *j))
                .map(|(j, r)| (j, r.iter().filter(|i| uncovered[**i]).count()))
                .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)));
            let Some((j, gain)) = best.filter(|(_, g)| *g > 0) else {
                break;
            };
            for i in &reach[j] {
                uncovered[*i] = false;
            }
            let last = landed.iter().rev().find(|s| s.index as usize == j);
            picked.push(SliceToReacquire {
                slice_index: j as u32,
                reason: ReacquireReason::CoverageGap,
                restores_fraction: gain as f64 / n_brain.max(1) as f64,
                motion_deg: last.map(|s| s.motion_deg),
                motion_mm: last.map(|s| s.motion_mm),
                misplaced_mm: last.and_then(|s| {
                    self.plan
                        .slices
                        .get(j)
                        .map(|p| misplacement_mm(&s.plane_head, p, radius))
                }),
            });
        }
        let gap_after = uncovered.iter().filter(|u| **u).count() as f64 / n_brain.max(1) as f64;
        let rest = count - picked.len();
        let flagged = self.flagged(landed, rest, &picked, radius);
        picked.extend(flagged);
        ReacquisitionList {
            coverage_gap: Some(gap),
            gap_after: Some(gap_after),
            brain_voxels: n_brain,
            grid_mm: brain.spacing_mm,
            slices_acquired: landed.len(),
            slices: picked,
            note: notes.join("; "),
        }
    }

    /// Up to `count` acquired slices, none already `picked`, that landed
    /// at least `misplaced_mm` from where they were planned (or were
    /// prescribed on an untrusted pose), the farthest first; each slice
    /// counts by its best landing.
    fn flagged(
        &self,
        landed: &[LandedSlice],
        count: usize,
        picked: &[SliceToReacquire],
        brain_radius_mm: f64,
    ) -> Vec<SliceToReacquire> {
        let c = &self.config;
        let mut best: Vec<(f64, &LandedSlice)> = Vec::new();
        for s in landed {
            let Some(planned) = self.plan.slices.get(s.index as usize) else {
                continue;
            };
            let off = misplacement_mm(&s.plane_head, planned, brain_radius_mm);
            match best.iter_mut().find(|(_, b)| b.index == s.index) {
                Some(entry) if entry.0 > off => *entry = (off, s),
                Some(_) => {}
                None => best.push((off, s)),
            }
        }
        best.retain(|(off, s)| {
            (*off >= c.misplaced_mm || s.untrusted)
                && !picked.iter().any(|p| p.slice_index == s.index)
        });
        best.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.index.cmp(&b.1.index)));
        best.into_iter()
            .take(count)
            .map(|(off, s)| SliceToReacquire {
                slice_index: s.index,
                reason: if s.untrusted {
                    ReacquireReason::LowConfidence
                } else if s.motion_deg > c.motion_deg || s.motion_mm > c.motion_mm {
                    ReacquireReason::Motion
                } else {
                    ReacquireReason::Misplaced
                },
                restores_fraction: 0.0,
                motion_deg: Some(s.motion_deg),
                motion_mm: Some(s.motion_mm),
                misplaced_mm: Some(off),
            })
            .collect()
    }
}

/// How far a landed slice is from its planned plane over the brain: its
/// centre's offset along the planned normal plus the tilt's reach at the
/// brain's radius (mm).
fn misplacement_mm(landed: &Plane, planned: &Plane, brain_radius_mm: f64) -> f64 {
    let offset = (landed.origin() - planned.origin())
        .dot(&planned.normal())
        .abs();
    let tilt = landed.normal().cross(&planned.normal()).norm().min(1.0);
    offset + brain_radius_mm * tilt
}

/// The brain radius assumed before a brain is known (mm): a term brain.
const DEFAULT_BRAIN_RADIUS_MM: f64 = 40.0;

/// Half the largest extent of the estimated brain along the head axes.
fn brain_radius(brain: &BrainGrid) -> f64 {
    [Vector3::x(), Vector3::y(), Vector3::z()]
        .iter()
        .map(|a| 0.5 * brain.extent_along(a))
        .fold(0.0, f64::max)
}

/// The pose a fraction `w` of the way from `a` to `b`: slerp and lerp.
fn interpolate(a: &Pose, b: &Pose, w: f64) -> Pose {
    let w = w.clamp(0.0, 1.0);
    let qa = UnitQuaternion::from_rotation_matrix(&a.rotation);
    let qb = UnitQuaternion::from_rotation_matrix(&b.rotation);
    let q = qa.try_slerp(&qb, w, 1e-9).unwrap_or(qa);
    Pose::new(
        q.to_rotation_matrix(),
        a.translation + (b.translation - a.translation) * w,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use e3pose_core::geometry::Orientation;
    use e3pose_core::nalgebra::{Matrix4, Rotation3};
    use e3pose_core::ndarray::Array3;

    /// A 40 mm ball brain on a 2 mm world grid centred at the pose's origin.
    fn ball_evidence(pose: Pose) -> BrainEvidence {
        let n = 48;
        let s = 2.0;
        let mut affine = Matrix4::identity() * s;
        affine[(3, 3)] = 1.0;
        let c = pose.translation - Vector3::repeat(s * (n as f64 - 1.0) / 2.0);
        affine[(0, 3)] = c.x;
        affine[(1, 3)] = c.y;
        affine[(2, 3)] = c.z;
        let grid = Grid::new([n; 3], affine).expect("grid");
        let bits = Array3::from_shape_fn((n, n, n), |(i, j, k)| {
            let w = grid.voxel_to_world(Point3::new(i as f64, j as f64, k as f64));
            (w.coords - pose.translation).norm() <= 20.0
        });
        BrainEvidence {
            mask: Mask::new(bits),
            grid,
            pose,
        }
    }

    fn plan() -> StackPlan {
        // 8 axial 3 mm slices 6 mm apart: a 48 mm slab through a 40 mm ball.
        // Each PSF reaches 4.7 mm either side, so neighbours overlap, and a
        // slice missing from its place leaves a 2.5 mm hole.
        StackPlan::parallel(Orientation::Axial, 8, 3.0, 6.0).expect("plan")
    }

    fn observation(index: u32, pose: &Pose, plan: &StackPlan) -> NavigatorObservation {
        NavigatorObservation {
            index,
            time_s: 3.0 * index as f64,
            trusted_pose: Some(*pose),
            unconfirmed_pose: None,
            vouches_for: None,
            prescribed: Some(plan.slices[index as usize].transformed(pose)),
            untrusted_reply: false,
            previous_slice: None,
        }
    }

    /// A ball brain at [`moved_pose`] and its 8 navigators, each observation
    /// as `edit` leaves it (dropped when it returns false).
    fn session_where(
        mut edit: impl FnMut(u32, &mut NavigatorObservation) -> bool,
    ) -> SessionCoverage {
        let pose = moved_pose();
        let plan = plan();
        let mut c = SessionCoverage::new(CoverageConfig::default(), plan.clone());
        c.add_brain(&ball_evidence(pose));
        for k in 0..8 {
            let mut o = observation(k, &pose, &plan);
            if edit(k, &mut o) {
                c.observe(o);
            }
        }
        c
    }

    fn moved_pose() -> Pose {
        Pose::new(
            Rotation3::from_euler_angles(0.3, -0.2, 0.9),
            Vector3::new(10.0, -25.0, 40.0),
        )
    }

    #[test]
    fn navigators_the_observer_missed_are_named_in_the_list() {
        let mut c = session_where(|k, _| k != 5);
        assert!(!c.reacquisition(3, None).note.contains("not accounted"));
        c.add_missed(1);
        c.add_missed(2);
        let note = c.reacquisition(3, None).note;
        assert!(note.contains("3 navigators were not accounted"), "{note}");
    }

    #[test]
    fn a_still_head_with_every_slice_in_place_has_no_gap_and_nothing_restores() {
        let list = session_where(|_, _| true).reacquisition(3, None);
        assert_eq!(list.slices_acquired, 8);
        assert_eq!(list.coverage_gap, Some(0.0), "{list:?}");
        assert!(list.brain_voxels > 3000, "{}", list.brain_voxels);
        assert!(list.slices.is_empty(), "{:?}", list.slices);
    }

    #[test]
    fn a_missing_slice_is_found_and_ranked_first() {
        let list = session_where(|k, _| k != 3).reacquisition(2, None);
        assert!(list.coverage_gap.expect("brain") > 0.02, "{list:?}");
        assert_eq!(list.slices[0].slice_index, 3);
        assert_eq!(list.slices[0].reason, ReacquireReason::CoverageGap);
        assert_eq!(list.gap_after, Some(0.0));
        // Nothing else restores coverage, nothing was flagged: one slice only.
        assert_eq!(list.slices.len(), 1, "{:?}", list.slices);
    }

    #[test]
    fn slices_that_landed_elsewhere_because_the_head_moved_after_their_navigator_are_listed() {
        let pose = moved_pose();
        let plan = plan();
        // Slices come 2.9 s after their navigators. The head moved 12 mm
        // along its z axis between navigator 3 and its slice, and was back by
        // navigator 5: navigator 4 shows the move, so slice 3 (prescribed
        // for the head at navigator 3) and slice 4 (prescribed for the moved
        // head, acquired after it came back) both landed 12 mm off.
        let config = CoverageConfig {
            slice_delay_s: 2.9,
            ..CoverageConfig::default()
        };
        let mut c = SessionCoverage::new(config, plan.clone());
        c.add_brain(&ball_evidence(pose));
        let moved = pose.compose(&Pose::new(
            Rotation3::identity(),
            Vector3::new(0.0, 0.0, 12.0),
        ));
        for k in 0..8 {
            c.observe(observation(k, if k == 4 { &moved } else { &pose }, &plan));
        }
        let list = c.reacquisition(2, None);
        let gap = list.coverage_gap.expect("brain");
        assert!(gap > 0.02, "{list:?}");
        let mut picked: Vec<u32> = list.slices.iter().map(|s| s.slice_index).collect();
        picked.sort();
        assert_eq!(picked, [3, 4], "{list:?}");
        assert!(
            list.slices
                .iter()
                .all(|s| s.reason == ReacquireReason::CoverageGap)
        );
        assert!(list.gap_after.expect("brain") < 0.2 * gap, "{list:?}");
        let slice3 = list.slices.iter().find(|s| s.slice_index == 3).expect("3");
        assert!(slice3.motion_mm.expect("acquired") > 11.0, "{slice3:?}");
    }

    #[test]
    fn the_reported_plane_of_the_previous_slice_overrides_the_prescription() {
        let (pose, plan) = (moved_pose(), plan());
        let c = session_where(|k, o| {
            if k == 4 {
                // The scanner says slice 3 went where slice 7 should be.
                o.previous_slice = Some(plan.slices[7].transformed(&pose));
            }
            true
        });
        let list = c.reacquisition(1, None);
        assert_eq!(list.slices[0].slice_index, 3, "{list:?}");
    }

    #[test]
    fn untrusted_prescriptions_then_large_motion_fill_the_list_after_the_gaps() {
        let c = session_where(|k, o| {
            if k == 6 {
                o.untrusted_reply = true;
                o.trusted_pose = None;
            }
            true
        });
        let list = c.reacquisition(2, None);
        assert_eq!(list.coverage_gap, Some(0.0));
        assert_eq!(list.slices.len(), 1, "{list:?}");
        assert_eq!(list.slices[0].slice_index, 6);
        assert_eq!(list.slices[0].reason, ReacquireReason::LowConfidence);
    }

    #[test]
    fn a_first_estimate_that_the_next_navigator_confirms_is_not_listed_as_untrusted() {
        let unconfirmed_first = |k: u32, o: &mut NavigatorObservation| {
            if k == 0 {
                o.unconfirmed_pose = o.trusted_pose.take();
                o.untrusted_reply = true;
            }
        };
        let confirmed = session_where(|k, o| {
            unconfirmed_first(k, o);
            if k == 1 {
                o.vouches_for = Some(0);
            }
            true
        });
        let list = confirmed.reacquisition(2, None);
        assert!(list.slices.is_empty(), "{list:?}");
        // Without the confirmation (the next navigator took its place), the
        // slice stood on an untrusted pose.
        let replaced = session_where(|k, o| {
            unconfirmed_first(k, o);
            true
        });
        let list = replaced.reacquisition(2, None);
        assert_eq!(list.slices.len(), 1, "{list:?}");
        assert_eq!(list.slices[0].slice_index, 0);
        assert_eq!(list.slices[0].reason, ReacquireReason::LowConfidence);
    }

    #[test]
    fn the_view_along_the_stack_shows_the_missing_slice_as_an_uncovered_band() {
        let v = session_where(|k, _| k != 3).view(None).expect("a brain");
        assert_eq!(v.uncovered.len(), v.rows * v.cols);
        assert_eq!(v.planned_mm.len(), 8);
        // The rows at slice 3's depth are uncovered across the brain, the
        // rows at slice 5's are covered.
        let row_at = |mm: f64| ((mm - v.normal_origin_mm) / v.cell_mm).floor() as usize;
        let row = |r: usize| &v.uncovered[r * v.cols..(r + 1) * v.cols];
        let hole = row(row_at(v.planned_mm[3]));
        let inside: Vec<f32> = hole.iter().copied().filter(|x| *x >= 0.0).collect();
        assert!(
            !inside.is_empty() && inside.iter().all(|x| *x > 0.5),
            "{hole:?}"
        );
        assert!(row(row_at(v.planned_mm[5])).iter().all(|x| *x <= 0.0));
    }

    #[test]
    fn after_the_gaps_the_farthest_landed_slices_follow_and_small_misses_do_not() {
        let pose = moved_pose();
        let plan = plan();
        let mut c = SessionCoverage::new(CoverageConfig::default(), plan.clone());
        c.add_brain(&ball_evidence(pose));
        // Slice 2 landed 2 mm off along its normal, slice 5 tilted 4°, slice
        // 6 0.5 mm off (below the 1 mm floor); neighbours cover all three.
        let shifted = |k: usize, mm: f64, deg: f64| {
            let p = plan.slices[k];
            let turn = Pose::new(
                Rotation3::from_euler_angles(deg.to_radians(), 0.0, 0.0),
                p.normal() * mm,
            );
            Plane::new(Pose::new(
                turn.rotation * p.frame.rotation,
                p.frame.translation + turn.translation,
            ))
            .transformed(&pose)
        };
        for k in 0..8u32 {
            let mut o = observation(k, &pose, &plan);
            o.prescribed = Some(match k {
                2 => shifted(2, 2.0, 0.0),
                5 => shifted(5, 0.0, 4.0),
                6 => shifted(6, 0.5, 0.0),
                _ => plan.slices[k as usize].transformed(&pose),
            });
            c.observe(o);
        }
        let list = c.reacquisition(3, None);
        assert_eq!(list.coverage_gap, Some(0.0), "{list:?}");
        let order: Vec<u32> = list.slices.iter().map(|s| s.slice_index).collect();
        // 4° at a 20 mm radius is 1.4 mm: slice 2 (2 mm) first.
        assert_eq!(order, [2, 5], "{list:?}");
        assert!(
            list.slices
                .iter()
                .all(|s| s.reason == ReacquireReason::Misplaced)
        );
        let off = list.slices[0].misplaced_mm.expect("acquired");
        assert!((off - 2.0).abs() < 1e-6, "{off}");
    }

    #[test]
    fn without_a_trusted_brain_the_gap_is_unknown_and_the_note_says_so() {
        let pose = moved_pose();
        let plan = plan();
        let mut c = SessionCoverage::new(CoverageConfig::default(), plan.clone());
        c.observe(observation(0, &pose, &plan));
        let list = c.reacquisition(3, None);
        assert_eq!(list.coverage_gap, None);
        assert!(list.note.contains("no trusted brain mask"), "{}", list.note);
    }

    #[test]
    fn the_brain_is_the_majority_of_the_masks_and_stops_after_the_configured_count() {
        let pose = moved_pose();
        let mut c = SessionCoverage::new(CoverageConfig::default(), plan());
        let e = ball_evidence(pose);
        for _ in 0..5 {
            c.add_brain(&e);
        }
        assert!(!c.wants_brain());
        let v = c.brain().expect("brain").brain_voxels() as f64 * 8.0;
        let ball = 4.0 / 3.0 * std::f64::consts::PI * 20f64.powi(3);
        assert!((v / ball - 1.0).abs() < 0.1, "{v} mm³ against {ball}");
    }

    #[test]
    fn interpolation_is_halfway_in_angle_and_position() {
        let a = Pose::identity();
        let b = Pose::new(
            Rotation3::from_euler_angles(0.0, 0.0, 0.4),
            Vector3::new(2.0, 0.0, 0.0),
        );
        let m = interpolate(&a, &b, 0.5);
        assert!((m.angle() - 0.2).abs() < 1e-9);
        assert!((m.translation.x - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_settings_are_named() {
        let bad = CoverageConfig {
            grid_mm: 0.0,
            mask_navigators: 0,
            ..CoverageConfig::default()
        };
        let p = bad.problems();
        assert!(p.iter().any(|s| s.contains("grid_mm")), "{p:?}");
        assert!(p.iter().any(|s| s.contains("mask_navigators")), "{p:?}");
        assert!(CoverageConfig::default().problems().is_empty());
    }
}
