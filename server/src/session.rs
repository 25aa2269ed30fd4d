//! Sessions: a stack plan, the safety reference (last confirmed pose and a
//! pending jump), a recording, and the rule that turns one estimate into one
//! prescription (the decision table is in [`e3pose_engine::safety`]).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};

use e3pose_core::geometry::prescribe;
use e3pose_core::nalgebra::Point3;
use e3pose_core::{Pose, StackPlan};
use e3pose_proto::v1;
use parking_lot::Mutex;

use crate::recorder::Recorder;
use e3pose_engine::pipeline::{PipelineError, PoseEstimate};
use e3pose_engine::safety::{NavigatorPose, Reference, SafetyLimits, Verdict, judge};
use e3pose_engine::tracking::{Applied, Tracker, TrackingConfig};
use e3pose_proto::convert::{plane_to_wire, point3, pose_to_wire};

#[derive(Debug, Default)]
pub struct SessionState {
    /// The last confirmed pose and the jump waiting to be confirmed.
    pub reference: Reference,
    pub fov_centre: Option<Point3<f64>>,
    pub mode: TrackingMode,
    /// The head's track (none for a `Raw` session).
    pub tracker: Option<Tracker>,
}

/// How a session's replies follow the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TrackingMode {
    /// Each reply follows its own navigator's estimate (or the last
    /// confirmed pose), as the safety table decides.
    #[default]
    Raw,
    /// Replies follow the track at the navigator's time.
    Tracked,
    /// Replies follow the track, predicted to the slice's acquisition time.
    Predicted,
}

impl TrackingMode {
    /// The mode a server's `[tracking]` settings give a session by default.
    pub fn configured(c: &TrackingConfig) -> Self {
        match (c.enabled, c.predict) {
            (false, _) => Self::Raw,
            (true, false) => Self::Tracked,
            (true, true) => Self::Predicted,
        }
    }
}

/// Where a reply's pose came from (the wire's `PoseSource`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    Estimate = v1::PoseSource::Estimate as isize,
    Confirmed = v1::PoseSource::Confirmed as isize,
    Tracked = v1::PoseSource::Tracked as isize,
    Predicted = v1::PoseSource::Predicted as isize,
}

/// How much less an estimate counts in the track: its measurement noise
/// grows with the calibrated P(error > 15°), from 1× (sure) to 5× (a miss).
fn measurement_noise_scale(est: &PoseEstimate) -> f64 {
    let p = est.confidence.p_error_over_15;
    if p.is_finite() { 1.0 + 4.0 * p } else { 1.0 }
}

/// The pose a reply sends: for a tracking session whose track has begun,
/// the track at the navigator's time (or predicted to the slice's); else
/// `pose` as the safety table chose it.
fn tracked(
    tracker: Option<&Tracker>,
    mode: TrackingMode,
    time_s: f64,
    pose: Pose,
    source: Source,
) -> (Pose, Source, f64) {
    let ahead = match mode {
        TrackingMode::Predicted => tracker.map_or(0.0, |t| t.config().slice_delay_s),
        _ => 0.0,
    };
    match tracker.and_then(|t| t.pose_at(time_s + ahead)) {
        Some(p) if ahead > 0.0 => (p, Source::Predicted, ahead),
        Some(p) => (p, Source::Tracked, 0.0),
        None => (pose, source, 0.0),
    }
}

#[derive(Debug)]
pub struct Session {
    pub id: String,
    pub plan: StackPlan,
    pub model_id: String,
    pub state: Mutex<SessionState>,
    pub recorder: Mutex<Option<Recorder>>,
    pub navigators: AtomicU32,
    pub prescriptions: AtomicU32,
    pub errors: AtomicU32,
    /// Opening order among all sessions (newest = largest).
    pub opened: u64,
    /// Taken by a scanner bridge (ERTI series, MRD connection).
    claimed: AtomicBool,
}

static OPENED: AtomicU64 = AtomicU64::new(0);

/// Upper bound on concurrently open sessions (each holds a file and a
/// thread); the default of `[limits] max_sessions` and its largest value.
pub const MAX_SESSIONS: usize = 256;

impl Session {
    pub fn new(
        id: String,
        plan: StackPlan,
        model_id: String,
        recorder: Option<Recorder>,
        fov_centre: Option<Point3<f64>>,
    ) -> Self {
        Self {
            id,
            plan,
            model_id,
            state: Mutex::new(SessionState {
                fov_centre,
                ..SessionState::default()
            }),
            recorder: Mutex::new(recorder),
            navigators: AtomicU32::new(0),
            prescriptions: AtomicU32::new(0),
            errors: AtomicU32::new(0),
            opened: OPENED.fetch_add(1, Ordering::Relaxed),
            claimed: AtomicBool::new(false),
        }
    }

    /// Marks the session as a bridge's; false if another already had it.
    pub fn claim(&self) -> bool {
        !self.claimed.swap(true, Ordering::AcqRel)
    }

    pub fn is_claimed(&self) -> bool {
        self.claimed.load(Ordering::Acquire)
    }

    pub fn record(&self, f: impl FnOnce(&Recorder)) {
        if let Some(r) = self.recorder.lock().as_ref() {
            f(r);
        }
    }

    /// Makes the session follow the head by `mode` (a new session is `Raw`).
    pub fn with_tracking(self, mode: TrackingMode, config: &TrackingConfig) -> Self {
        {
            let mut state = self.state.lock();
            state.mode = mode;
            state.tracker = (mode != TrackingMode::Raw).then(|| Tracker::new(config.clone()));
        }
        self
    }

    pub fn tracking_mode(&self) -> TrackingMode {
        self.state.lock().mode
    }

    /// Turns a pipeline outcome for navigator `index`, acquired at `time_s`,
    /// into the prescription, updating the session's reference by the safety
    /// rules and its track (if it has one).
    pub fn prescribe(
        &self,
        index: u32,
        time_s: f64,
        outcome: &Result<PoseEstimate, PipelineError>,
        limits: &SafetyLimits,
    ) -> v1::Prescription {
        let mut reply = self.prescribe_unmarked(index, time_s, outcome, limits);
        self.mark_unrecorded(&mut reply);
        reply
    }

    /// Why this session's recording stopped, once a write failed.
    pub fn recording_failure(&self) -> Option<String> {
        self.recorder.lock().as_ref().and_then(Recorder::failure)
    }

    /// A reply of a session whose recording has stopped says so: the
    /// operator must not count on the MCAP file for this exchange.
    fn mark_unrecorded(&self, reply: &mut v1::Prescription) {
        if let Some(why) = self.recording_failure() {
            let note = format!("not recorded ({why})");
            if reply.reason.is_empty() {
                reply.reason = note;
            } else {
                reply.reason = format!("{}; {note}", reply.reason);
            }
        }
    }

    fn prescribe_unmarked(
        &self,
        index: u32,
        time_s: f64,
        outcome: &Result<PoseEstimate, PipelineError>,
        limits: &SafetyLimits,
    ) -> v1::Prescription {
        let mut reply = v1::Prescription {
            session_id: self.id.clone(),
            index,
            model_id: self.model_id.clone(),
            ..Default::default()
        };
        let Some(plane) = self.plan.slices.get(index as usize) else {
            reply.status = v1::Status::Error as i32;
            reply.reason = format!(
                "navigator index {index} is beyond the stack plan ({} slices)",
                self.plan.len()
            );
            return reply;
        };
        let mut state = self.state.lock();
        let SessionState {
            reference,
            tracker,
            mode,
            fov_centre,
        } = &mut *state;
        let dropped = reference.pending.map(|j| j.index);
        let (status, reason, sent) = match outcome {
            Ok(est) => {
                reply.brain_volume_ml = est.brain_volume_ml;
                reply.axis_norms = est.axes.norms.to_vec();
                reply.estimated_pose = Some(pose_to_wire(&est.pose));
                let c = &est.confidence;
                if c.is_calibrated() {
                    reply.p_error_over_30 = Some(c.p_error_over_30);
                    reply.p_error_over_15 = Some(c.p_error_over_15);
                }
                let verdict = judge(limits, est, index, reference);
                // The track takes what the safety table accepts; an accepted
                // estimate that the track's gate sets aside is not OK and
                // does not become the reference.
                let mut gated = None;
                if let Some(t) = tracker.as_mut() {
                    let noise = measurement_noise_scale(est);
                    match &verdict {
                        Verdict::Ok => {
                            if let Applied::Gated { distance2 } =
                                t.measure(time_s, &est.pose, noise)
                            {
                                gated = Some((distance2, t.config().gate_chi2));
                            }
                        }
                        Verdict::ConfirmsJump { .. } => {
                            t.reset();
                            t.measure(time_s, &est.pose, noise);
                        }
                        _ => {}
                    }
                }
                if gated.is_none() {
                    reference.update(index, est.pose, &verdict);
                }
                match (verdict, gated) {
                    (Verdict::Ok, Some((d2, gate))) => (
                        v1::Status::LowConfidence,
                        format!(
                            "disagrees with the tracked head motion (Mahalanobis d² {d2:.0} > \
                             {gate}); sending the tracked pose, not kept as the reference"
                        ),
                        reference.confirmed.map(|c| (c.pose, Source::Confirmed)),
                    ),
                    (Verdict::Ok, None) => (
                        v1::Status::Ok,
                        String::new(),
                        Some((est.pose, Source::Estimate)),
                    ),
                    (Verdict::ConfirmsJump { jump, why }, _) => (
                        v1::Status::Ok,
                        format!(
                            "confirms the jump at navigator {} ({}); this pose is the new reference",
                            jump.index,
                            why.join("; ")
                        ),
                        Some((est.pose, Source::Estimate)),
                    ),
                    (Verdict::FirstUnconfirmed, _) => (
                        v1::Status::LowConfidence,
                        "the session's first estimate: sent flagged, unconfirmed until the \
                         next navigator agrees"
                            .to_string(),
                        Some((est.pose, Source::Estimate)),
                    ),
                    (Verdict::Jump { why, keep }, _) => (
                        v1::Status::LowConfidence,
                        format!(
                            "{} from the last confirmed pose (navigator {}); unconfirmed: \
                             keeping the last confirmed pose until the next navigator agrees",
                            why.join("; "),
                            keep.index
                        ),
                        Some((keep.pose, Source::Confirmed)),
                    ),
                    (
                        Verdict::Implausible {
                            why,
                            keep: Some(keep),
                        },
                        _,
                    ) => (
                        v1::Status::Fallback,
                        format!("{}; {}", why.join("; "), keeping(&keep, dropped)),
                        Some((keep.pose, Source::Confirmed)),
                    ),
                    (Verdict::Implausible { why, keep: None }, _) => (
                        v1::Status::LowConfidence,
                        format!(
                            "{}; no confirmed pose yet: sent flagged, not kept as the reference",
                            why.join("; ")
                        ),
                        Some((est.pose, Source::Estimate)),
                    ),
                }
            }
            Err(e) => {
                reference.failed();
                match reference.confirmed {
                    Some(keep) => (
                        v1::Status::Fallback,
                        format!("{e}; {}", keeping(&keep, dropped)),
                        Some((keep.pose, Source::Confirmed)),
                    ),
                    None => (v1::Status::Error, e.to_string(), None),
                }
            }
        };
        reply.status = status as i32;
        reply.reason = reason;
        if let Some((pose, source)) = sent {
            let (pose, source, ahead) = tracked(tracker.as_ref(), *mode, time_s, pose, source);
            reply.pose_source = source as i32;
            reply.predicted_ahead_s = ahead;
            follow(&mut reply, &pose, plane);
            *fov_centre = Some(Point3::from(pose.translation));
        }
        reply
    }

    /// The answer to a navigator that was not processed (superseded,
    /// overload, deadline, shutdown, internal error): the last confirmed
    /// pose if there is one (or the track, for a tracking session). It says
    /// nothing about the head, so a pending jump stays pending.
    pub fn unprocessed(&self, index: u32, time_s: f64, why: &str) -> v1::Prescription {
        let mut reply = self.unprocessed_unmarked(index, time_s, why);
        self.mark_unrecorded(&mut reply);
        reply
    }

    fn unprocessed_unmarked(&self, index: u32, time_s: f64, why: &str) -> v1::Prescription {
        let state = self.state.lock();
        let mut reply = v1::Prescription {
            session_id: self.id.clone(),
            index,
            model_id: self.model_id.clone(),
            reason: why.to_string(),
            ..Default::default()
        };
        match (
            state.reference.confirmed,
            self.plan.slices.get(index as usize),
        ) {
            (Some(keep), Some(plane)) => {
                reply.status = v1::Status::Fallback as i32;
                reply.reason = format!("{why}; {}", keeping(&keep, None));
                let (pose, source, ahead) = tracked(
                    state.tracker.as_ref(),
                    state.mode,
                    time_s,
                    keep.pose,
                    Source::Confirmed,
                );
                reply.pose_source = source as i32;
                reply.predicted_ahead_s = ahead;
                follow(&mut reply, &pose, plane);
            }
            _ => reply.status = v1::Status::Error as i32,
        }
        reply
    }

    pub fn count(&self, reply: &v1::Prescription) {
        self.prescriptions.fetch_add(1, Ordering::Relaxed);
        if reply.status == v1::Status::Error as i32 {
            self.errors.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The tail of a reason for a reply that keeps the last confirmed pose;
/// `dropped` is the index of the pending jump this navigator drops.
fn keeping(keep: &NavigatorPose, dropped: Option<u32>) -> String {
    let mut s = format!("keeping the last confirmed pose (navigator {})", keep.index);
    if let Some(j) = dropped {
        s.push_str(&format!(
            "; the unconfirmed jump at navigator {j} is dropped"
        ));
    }
    s
}

/// Fills a reply from the pose it follows: T, P̃ = T·P, and the FOV centre
/// (the brain centre, T's translation).
fn follow(reply: &mut v1::Prescription, pose: &Pose, plane: &e3pose_core::Plane) {
    reply.pose = Some(pose_to_wire(pose));
    reply.next_plane = Some(plane_to_wire(&prescribe(pose, plane)));
    reply.next_fov_centre = Some(point3(&Point3::from(pose.translation)));
}

/// The open sessions.
#[derive(Debug)]
pub struct Sessions {
    inner: Mutex<OpenSessions>,
    limit: usize,
}

#[derive(Debug, Default)]
struct OpenSessions {
    map: HashMap<String, Arc<Session>>,
    /// Places taken by sessions still being opened (their recording file is
    /// being created): they count against the limit, so a client that keeps
    /// asking when the server is full creates no file at all.
    reserved: usize,
}

/// A place among the open sessions, held while one is being opened; given
/// back when dropped unfilled.
#[derive(Debug)]
pub struct SessionSlot<'a> {
    sessions: &'a Sessions,
    filled: bool,
}

impl SessionSlot<'_> {
    /// The session takes the place.
    pub fn fill(mut self, session: Arc<Session>) {
        let mut open = self.sessions.inner.lock();
        open.reserved -= 1;
        open.map.insert(session.id.clone(), session);
        self.filled = true;
    }
}

impl Drop for SessionSlot<'_> {
    fn drop(&mut self) {
        if !self.filled {
            self.sessions.inner.lock().reserved -= 1;
        }
    }
}

impl Default for Sessions {
    fn default() -> Self {
        Self::with_limit(MAX_SESSIONS)
    }
}

impl Sessions {
    /// At most `limit` open at once (capped at [`MAX_SESSIONS`]).
    pub fn with_limit(limit: usize) -> Self {
        Self {
            inner: Mutex::default(),
            limit: limit.min(MAX_SESSIONS),
        }
    }

    pub fn get(&self, id: &str) -> Option<Arc<Session>> {
        self.inner.lock().map.get(id).cloned()
    }

    /// A place for one more session, unless the limit is reached (counting
    /// the sessions still being opened).
    pub fn reserve(&self) -> Option<SessionSlot<'_>> {
        let mut open = self.inner.lock();
        if open.map.len() + open.reserved >= self.limit {
            return None;
        }
        open.reserved += 1;
        Some(SessionSlot {
            sessions: self,
            filled: false,
        })
    }

    /// Claims the newest open session no bridge has taken (a planning tool
    /// opened it with StartSession; the scanner's images arrive over a bridge).
    pub fn claim_newest(&self) -> Option<Arc<Session>> {
        let sessions = self.inner.lock();
        let mut open: Vec<&Arc<Session>> =
            sessions.map.values().filter(|s| !s.is_claimed()).collect();
        open.sort_by_key(|s| std::cmp::Reverse(s.opened));
        open.into_iter().find(|s| s.claim()).cloned()
    }

    pub fn remove(&self, id: &str) -> Option<Arc<Session>> {
        self.inner.lock().map.remove(id)
    }

    pub fn len(&self) -> usize {
        self.inner.lock().map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn drain(&self) -> Vec<Arc<Session>> {
        self.inner.lock().map.drain().map(|(_, s)| s).collect()
    }
}

#[cfg(test)]
mod tests {
    use e3pose_core::geometry::Orientation;
    use e3pose_core::nalgebra::{Rotation3, Vector3};

    use super::*;
    use e3pose_engine::safety::{jumps, test_estimate};
    use e3pose_proto::convert::pose_from_wire;

    const OK: i32 = v1::Status::Ok as i32;
    const LOW: i32 = v1::Status::LowConfidence as i32;
    const FALLBACK: i32 = v1::Status::Fallback as i32;
    const ERROR: i32 = v1::Status::Error as i32;

    fn session() -> Session {
        let plan = StackPlan::parallel(Orientation::Axial, 8, 3.0, 3.0).expect("plan");
        Session::new("s".into(), plan, "test".into(), None, None)
    }

    /// The head at navigator `k`: a slow drift (3° and 1 mm per navigator).
    fn head(k: u32) -> Pose {
        Pose::new(
            Rotation3::from_euler_angles(0.3 + (3.0 * k as f64).to_radians(), -0.2, 1.0),
            Vector3::new(10.0 + k as f64, -25.0, 40.0),
        )
    }

    fn turned_about_ez(base: &Pose, deg: f64) -> Pose {
        Pose::new(
            base.rotation * Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()),
            base.translation,
        )
    }

    fn good(pose: Pose) -> Result<PoseEstimate, PipelineError> {
        Ok(test_estimate(pose))
    }

    fn implausible(pose: Pose) -> Result<PoseEstimate, PipelineError> {
        let mut e = test_estimate(pose);
        e.brain_volume_ml = 5.0;
        Ok(e)
    }

    fn failed() -> Result<PoseEstimate, PipelineError> {
        Err(PipelineError::NoBrain(0.9))
    }

    fn run(s: &Session, k: u32, outcome: Result<PoseEstimate, PipelineError>) -> v1::Prescription {
        s.prescribe(k, 2.0 * k as f64, &outcome, &SafetyLimits::default())
    }

    /// The reply follows exactly `pose`: T, T·P for its slice, the FOV centre.
    fn assert_follows(s: &Session, p: &v1::Prescription, pose: &Pose) {
        let got = pose_from_wire(p.pose.as_ref().expect("a pose"), "pose").expect("rigid");
        assert!(
            (got.to_matrix() - pose.to_matrix()).norm() < 1e-9,
            "navigator {}: sent {got:?}, expected {pose:?}",
            p.index
        );
        let plane = &s.plan.slices[p.index as usize];
        assert_eq!(p.next_plane, Some(plane_to_wire(&prescribe(pose, plane))));
        assert_eq!(
            p.next_fov_centre,
            Some(point3(&Point3::from(pose.translation)))
        );
    }

    fn confirmed(s: &Session) -> Option<(u32, Pose)> {
        s.state
            .lock()
            .reference
            .confirmed
            .map(|c| (c.index, c.pose))
    }

    fn pending(s: &Session) -> Option<(u32, Pose)> {
        s.state.lock().reference.pending.map(|c| (c.index, c.pose))
    }

    #[test]
    fn every_check_passes_sends_the_new_pose_and_makes_it_the_reference() {
        let s = session();
        for k in 0..3 {
            let p = run(&s, k, good(head(k)));
            assert_eq!((p.status, p.reason.as_str()), (OK, ""));
            assert_follows(&s, &p, &head(k));
            assert_eq!(confirmed(&s), Some((k, head(k))));
        }
        assert_eq!(pending(&s), None);
    }

    #[test]
    fn an_unconfirmed_jump_sends_the_last_confirmed_pose() {
        let s = session();
        run(&s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        let p = run(&s, 1, good(jumped));
        assert_eq!(p.status, LOW);
        assert_eq!(
            p.reason,
            "rotation jump 90° > 60° from the last confirmed pose (navigator 0); unconfirmed: \
             keeping the last confirmed pose until the next navigator agrees"
        );
        assert_follows(&s, &p, &head(0));
        assert_eq!(confirmed(&s), Some((0, head(0))));
        assert_eq!(pending(&s), Some((1, jumped)));
    }

    #[test]
    fn a_jump_confirmed_by_the_next_navigator_becomes_the_reference() {
        let s = session();
        run(&s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        run(&s, 1, good(jumped));
        let confirming = turned_about_ez(&jumped, 4.0);
        let p = run(&s, 2, good(confirming));
        assert_eq!(p.status, OK);
        assert_eq!(
            p.reason,
            "confirms the jump at navigator 1 (rotation jump 94° > 60°); this pose is the new reference"
        );
        assert_follows(&s, &p, &confirming);
        assert_eq!(confirmed(&s), Some((2, confirming)));
        assert_eq!(pending(&s), None);
        // Later navigators are judged against the confirmed jump.
        let p = run(&s, 3, good(turned_about_ez(&confirming, 2.0)));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
    }

    #[test]
    fn an_implausible_estimate_with_a_confirmed_pose_falls_back_to_it() {
        let s = session();
        run(&s, 0, good(head(0)));
        let p = run(&s, 1, implausible(head(1)));
        assert_eq!(p.status, FALLBACK);
        assert_eq!(
            p.reason,
            "brain volume 5 ml outside 15–900 ml; keeping the last confirmed pose (navigator 0)"
        );
        assert_follows(&s, &p, &head(0));
        // The diagnostics are those of the rejected estimate.
        assert_eq!(p.brain_volume_ml, 5.0);
        assert_eq!(confirmed(&s), Some((0, head(0))));
    }

    #[test]
    fn an_implausible_first_estimate_is_flagged_and_never_the_reference() {
        let s = session();
        let first = head(0);
        let p = run(&s, 0, implausible(first));
        assert_eq!(p.status, LOW);
        assert_eq!(
            p.reason,
            "brain volume 5 ml outside 15–900 ml; no confirmed pose yet: sent flagged, not kept as the reference"
        );
        assert_follows(&s, &p, &first);
        assert_eq!(confirmed(&s), None);
        // Not the reference: with it, the next (100° away) would be a jump;
        // a second implausible one does not fall back to it either.
        let p = run(&s, 1, implausible(head(1)));
        assert_eq!(p.status, LOW);
        assert_follows(&s, &p, &head(1));
        let other = turned_about_ez(&first, 100.0);
        let p = run(&s, 2, good(other));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
        assert_follows(&s, &p, &other);
        assert_eq!(confirmed(&s), Some((2, other)));
    }

    #[test]
    fn a_failed_pipeline_with_a_confirmed_pose_falls_back_to_it() {
        let s = session();
        run(&s, 0, good(head(0)));
        let p = run(&s, 1, failed());
        assert_eq!(p.status, FALLBACK);
        assert_eq!(
            p.reason,
            "no brain found: no voxel reached the brain threshold 0.9; \
             keeping the last confirmed pose (navigator 0)"
        );
        assert_follows(&s, &p, &head(0));
        assert_eq!(confirmed(&s), Some((0, head(0))));
    }

    #[test]
    fn a_failed_pipeline_without_a_confirmed_pose_is_an_error() {
        let s = session();
        let p = run(&s, 0, failed());
        assert_eq!(p.status, ERROR);
        assert_eq!(
            p.reason,
            "no brain found: no voxel reached the brain threshold 0.9"
        );
        assert_eq!(
            (p.pose, p.next_plane, p.next_fov_centre),
            (None, None, None)
        );
        // Nor after an implausible (unconfirmed) first estimate.
        let s = session();
        run(&s, 0, implausible(head(0)));
        assert_eq!(run(&s, 1, failed()).status, ERROR);
    }

    #[test]
    fn a_single_flip_is_not_ok_and_leaves_the_reference_on_the_head() {
        let s = session();
        let replies: Vec<v1::Prescription> = [
            good(head(0)),
            good(head(1)),
            good(turned_about_ez(&head(2), 180.0)),
            good(head(3)),
        ]
        .into_iter()
        .enumerate()
        .map(|(k, o)| run(&s, k as u32, o))
        .collect();
        let statuses: Vec<i32> = replies.iter().map(|p| p.status).collect();
        assert_eq!(statuses, [OK, OK, LOW, OK]);
        let flip = jumps(
            &SafetyLimits::default(),
            &head(1),
            &turned_about_ez(&head(2), 180.0),
        );
        // A rotation jump only (the translation stays within the limit).
        assert_eq!(flip.len(), 1, "{flip:?}");
        assert!(flip[0].starts_with("rotation jump 1"), "{flip:?}");
        assert_eq!(
            replies[2].reason,
            format!(
                "{} from the last confirmed pose (navigator 1); unconfirmed: \
                 keeping the last confirmed pose until the next navigator agrees",
                flip.join("; ")
            )
        );
        assert_follows(&s, &replies[2], &head(1));
        assert_eq!(replies[3].reason, "");
        assert_follows(&s, &replies[3], &head(3));
        assert_eq!(confirmed(&s), Some((3, head(3))));
        assert_eq!(pending(&s), None);
    }

    #[test]
    fn unprocessed_navigators_send_the_last_confirmed_pose_and_keep_a_pending_jump() {
        let s = session();
        run(&s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        run(&s, 1, good(jumped));
        let whys = [
            "superseded by a newer navigator",
            "server overloaded",
            "deadline: waited 900 ms for a worker; with ~300 ms of compute the reply would miss the 1000 ms budget",
        ];
        for (k, why) in (2..).zip(whys) {
            let p = s.unprocessed(k, 2.0 * k as f64, why);
            assert_eq!(p.status, FALLBACK);
            assert_eq!(
                p.reason,
                format!("{why}; keeping the last confirmed pose (navigator 0)")
            );
            assert_follows(&s, &p, &head(0));
        }
        assert_eq!(pending(&s), Some((1, jumped)));
        // The next estimate still confirms the jump.
        let p = run(&s, 5, good(jumped));
        assert_eq!(p.status, OK);
        assert!(p.reason.starts_with("confirms the jump at navigator 1"));
        assert_eq!(confirmed(&s), Some((5, jumped)));
    }

    #[test]
    fn unprocessed_navigators_without_a_confirmed_pose_are_errors() {
        let s = session();
        let p = s.unprocessed(0, 0.0, "server overloaded");
        assert_eq!((p.status, p.reason.as_str()), (ERROR, "server overloaded"));
        assert_eq!(p.pose, None);
        // An implausible first estimate is not a pose to fall back to.
        run(&s, 1, implausible(head(1)));
        let p = s.unprocessed(2, 4.0, "superseded by a newer navigator");
        assert_eq!(p.status, ERROR);
        assert_eq!(p.pose, None);
    }

    #[test]
    fn a_pending_jump_is_dropped_by_an_estimate_that_does_not_confirm_it() {
        let s = session();
        run(&s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        run(&s, 1, good(jumped));
        let p = run(&s, 2, implausible(jumped));
        assert_eq!(p.status, FALLBACK);
        assert_eq!(
            p.reason,
            "brain volume 5 ml outside 15–900 ml; keeping the last confirmed pose (navigator 0); \
             the unconfirmed jump at navigator 1 is dropped"
        );
        assert_eq!(pending(&s), None);
        // So the jumped pose needs a confirmation of its own again.
        let p = run(&s, 3, good(jumped));
        assert_eq!(p.status, LOW);
        assert_follows(&s, &p, &head(0));
        let p = run(&s, 4, failed());
        assert!(
            p.reason
                .ends_with("the unconfirmed jump at navigator 3 is dropped")
        );
        assert_eq!(pending(&s), None);
        // A good pose back within the limit drops it too.
        run(&s, 5, good(jumped));
        let p = run(&s, 6, good(head(1)));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
        assert_eq!(pending(&s), None);
    }

    #[test]
    fn a_resent_navigator_does_not_confirm_its_own_jump() {
        let s = session();
        run(&s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 120.0);
        assert_eq!(run(&s, 1, good(jumped)).status, LOW);
        let p = run(&s, 1, good(jumped));
        assert_eq!(p.status, LOW);
        assert_follows(&s, &p, &head(0));
        assert_eq!(confirmed(&s), Some((0, head(0))));
    }

    #[test]
    fn an_index_beyond_the_plan_is_an_error_and_changes_nothing() {
        let s = session();
        run(&s, 0, good(head(0)));
        let p = run(&s, 99, good(head(1)));
        assert_eq!(p.status, ERROR);
        assert!(p.reason.contains("beyond the stack plan"), "{}", p.reason);
        assert_eq!(confirmed(&s), Some((0, head(0))));
    }

    // Tracking and confidence.

    fn tracked_session(mode: TrackingMode, config: &TrackingConfig) -> Session {
        let plan = StackPlan::parallel(Orientation::Axial, 24, 3.0, 3.0).expect("plan");
        Session::new("t".into(), plan, "test".into(), None, None).with_tracking(mode, config)
    }

    /// A head turning at 1.5°/s about a fixed axis, drifting 0.5 mm/s; a
    /// navigator every 2 s.
    fn moving_head(time_s: f64) -> Pose {
        Pose::new(
            Rotation3::from_axis_angle(&Vector3::z_axis(), (1.5 * time_s).to_radians())
                * Rotation3::from_euler_angles(0.3, -0.2, 1.0),
            Vector3::new(10.0 + 0.5 * time_s, -25.0, 40.0),
        )
    }

    fn sent(p: &v1::Prescription) -> Pose {
        pose_from_wire(p.pose.as_ref().expect("a pose"), "pose").expect("rigid")
    }

    fn degrees_between(a: &Pose, b: &Pose) -> f64 {
        e3pose_core::metrics::rotation_error(&a.rotation, &b.rotation).to_degrees()
    }

    #[test]
    fn a_raw_session_names_where_each_pose_came_from() {
        let s = session();
        assert_eq!(s.tracking_mode(), TrackingMode::Raw);
        let p = run(&s, 0, good(head(0)));
        assert_eq!(p.pose_source, v1::PoseSource::Estimate as i32);
        assert_eq!(p.predicted_ahead_s, 0.0);
        assert_eq!(p.estimated_pose, Some(pose_to_wire(&head(0))));
        let p = run(&s, 1, implausible(head(1)));
        assert_eq!(p.pose_source, v1::PoseSource::Confirmed as i32);
        assert_eq!(p.estimated_pose, Some(pose_to_wire(&head(1))));
        // An uncalibrated model reports no miss probability.
        assert_eq!((p.p_error_over_30, p.p_error_over_15), (None, None));
    }

    #[test]
    fn a_predicting_session_prescribes_for_the_slice_time() {
        let config = TrackingConfig::default();
        let predicted = tracked_session(TrackingMode::Predicted, &config);
        let tracked = tracked_session(TrackingMode::Tracked, &config);
        let (mut last_p, mut last_t) = (None, None);
        for k in 0..12 {
            let t = 2.0 * k as f64;
            let est = good(moving_head(t));
            last_p = Some(predicted.prescribe(k, t, &est, &SafetyLimits::default()));
            last_t = Some(tracked.prescribe(k, t, &est, &SafetyLimits::default()));
        }
        let (p, t) = (last_p.expect("replies"), last_t.expect("replies"));
        assert_eq!((p.status, t.status), (OK, OK));
        assert_eq!(p.pose_source, v1::PoseSource::Predicted as i32);
        assert_eq!(p.predicted_ahead_s, 1.0);
        assert_eq!(t.pose_source, v1::PoseSource::Tracked as i32);
        // Navigator 11 is at 22 s; its slice at 23 s.
        let at_slice = moving_head(23.0);
        assert!(
            degrees_between(&sent(&p), &at_slice) < 0.3,
            "{}",
            degrees_between(&sent(&p), &at_slice)
        );
        assert!((sent(&p).translation - at_slice.translation).norm() < 0.2);
        assert!(degrees_between(&sent(&t), &moving_head(22.0)) < 0.3);
        // Raw lags by the delay's motion (1.5°).
        assert!((degrees_between(&moving_head(22.0), &at_slice) - 1.5).abs() < 1e-6);
        // The FOV centre follows the pose sent.
        assert_eq!(
            p.next_fov_centre,
            Some(point3(&Point3::from(sent(&p).translation)))
        );
    }

    #[test]
    fn a_tracked_session_keeps_the_track_through_a_flip_and_a_failure() {
        let s = tracked_session(TrackingMode::Tracked, &TrackingConfig::default());
        for k in 0..5 {
            run(&s, k, good(head(0)));
        }
        // The flip: the table holds it back as an unconfirmed jump; the track is untouched.
        let p = run(&s, 5, good(turned_about_ez(&head(0), 180.0)));
        assert_eq!(p.status, LOW);
        assert_eq!(p.pose_source, v1::PoseSource::Tracked as i32);
        assert!(degrees_between(&sent(&p), &head(0)) < 0.1);
        let p = run(&s, 6, failed());
        assert_eq!(p.status, FALLBACK);
        assert!(degrees_between(&sent(&p), &head(0)) < 0.1);
        let p = s.unprocessed(7, 14.0, "server overloaded");
        assert_eq!(p.pose_source, v1::PoseSource::Tracked as i32);
        assert!(degrees_between(&sent(&p), &head(0)) < 0.1);
        let p = run(&s, 8, good(head(0)));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
    }

    #[test]
    fn an_estimate_the_track_gates_is_not_ok_and_not_the_reference() {
        // A calm head (little process noise): a 50° turn in 2 s is an outlier
        // for the track, though within the table's 60° motion limit.
        let calm = TrackingConfig {
            process_rotation: 0.5,
            ..TrackingConfig::default()
        };
        let s = tracked_session(TrackingMode::Tracked, &calm);
        for k in 0..6 {
            run(&s, k, good(head(0)));
        }
        let odd = turned_about_ez(&head(0), 50.0);
        let p = run(&s, 6, good(odd));
        assert_eq!(p.status, LOW);
        assert!(
            p.reason
                .starts_with("disagrees with the tracked head motion"),
            "{}",
            p.reason
        );
        assert!(degrees_between(&sent(&p), &head(0)) < 0.1);
        assert_eq!(confirmed(&s), Some((5, head(0))));
        // Seen again, it is the head that moved: the track restarts on it.
        let p = run(&s, 7, good(odd));
        assert_eq!(p.status, OK);
        assert!(degrees_between(&sent(&p), &odd) < 1e-6);
        assert_eq!(confirmed(&s), Some((7, odd)));
    }

    #[test]
    fn a_confident_miss_is_never_ok_and_never_the_reference() {
        let s = session();
        run(&s, 0, good(head(0)));
        let mut miss = test_estimate(turned_about_ez(&head(0), 20.0));
        miss.confidence.p_error_over_30 = 0.7;
        miss.confidence.p_error_over_15 = 0.9;
        miss.confidence.max_miss_probability = 0.25;
        let p = run(&s, 1, Ok(miss.clone()));
        assert_eq!(p.status, FALLBACK);
        assert!(
            p.reason
                .starts_with("low confidence: P(error > 30°) = 0.70 > 0.25"),
            "{}",
            p.reason
        );
        assert_follows(&s, &p, &head(0));
        assert_eq!(
            (p.p_error_over_30, p.p_error_over_15),
            (Some(0.7), Some(0.9))
        );
        assert_eq!(confirmed(&s), Some((0, head(0))));
        // The configured limit overrides the bundle's.
        let lenient = SafetyLimits {
            max_miss_probability: Some(0.8),
            ..SafetyLimits::default()
        };
        let p = s.prescribe(2, 4.0, &Ok(miss.clone()), &lenient);
        assert_eq!(p.status, OK);
        // As the first estimate of a session it is flagged, never OK.
        let fresh = session();
        let p = run(&fresh, 0, Ok(miss));
        assert_eq!(p.status, LOW);
        assert_eq!(confirmed(&fresh), None);
    }

    #[test]
    fn a_flip_as_the_first_estimate_is_never_the_reference_when_first_estimates_are_held() {
        let held = SafetyLimits {
            confirm_first_estimate: true,
            ..SafetyLimits::default()
        };
        let s = session();
        let flip = turned_about_ez(&head(0), 180.0);
        let p = s.prescribe(0, 0.0, &good(flip), &held);
        assert_eq!(p.status, LOW);
        assert_eq!(
            p.reason,
            "the session's first estimate: sent flagged, unconfirmed until the next navigator agrees"
        );
        assert_follows(&s, &p, &flip);
        assert_eq!(confirmed(&s), None);
        // The true head disagrees with it: held again, in its place.
        assert_eq!(s.prescribe(1, 2.0, &good(head(1)), &held).status, LOW);
        assert_eq!(confirmed(&s), None);
        // The head again: confirmed, and from here on the table as usual.
        let p = s.prescribe(2, 4.0, &good(head(2)), &held);
        assert_eq!(p.status, OK);
        assert!(
            p.reason
                .starts_with("confirms the jump at navigator 1 (the session's first estimate)"),
            "{}",
            p.reason
        );
        assert_eq!(confirmed(&s), Some((2, head(2))));
        assert_eq!(s.prescribe(3, 6.0, &good(flip), &held).status, LOW);
        assert_eq!(confirmed(&s), Some((2, head(2))));
    }

    #[test]
    fn a_session_slot_counts_against_the_limit_until_filled_or_given_back() {
        let sessions = Sessions::with_limit(2);
        let a = sessions.reserve().expect("first place");
        let b = sessions.reserve().expect("second place");
        assert!(sessions.reserve().is_none(), "two places held: full");
        drop(b);
        let b = sessions.reserve().expect("a dropped place is given back");
        a.fill(Arc::new(session()));
        assert_eq!(sessions.len(), 1);
        assert!(sessions.reserve().is_none(), "one open, one held: full");
        drop(b);
        assert!(sessions.reserve().is_some());
        assert!(Sessions::with_limit(10_000).limit <= MAX_SESSIONS);
    }

    #[test]
    fn once_the_recording_fails_every_reply_says_it_was_not_recorded() {
        let plan = StackPlan::parallel(Orientation::Axial, 8, 3.0, 3.0).expect("plan");
        let hooks = crate::recorder::RecorderHooks::unregistered(crate::recorder::Fsync::Never);
        // Room for the header and little else.
        let recorder = crate::recorder::full_disk::recorder(64 << 10, hooks);
        let s = Session::new("s".into(), plan, "test".into(), Some(recorder), None);
        let limits = SafetyLimits::default();
        let first = s.prescribe(0, 0.0, &good(head(0)), &limits);
        assert!(!first.reason.contains("not recorded"), "{}", first.reason);
        // Fill the disk: a navigator the size of a real one.
        let voxels = crate::recorder::full_disk::incompressible(200_000, 7);
        s.record(|r| {
            r.navigator(&v1::Navigator {
                voxels,
                ..Default::default()
            });
            r.prescription(&first);
        });
        let t = std::time::Instant::now();
        while s.recording_failure().is_none() {
            assert!(
                t.elapsed() < std::time::Duration::from_secs(30),
                "the write never failed"
            );
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        let next = s.prescribe(1, 3.0, &good(head(0)), &limits);
        assert_eq!(
            next.status,
            v1::Status::Ok as i32,
            "the reply itself is unchanged"
        );
        assert!(
            next.reason
                .starts_with("not recorded (recording write failed"),
            "{}",
            next.reason
        );
        let skipped = s.unprocessed(2, 6.0, "superseded by a newer navigator");
        assert!(
            skipped
                .reason
                .starts_with("superseded by a newer navigator")
                && skipped.reason.contains("; not recorded ("),
            "{}",
            skipped.reason
        );
    }
}
