//! The closed-loop simulated scan: an interleaved acquisition where each
//! slice is prescribed from the pose the server found in the navigator just
//! before it, on a head that keeps moving.
//!
//! Slice k, on the simulated clock (TR = the motion model's):
//! 1. at t_k = k·TR the head is at the trajectory's pose; the navigator is
//!    acquired inside the FOV centred where the server last asked (the first
//!    one on the uterus), carrying the spin-history band of slice k−1 as it
//!    was really acquired (its plane and thickness, α = exp(−Δt/T1));
//! 2. the navigator goes over the link and the prescription P̃_k comes back;
//! 3. slice k is acquired at P̃_k at t_k + δ while the head has moved on; it
//!    is scored against the true target T(t_k + δ)·P_k.
//!
//! The motion-blind baseline prescribes every slice from the first pose the
//! server returned, on the same trajectory.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use e3pose_core::geometry::Orientation;
use e3pose_core::metrics::{normal_angle, obliqueness, rotation_error, slice_offset};
use e3pose_core::{Plane, Pose, StackPlan};
use e3pose_proto::v1;
use nalgebra::{Point3, Vector3};
use serde::Serialize;
use thiserror::Error;

use crate::link::{LinkError, PoseLink};
use crate::stats::Summary;
use crate::{
    ArtifactSpec, MotionModel, NavigatorSpec, Phantom, SimError, SpinHistory, acquire_navigator,
};
use e3pose_proto::convert::{
    WireError, navigator_from_volume, plane_to_wire, point_from_wire, prescription_geometry, vec3,
};

#[derive(Debug, Error)]
pub enum ScanError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("reply to navigator {index}: {source}")]
    Reply {
        index: u32,
        #[source]
        source: WireError,
    },
    #[error("stack plan: {0}")]
    Plan(#[from] e3pose_core::StackPlanError),
    #[error("navigator simulation task failed: {0}")]
    Task(String),
}

/// How fast the simulated scanner runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// One navigator per TR of wall-clock time, as a scanner would.
    Scanner,
    /// The next navigator as soon as the last reply is in.
    Fast,
}

/// One simulated stack.
#[derive(Debug, Clone)]
pub struct ScanConfig {
    pub ga_weeks: f64,
    /// Drives the phantom, its trajectory and the noise.
    pub seed: u64,
    pub slices: usize,
    pub orientation: Orientation,
    pub thickness_mm: f64,
    pub spacing_mm: f64,
    /// Head motion; its `tr_s` is the navigator cadence.
    pub motion: MotionModel,
    /// Time from a navigator to the slice it prescribes (δ).
    pub slice_delay_s: f64,
    /// Fetal brain T1 for the spin-history recovery.
    pub t1_s: f64,
    pub snr: Option<f64>,
    pub voxel_mm: f64,
    pub pace: Pace,
    /// Ask the server to record (None: its configuration decides).
    pub record: Option<bool>,
    pub label: String,
    /// How the server should follow the head (None: its configuration decides).
    pub tracking: Option<v1::Tracking>,
    /// Slices re-acquired after the stack (0: none); see [`Reacquisition`].
    pub reacquire: usize,
}

impl Default for ScanConfig {
    fn default() -> Self {
        Self {
            ga_weeks: 30.0,
            seed: 1,
            slices: 12,
            orientation: Orientation::Axial,
            thickness_mm: 3.0,
            spacing_mm: 3.5,
            motion: MotionModel::active(),
            slice_delay_s: 1.0,
            t1_s: 4.0,
            snr: Some(15.0),
            voxel_mm: crate::acquisition::NAVIGATOR_VOXEL_MM,
            pace: Pace::Fast,
            record: None,
            label: "e3pose-sim scan".into(),
            tracking: None,
            reacquire: 0,
        }
    }
}

/// A plane's centre and normal (world LPS mm), for reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlaneSummary {
    pub origin: [f64; 3],
    pub normal: [f64; 3],
}

impl From<&Plane> for PlaneSummary {
    fn from(p: &Plane) -> Self {
        let (o, n) = (p.origin(), p.normal());
        PlaneSummary {
            origin: [o.x, o.y, o.z],
            normal: [n.x, n.y, n.z],
        }
    }
}

/// Server-side stage timings of one reply (ms).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ServerTimings {
    pub queue_ms: f64,
    pub decode_ms: f64,
    pub preprocess_ms: f64,
    pub segment_ms: f64,
    pub crop_ms: f64,
    pub rotate_ms: f64,
    pub total_ms: f64,
}

impl From<&v1::StageTimings> for ServerTimings {
    fn from(t: &v1::StageTimings) -> Self {
        ServerTimings {
            queue_ms: t.queue_ms,
            decode_ms: t.decode_ms,
            preprocess_ms: t.preprocess_ms,
            segment_ms: t.segment_ms,
            crop_ms: t.crop_ms,
            rotate_ms: t.rotate_ms,
            total_ms: t.total_ms,
        }
    }
}

pub use e3pose_proto::convert::status_name;

/// What happened to one slice.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SliceRecord {
    pub index: u32,
    pub navigator_time_s: f64,
    pub slice_time_s: f64,
    pub status: &'static str,
    pub reason: String,
    /// Client round trip: navigator sent → prescription received.
    pub latency_ms: f64,
    pub server: Option<ServerTimings>,
    /// True head motion since the first navigator (rotation °, shift mm) at slice time.
    pub motion_deg: f64,
    pub motion_mm: f64,
    /// Pose error of the reply's pose against the true pose at navigator time.
    pub pose_error_deg: Option<f64>,
    pub pose_error_mm: Option<f64>,
    /// The prescription the server sent (None: it sent none).
    pub prescription: Option<PlaneSummary>,
    /// The acquired slice against the true target at acquisition time:
    /// full frame rotation (core `obliqueness`), normal tilt, centre offset.
    pub obliqueness_deg: Option<f64>,
    pub tilt_deg: Option<f64>,
    pub offset_mm: Option<f64>,
    /// The same for the motion-blind prescription.
    pub blind_obliqueness_deg: Option<f64>,
    pub blind_tilt_deg: Option<f64>,
    pub blind_offset_mm: Option<f64>,
}

/// Means and percentiles over the slices that had both prescriptions.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ScanSummary {
    pub slices: usize,
    /// Slices the server sent no prescription for (no pose known yet).
    pub unprescribed: usize,
    pub status_counts: BTreeMap<String, usize>,
    pub latency_ms: Option<Summary>,
    pub pose_error_deg: Option<Summary>,
    pub pose_error_mm: Option<Summary>,
    pub obliqueness_deg: Option<Summary>,
    pub offset_mm: Option<Summary>,
    pub tilt_deg: Option<Summary>,
    pub blind_obliqueness_deg: Option<Summary>,
    pub blind_offset_mm: Option<Summary>,
    pub blind_tilt_deg: Option<Summary>,
}

impl ScanSummary {
    /// Aggregates slice records (of one stack or of many). Closed-loop and
    /// blind figures are taken over the same slices: those scored both ways.
    pub fn of(records: &[SliceRecord]) -> ScanSummary {
        let both: Vec<&SliceRecord> = records
            .iter()
            .filter(|r| r.obliqueness_deg.is_some() && r.blind_obliqueness_deg.is_some())
            .collect();
        let col = |f: &dyn Fn(&SliceRecord) -> Option<f64>, rows: &[&SliceRecord]| {
            Summary::of(&rows.iter().filter_map(|r| f(r)).collect::<Vec<_>>())
        };
        let all: Vec<&SliceRecord> = records.iter().collect();
        let mut status_counts = BTreeMap::new();
        for r in records {
            *status_counts.entry(r.status.to_string()).or_insert(0) += 1;
        }
        ScanSummary {
            slices: records.len(),
            unprescribed: records.iter().filter(|r| r.prescription.is_none()).count(),
            status_counts,
            latency_ms: col(&|r| Some(r.latency_ms), &all),
            pose_error_deg: col(&|r| r.pose_error_deg, &all),
            pose_error_mm: col(&|r| r.pose_error_mm, &all),
            obliqueness_deg: col(&|r| r.obliqueness_deg, &both),
            offset_mm: col(&|r| r.offset_mm, &both),
            tilt_deg: col(&|r| r.tilt_deg, &both),
            blind_obliqueness_deg: col(&|r| r.blind_obliqueness_deg, &both),
            blind_offset_mm: col(&|r| r.blind_offset_mm, &both),
            blind_tilt_deg: col(&|r| r.blind_tilt_deg, &both),
        }
    }
}

/// One finished stack.
#[derive(Debug, Clone, Serialize)]
pub struct ScanReport {
    pub session_id: String,
    pub model_id: String,
    /// Where the server recorded the session ("" if it did not).
    pub recording: String,
    pub seed: u64,
    pub slices: Vec<SliceRecord>,
    pub summary: ScanSummary,
    /// Replies beyond one per navigator (must be 0).
    pub extra_replies: usize,
    /// Where every slice was really acquired relative to the moving head,
    /// both ways (for coverage); not part of scan.json.
    #[serde(skip)]
    pub acquired: Vec<AcquiredSlice>,
    /// The end-of-stack re-acquisition, when asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reacquisition: Option<Reacquisition>,
}

/// The end-of-stack re-acquisition of N slices, simulated for three rules
/// on the same extra navigators and the same head motion: the server's list
/// (its `Reacquisition` call), N random slices, and the N slices during
/// which the head moved most between navigator and slice (Gagoski-like: the
/// worst-motion slices). Navigator i after the stack (at (K + i)·TR) carries
/// the server's i-th listed slice (a random one when the list is shorter);
/// each rule's i-th slice is prescribed with the pose that navigator
/// returned and acquired δ later at the head's then-pose.
#[derive(Debug, Clone, Serialize)]
pub struct Reacquisition {
    pub count: usize,
    pub listed: Vec<u32>,
    /// The listed slices' reasons (COVERAGE_GAP, LOW_CONFIDENCE, MOTION).
    pub reasons: Vec<String>,
    /// The server's own estimate of the gap before and after its list.
    pub server_gap: Option<f64>,
    pub server_gap_after: Option<f64>,
    pub random: Vec<u32>,
    pub worst_motion: Vec<u32>,
    /// The extra slices in the head frame at their acquisition time, per
    /// rule (listed, random, worst motion); not part of scan.json.
    #[serde(skip)]
    pub landed: [Vec<Plane>; 3],
}

/// One slice as acquired, in the head frame at its acquisition time: the
/// world plane carried back by the inverse of the true head pose then.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AcquiredSlice {
    /// The closed-loop plane (the scanner's guess while no pose was known).
    pub e3pose_head: Plane,
    /// The motion-blind plane (the same guess until the first pose came back).
    pub blind_head: Plane,
}

/// The initial navigator field of view: centred on the uterus, LPS axes.
fn initial_fov(spec: &NavigatorSpec) -> v1::FieldOfView {
    let m = spec.orientation.matrix();
    v1::FieldOfView {
        centre: Some(vec3(&spec.centre.coords)),
        read: Some(vec3(&m.column(0).into())),
        phase: Some(vec3(&m.column(1).into())),
        size_mm: Some(vec3(&Vector3::from(spec.size_mm))),
    }
}

fn plan_to_wire(c: &ScanConfig) -> v1::StackPlan {
    let orientation = match c.orientation {
        Orientation::Sagittal => v1::SliceOrientation::Sagittal,
        Orientation::Coronal => v1::SliceOrientation::Coronal,
        Orientation::Axial => v1::SliceOrientation::Axial,
    };
    v1::StackPlan {
        kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
            orientation: orientation as i32,
            slices: c.slices as u32,
        })),
        thickness_mm: c.thickness_mm,
        spacing_mm: c.spacing_mm,
    }
}

/// Scores an acquired slice against its true target: (obliqueness°, tilt°, offset mm).
fn score(acquired: &Plane, target: &Plane) -> (f64, f64, f64) {
    (
        obliqueness(acquired, target).to_degrees(),
        normal_angle(acquired, target).to_degrees(),
        slice_offset(acquired, target),
    )
}

/// The phantom and head trajectory a scan with `config` simulates (one
/// sample past the last slice, so slice times interpolate).
pub fn scene(config: &ScanConfig) -> Result<(Phantom, crate::Trajectory), SimError> {
    let phantom = Phantom::sample(config.ga_weeks, config.seed)?;
    let trajectory = config.motion.simulate(
        &phantom.rest_pose(),
        config.slices + 2 + config.reacquire,
        crate::rng::derive_seed(config.seed, 1, 0x5343_414e),
    )?;
    Ok((phantom, trajectory))
}

/// Runs one stack over `link`, calling `on_slice` as each slice is done.
pub async fn run_scan<L: PoseLink>(
    link: &mut L,
    config: &ScanConfig,
    mut on_slice: impl FnMut(&SliceRecord),
) -> Result<ScanReport, ScanError> {
    crate::check_range(
        "slice delay (s)",
        config.slice_delay_s,
        0.0,
        config.motion.tr_s,
    )?;
    if config.slices == 0 || config.slices > u32::MAX as usize {
        return Err(SimError::param("slices", "must be at least 1").into());
    }
    let (phantom, trajectory) = scene(config)?;
    let phantom = Arc::new(phantom);
    let plan = StackPlan::parallel(
        config.orientation,
        config.slices,
        config.thickness_mm,
        config.spacing_mm,
    )?;
    let tr = config.motion.tr_s;
    let first_spec = NavigatorSpec::new(phantom.uterus_centre()).with_voxel_mm(config.voxel_mm);
    first_spec.validate()?;
    let opened = link
        .open(v1::StartSessionRequest {
            client_name: "e3pose-sim".into(),
            plan: Some(plan_to_wire(config)),
            initial_fov: Some(initial_fov(&first_spec)),
            options: Some(v1::SessionOptions {
                record: config.record,
                label: config.label.clone(),
                tracking: config.tracking.map(|t| t as i32),
            }),
        })
        .await?;
    let session = opened.session_id.clone();
    let start_pose = trajectory.samples[0].pose;
    // Nothing known about the head yet: the scanner's own guess (uterus centre, no rotation).
    let guess = Pose::new(
        nalgebra::Rotation3::identity(),
        phantom.uterus_centre().coords,
    );
    let mut fov_centre: Point3<f64> = phantom.uterus_centre();
    let mut previous_slice: Option<Plane> = None;
    let mut blind_pose: Option<Pose> = None;
    let mut records = Vec::with_capacity(config.slices);
    let mut acquired_slices = Vec::with_capacity(config.slices);
    // True head motion between each navigator and its slice (°, mm).
    let mut slice_motion = Vec::with_capacity(config.slices);
    let wall_start = tokio::time::Instant::now();
    for k in 0..config.slices {
        let index = k as u32;
        let t_nav = k as f64 * tr;
        let truth_nav = trajectory.pose_at(t_nav).unwrap_or(start_pose);
        let spin_history = previous_slice
            .map(|plane| {
                SpinHistory::new(
                    plane,
                    config.thickness_mm,
                    tr - config.slice_delay_s,
                    config.t1_s,
                )
            })
            .transpose()?;
        let artifacts = ArtifactSpec {
            snr: config.snr,
            spin_history,
            ..ArtifactSpec::none()
        };
        let spec = NavigatorSpec::new(fov_centre).with_voxel_mm(config.voxel_mm);
        let noise_seed = crate::rng::derive_seed(config.seed, 2, k as u64);
        let ph = phantom.clone();
        let acquisition = tokio::task::spawn_blocking(move || {
            acquire_navigator(&ph, &truth_nav, &spec, &artifacts, noise_seed)
        })
        .await
        .map_err(|e| ScanError::Task(e.to_string()))??;
        let mut navigator = navigator_from_volume(&session, index, t_nav, &acquisition.volume);
        navigator.previous_slice = previous_slice.as_ref().map(plane_to_wire);
        if config.pace == Pace::Scanner {
            tokio::time::sleep_until(wall_start + Duration::from_secs_f64(t_nav)).await;
        }
        let sent = Instant::now();
        let reply = link.exchange(navigator).await?;
        let latency_ms = sent.elapsed().as_secs_f64() * 1e3;
        let geometry =
            prescription_geometry(&reply).map_err(|source| ScanError::Reply { index, source })?;
        if let Some(c) = &reply.next_fov_centre {
            fov_centre = point_from_wire(&Some(*c), "next_fov_centre")
                .map_err(|source| ScanError::Reply { index, source })?;
        }
        if let Some((pose, _)) = &geometry {
            blind_pose.get_or_insert(*pose);
        }

        let t_slice = t_nav + config.slice_delay_s;
        let truth_slice = trajectory.pose_at(t_slice).unwrap_or(truth_nav);
        let target = plan.slices[k].transformed(&truth_slice);
        let acquired = match &geometry {
            Some((_, plane)) => *plane,
            None => plan.slices[k].transformed(&guess),
        };
        let closed = geometry.as_ref().map(|_| score(&acquired, &target));
        let blind_plane = blind_pose.map(|p| plan.slices[k].transformed(&p));
        let blind = blind_plane.map(|b| score(&b, &target));
        let head_from_world = truth_slice.inverse();
        slice_motion.push((
            rotation_error(&truth_slice.rotation, &truth_nav.rotation).to_degrees(),
            (truth_slice.translation - truth_nav.translation).norm(),
        ));
        acquired_slices.push(AcquiredSlice {
            e3pose_head: acquired.transformed(&head_from_world),
            blind_head: blind_plane
                .unwrap_or(acquired)
                .transformed(&head_from_world),
        });
        let record = SliceRecord {
            index,
            navigator_time_s: t_nav,
            slice_time_s: t_slice,
            status: if link.carries_status() {
                status_name(reply.status)
            } else if geometry.is_some() {
                "PING_MATRIX"
            } else {
                "PING_NONE"
            },
            reason: reply.reason.clone(),
            latency_ms,
            server: reply.timings.as_ref().map(ServerTimings::from),
            motion_deg: rotation_error(&truth_slice.rotation, &start_pose.rotation).to_degrees(),
            motion_mm: (truth_slice.translation - start_pose.translation).norm(),
            pose_error_deg: geometry
                .as_ref()
                .map(|(p, _)| rotation_error(&p.rotation, &truth_nav.rotation).to_degrees()),
            pose_error_mm: geometry
                .as_ref()
                .map(|(p, _)| (p.translation - truth_nav.translation).norm()),
            prescription: geometry
                .as_ref()
                .map(|(_, plane)| PlaneSummary::from(plane)),
            obliqueness_deg: closed.map(|s| s.0),
            tilt_deg: closed.map(|s| s.1),
            offset_mm: closed.map(|s| s.2),
            blind_obliqueness_deg: blind.map(|s| s.0),
            blind_tilt_deg: blind.map(|s| s.1),
            blind_offset_mm: blind.map(|s| s.2),
        };
        on_slice(&record);
        records.push(record);
        previous_slice = Some(acquired);
    }
    let reacquisition = if config.reacquire > 0 {
        let stack = StackState {
            session: &session,
            plan: &plan,
            phantom: &phantom,
            trajectory: &trajectory,
            slice_motion: &slice_motion,
        };
        Some(reacquire(link, config, &stack, fov_centre, previous_slice).await?)
    } else {
        None
    };
    let closed = link.close().await?;
    Ok(ScanReport {
        session_id: closed.session_id.clone().unwrap_or(session),
        model_id: opened.model_id,
        recording: if closed.end.recording.is_empty() {
            opened.recording
        } else {
            closed.end.recording
        },
        seed: config.seed,
        summary: ScanSummary::of(&records),
        slices: records,
        extra_replies: closed.extra_replies.len(),
        acquired: acquired_slices,
        reacquisition,
    })
}

/// What the re-acquisition needs of the finished stack.
struct StackState<'a> {
    session: &'a str,
    plan: &'a StackPlan,
    phantom: &'a Arc<Phantom>,
    trajectory: &'a crate::Trajectory,
    slice_motion: &'a [(f64, f64)],
}

/// Asks the server which slices to re-acquire, then acquires them after the
/// stack (see [`Reacquisition`]).
async fn reacquire<L: PoseLink>(
    link: &mut L,
    config: &ScanConfig,
    stack: &StackState<'_>,
    mut fov_centre: Point3<f64>,
    mut previous_slice: Option<Plane>,
) -> Result<Reacquisition, ScanError> {
    let k = config.slices;
    let n = config.reacquire.min(k);
    let list = link
        .reacquisition(n as u32, previous_slice.as_ref().map(plane_to_wire))
        .await?;
    // The server's list as this scan can use it: slices of its plan, at most N.
    let (listed, reasons): (Vec<u32>, Vec<String>) = list
        .as_ref()
        .map(|l| {
            l.slices
                .iter()
                .filter(|s| (s.slice_index as usize) < k)
                .take(n)
                .map(|s| {
                    let reason = v1::ReacquireReason::try_from(s.reason)
                        .map_or("UNKNOWN", |r| {
                            r.as_str_name().trim_start_matches("REACQUIRE_REASON_")
                        })
                        .to_string();
                    (s.slice_index, reason)
                })
                .unzip()
        })
        .unwrap_or_default();
    // N distinct random slices (a partial Fisher-Yates shuffle).
    let mut rng = crate::rng::rng_from_seed(crate::rng::derive_seed(config.seed, 4, 0x5241_4e44));
    let mut order: Vec<u32> = (0..k as u32).collect();
    for i in 0..n {
        let j = i + (crate::rng::uniform(&mut rng, 0.0, 1.0) * (k - i) as f64) as usize;
        order.swap(i, j.min(k - 1));
    }
    let random: Vec<u32> = order[..n].to_vec();
    let mut by_motion: Vec<u32> = (0..k as u32).collect();
    by_motion.sort_by(|a, b| {
        let (ma, mb) = (
            stack.slice_motion[*a as usize],
            stack.slice_motion[*b as usize],
        );
        mb.0.total_cmp(&ma.0).then(mb.1.total_cmp(&ma.1))
    });
    let worst_motion: Vec<u32> = by_motion[..n].to_vec();
    let rules = [&listed, &random, &worst_motion];
    let mut landed: [Vec<Plane>; 3] = Default::default();
    let tr = config.motion.tr_s;
    for (i, &fallback) in random.iter().enumerate() {
        let index = listed.get(i).copied().unwrap_or(fallback);
        let t_nav = (k + i) as f64 * tr;
        let truth_nav = stack
            .trajectory
            .pose_at(t_nav)
            .unwrap_or(stack.trajectory.samples[0].pose);
        let spec = NavigatorSpec::new(fov_centre).with_voxel_mm(config.voxel_mm);
        let artifacts = ArtifactSpec {
            snr: config.snr,
            ..ArtifactSpec::none()
        };
        let noise_seed = crate::rng::derive_seed(config.seed, 5, i as u64);
        let ph = stack.phantom.clone();
        let acquisition = tokio::task::spawn_blocking(move || {
            acquire_navigator(&ph, &truth_nav, &spec, &artifacts, noise_seed)
        })
        .await
        .map_err(|e| ScanError::Task(e.to_string()))??;
        let mut navigator = navigator_from_volume(stack.session, index, t_nav, &acquisition.volume);
        navigator.previous_slice = previous_slice.as_ref().map(plane_to_wire);
        let reply = link.exchange(navigator).await?;
        let geometry =
            prescription_geometry(&reply).map_err(|source| ScanError::Reply { index, source })?;
        if let Some(c) = &reply.next_fov_centre {
            fov_centre = point_from_wire(&Some(*c), "next_fov_centre")
                .map_err(|source| ScanError::Reply { index, source })?;
        }
        let Some((pose, _)) = geometry else {
            continue;
        };
        let t_slice = t_nav + config.slice_delay_s;
        let truth_slice = stack.trajectory.pose_at(t_slice).unwrap_or(truth_nav);
        let head_from_world = truth_slice.inverse();
        for (rule, slices) in rules.iter().enumerate() {
            if let Some(j) = slices.get(i) {
                let world = stack.plan.slices[*j as usize].transformed(&pose);
                landed[rule].push(world.transformed(&head_from_world));
            }
        }
        // What the scanner acquired after this navigator: the slice it asked
        // about (the server's, or the random one where the list ran out).
        previous_slice = Some(stack.plan.slices[index as usize].transformed(&pose));
    }
    Ok(Reacquisition {
        count: n,
        server_gap: list.as_ref().and_then(|l| l.coverage_gap),
        server_gap_after: list.as_ref().and_then(|l| l.gap_after),
        listed,
        reasons,
        random,
        worst_motion,
        landed,
    })
}

/// One line per slice, for terminals (see [`slice_header`]).
pub fn slice_line(r: &SliceRecord) -> String {
    let opt = |v: Option<f64>, w: usize, p: usize| match v {
        Some(x) => format!("{x:>w$.p$}"),
        None => format!("{:>w$}", "-"),
    };
    let plane = match &r.prescription {
        Some(p) => format!(
            "({:7.1},{:7.1},{:7.1}) n=({:5.2},{:5.2},{:5.2})",
            p.origin[0], p.origin[1], p.origin[2], p.normal[0], p.normal[1], p.normal[2]
        ),
        None => format!("none: {}", r.reason),
    };
    format!(
        "{:>3} {:<14} {:>8.1} {:>6.1} {} {} {} {} {} {}  {}",
        r.index,
        r.status,
        r.latency_ms,
        r.motion_deg,
        opt(r.pose_error_deg, 7, 1),
        opt(r.pose_error_mm, 7, 1),
        opt(r.obliqueness_deg, 6, 1),
        opt(r.offset_mm, 6, 1),
        opt(r.blind_obliqueness_deg, 6, 1),
        opt(r.blind_offset_mm, 6, 1),
        plane
    )
}

pub fn slice_header() -> String {
    format!(
        "{:>3} {:<14} {:>8} {:>6} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6}  {}",
        "k",
        "status",
        "lat ms",
        "moved°",
        "pose°",
        "pose mm",
        "obl°",
        "off mm",
        "blind°",
        "bl mm",
        "prescription centre (LPS mm), normal"
    )
}

/// The closing lines: closed loop against motion-blind, statuses, latency.
pub fn summary_text(s: &ScanSummary) -> String {
    let m = |x: &Option<Summary>| x.map_or("-".to_string(), |s| format!("{:.2}", s.mean));
    let p = |x: &Option<Summary>| x.map_or("-".to_string(), |s| format!("{:.2}", s.p95));
    let statuses: Vec<String> = s
        .status_counts
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    let mut out = format!(
        "slices {} ({} without a prescription); statuses: {}\n",
        s.slices,
        s.unprescribed,
        statuses.join(", ")
    );
    out.push_str(&format!(
        "                 obliqueness° mean / p95   offset mm mean / p95   tilt° mean\n\
         closed loop      {:>8} / {:<8}       {:>8} / {:<8}      {:>6}\n\
         motion-blind     {:>8} / {:<8}       {:>8} / {:<8}      {:>6}\n",
        m(&s.obliqueness_deg),
        p(&s.obliqueness_deg),
        m(&s.offset_mm),
        p(&s.offset_mm),
        m(&s.tilt_deg),
        m(&s.blind_obliqueness_deg),
        p(&s.blind_obliqueness_deg),
        m(&s.blind_offset_mm),
        p(&s.blind_offset_mm),
        m(&s.blind_tilt_deg),
    ));
    out.push_str(&format!(
        "pose error mean {}° {} mm; latency ms p50 {} p95 {} max {}\n",
        m(&s.pose_error_deg),
        m(&s.pose_error_mm),
        s.latency_ms.map_or("-".into(), |l| format!("{:.1}", l.p50)),
        s.latency_ms.map_or("-".into(), |l| format!("{:.1}", l.p95)),
        s.latency_ms.map_or("-".into(), |l| format!("{:.1}", l.max)),
    ));
    out
}

/// Several stacks (seeds `config.seed`, `config.seed + 1`, ...), each over a
/// fresh link from `connect`, printed slice by slice to `out` as they run,
/// then the summary over all of them. With `out_dir`, writes `scan.json`
/// (every stack) and `trajectory.png` (the first stack).
pub async fn run_study<L, F, Fut>(
    connect: F,
    config: &ScanConfig,
    stacks: usize,
    out: &mut (dyn std::io::Write + Send),
    out_dir: Option<&std::path::Path>,
) -> Result<StudyReport, ScanError>
where
    L: PoseLink,
    F: Fn() -> Fut,
    Fut: std::future::Future<Output = Result<L, LinkError>>,
{
    let io = |e: std::io::Error| ScanError::Sim(SimError::io(std::path::Path::new("<output>"), e));
    let mut reports = Vec::with_capacity(stacks);
    for n in 0..stacks.max(1) {
        let mut cfg = config.clone();
        cfg.seed = config.seed.wrapping_add(n as u64);
        let mut link = connect().await?;
        writeln!(
            out,
            "stack {}/{}: seed {}, {} {} slices, TR {} s, {}",
            n + 1,
            stacks.max(1),
            cfg.seed,
            cfg.slices,
            cfg.orientation.name(),
            cfg.motion.tr_s,
            if cfg.pace == Pace::Fast {
                "fast"
            } else {
                "scanner pace"
            }
        )
        .map_err(io)?;
        writeln!(out, "{}", slice_header()).map_err(io)?;
        let report = run_scan(&mut link, &cfg, |r| {
            // A closed terminal must not stop the scan; the report still comes back.
            let _ = writeln!(out, "{}", slice_line(r));
            let _ = out.flush();
        })
        .await?;
        write!(out, "{}", summary_text(&report.summary)).map_err(io)?;
        if !report.recording.is_empty() {
            writeln!(out, "recording: {}", report.recording).map_err(io)?;
        }
        if report.extra_replies > 0 {
            writeln!(
                out,
                "WARNING: {} replies beyond one per navigator",
                report.extra_replies
            )
            .map_err(io)?;
        }
        reports.push(report);
    }
    let all: Vec<SliceRecord> = reports.iter().flat_map(|r| r.slices.clone()).collect();
    let study = StudyReport {
        summary: ScanSummary::of(&all),
        stacks: reports,
    };
    if study.stacks.len() > 1 {
        writeln!(out, "over all {} stacks:", study.stacks.len()).map_err(io)?;
        write!(out, "{}", summary_text(&study.summary)).map_err(io)?;
    }
    if let Some(dir) = out_dir {
        std::fs::create_dir_all(dir).map_err(|e| SimError::io(dir, e))?;
        let json = dir.join("scan.json");
        let text = serde_json::to_string_pretty(&study)
            .map_err(|e| SimError::param("report", e.to_string()))?;
        std::fs::write(&json, text).map_err(|e| SimError::io(&json, e))?;
        let png = dir.join("trajectory.png");
        trajectory_chart(&study.stacks[0])?.write_png(&png)?;
        writeln!(out, "wrote {} and {}", json.display(), png.display()).map_err(io)?;
    }
    Ok(study)
}

/// Every stack of a study and the summary over all their slices.
#[derive(Debug, Clone, Serialize)]
pub struct StudyReport {
    pub summary: ScanSummary,
    pub stacks: Vec<ScanReport>,
}

/// The trajectory picture: head motion and pose error, obliqueness and offset
/// (closed loop against motion-blind), and latency against the 1 s budget.
pub fn trajectory_chart(report: &ScanReport) -> Result<crate::preview::RgbImage, SimError> {
    use crate::chart::{BLUE, GREEN, GREY, ORANGE, Panel, Series, panels};
    let col = |f: &dyn Fn(&SliceRecord) -> Option<f64>| -> Vec<Option<f64>> {
        report.slices.iter().map(f).collect()
    };
    let series = |name: &str, color, values| Series {
        name: name.into(),
        color,
        values,
    };
    let ps = [
        Panel {
            title: "Head rotation since slice 0, and pose error".into(),
            y_label: "angle (°)".into(),
            series: vec![
                series("true motion", GREY, col(&|r| Some(r.motion_deg))),
                series("pose error", GREEN, col(&|r| r.pose_error_deg)),
            ],
            reference: None,
        },
        Panel {
            title: "Slice obliqueness against the target".into(),
            y_label: "obliqueness (°)".into(),
            series: vec![
                series("closed loop", BLUE, col(&|r| r.obliqueness_deg)),
                series("motion-blind", ORANGE, col(&|r| r.blind_obliqueness_deg)),
            ],
            reference: None,
        },
        Panel {
            title: "Slice offset from the target".into(),
            y_label: "offset (mm)".into(),
            series: vec![
                series("closed loop", BLUE, col(&|r| r.offset_mm)),
                series("motion-blind", ORANGE, col(&|r| r.blind_offset_mm)),
            ],
            reference: None,
        },
        Panel {
            title: "Round-trip latency".into(),
            y_label: "latency (ms)".into(),
            series: vec![series("round trip", GREEN, col(&|r| Some(r.latency_ms)))],
            reference: Some((crate::soak::BUDGET_MS, "1 s budget".into())),
        },
    ];
    let statuses: Vec<String> = report
        .summary
        .status_counts
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    panels(
        &ps,
        "slice index",
        &format!(
            "Model {}, seed {}; statuses: {}",
            report.model_id,
            report.seed,
            statuses.join(", ")
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(k: u32, closed: Option<(f64, f64)>, blind: Option<(f64, f64)>) -> SliceRecord {
        SliceRecord {
            index: k,
            navigator_time_s: 0.0,
            slice_time_s: 1.0,
            status: if closed.is_some() { "OK" } else { "ERROR" },
            reason: String::new(),
            latency_ms: 100.0 + k as f64,
            server: None,
            motion_deg: 0.0,
            motion_mm: 0.0,
            pose_error_deg: closed.map(|_| 2.0 * k as f64),
            pose_error_mm: closed.map(|_| 1.0),
            prescription: closed.map(|_| PlaneSummary {
                origin: [0.0; 3],
                normal: [0.0, 0.0, 1.0],
            }),
            obliqueness_deg: closed.map(|c| c.0),
            tilt_deg: closed.map(|c| c.0),
            offset_mm: closed.map(|c| c.1),
            blind_obliqueness_deg: blind.map(|c| c.0),
            blind_tilt_deg: blind.map(|c| c.0),
            blind_offset_mm: blind.map(|c| c.1),
        }
    }

    #[test]
    fn summary_compares_closed_and_blind_on_the_same_slices() {
        let records = vec![
            record(0, None, None),
            // Prescribed, but no blind pose (cannot happen in a scan, but the
            // aggregation must still leave it out of both columns).
            record(1, Some((50.0, 50.0)), None),
            record(2, Some((1.0, 2.0)), Some((10.0, 20.0))),
            record(3, Some((3.0, 4.0)), Some((30.0, 40.0))),
        ];
        let s = ScanSummary::of(&records);
        assert_eq!(s.slices, 4);
        assert_eq!(s.unprescribed, 1);
        assert_eq!(s.status_counts.get("OK"), Some(&3));
        assert_eq!(s.status_counts.get("ERROR"), Some(&1));
        let o = s.obliqueness_deg.expect("closed");
        assert_eq!((o.n, o.mean), (2, 2.0));
        assert_eq!(s.offset_mm.expect("offset").mean, 3.0);
        assert_eq!(s.blind_obliqueness_deg.expect("blind").mean, 20.0);
        assert_eq!(s.blind_offset_mm.expect("blind").mean, 30.0);
        // Pose errors and latency count every slice that has them.
        assert_eq!(s.pose_error_deg.expect("pose").n, 3);
        assert_eq!(s.latency_ms.expect("latency").n, 4);
        assert!(summary_text(&s).contains("closed loop"));
    }

    #[test]
    fn an_exact_prescription_scores_zero() {
        let target = Plane::new(Pose::new(
            nalgebra::Rotation3::from_euler_angles(0.2, 0.1, -0.4),
            Vector3::new(3.0, 4.0, 5.0),
        ));
        let (o, t, d) = score(&target, &target);
        assert!(o.abs() < 1e-5 && t.abs() < 1e-5 && d.abs() < 1e-12);
        let shifted = Plane::new(Pose::new(
            target.frame.rotation,
            target.frame.translation + Vector3::new(0.0, 3.0, 4.0),
        ));
        assert!((score(&shifted, &target).2 - 5.0).abs() < 1e-12);
    }
}
