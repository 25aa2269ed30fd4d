//! The prescription rule: one pipeline outcome in, one reply out. It holds a
//! session's safety reference (the last confirmed pose and a pending jump),
//! the head's track and the navigator field-of-view centre, and applies the
//! decision table of [`crate::safety`] and the tracking rules of
//! [`crate::tracking`]. The reply is a domain value; the daemon puts it on
//! the wire at its edges.

use std::time::Duration;

use e3pose_core::geometry::prescribe;
use e3pose_core::nalgebra::Point3;
use e3pose_core::{Plane, Pose, StackPlan};

use crate::pipeline::{PipelineError, PoseEstimate, StageTimings};
use crate::safety::{NavigatorPose, Reference, SafetyLimits, Verdict, judge};
use crate::tracking::{Applied, Tracker, TrackingConfig};

/// What a reply tells the operator (the wire's `Status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ReplyStatus {
    /// The pose passed every check, or confirmed the previous navigator's
    /// jump; it becomes the session's last confirmed pose.
    Ok,
    /// The operator should look: an unconfirmed jump, an implausible first
    /// estimate, or an estimate the track sets aside.
    LowConfidence,
    /// The estimate failed or was not made: the reply follows the last
    /// confirmed pose (or the track).
    Fallback,
    /// No prescription could be made.
    Error,
}

impl ReplyStatus {
    pub const ALL: [ReplyStatus; 4] = [
        ReplyStatus::Ok,
        ReplyStatus::LowConfidence,
        ReplyStatus::Fallback,
        ReplyStatus::Error,
    ];

    /// "OK", "LOW_CONFIDENCE", "FALLBACK", "ERROR": how logs, metrics, the
    /// dashboard and reports name it.
    pub fn name(self) -> &'static str {
        match self {
            ReplyStatus::Ok => "OK",
            ReplyStatus::LowConfidence => "LOW_CONFIDENCE",
            ReplyStatus::Fallback => "FALLBACK",
            ReplyStatus::Error => "ERROR",
        }
    }
}

/// Serialised by [`ReplyStatus::name`].
impl serde::Serialize for ReplyStatus {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl std::fmt::Display for ReplyStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Where a reply's pose came from (the wire's `PoseSource`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PoseSource {
    /// This navigator's own estimate.
    Estimate,
    /// The session's last confirmed pose.
    Confirmed,
    /// The track, at the navigator's time.
    Tracked,
    /// The track, predicted to the slice's acquisition time.
    Predicted,
}

/// The geometry a reply prescribes: the pose T it follows, P̃ = T·P and the
/// next navigator's field-of-view centre (the brain centre, T's translation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Followed {
    pub pose: Pose,
    pub source: PoseSource,
    /// How far past the navigator's time a predicted pose looks (s; 0 otherwise).
    pub predicted_ahead_s: f64,
    pub next_plane: Plane,
    pub fov_centre: Point3<f64>,
}

/// What this navigator's own estimate said, whatever the reply follows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateSummary {
    pub pose: Pose,
    pub brain_volume_ml: f64,
    pub axis_norms: [f64; 3],
    /// Calibrated miss probabilities (absent without a calibration).
    pub p_error_over_30: Option<f64>,
    pub p_error_over_15: Option<f64>,
}

/// Where the time of one exchange went.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReplyTimings {
    /// Waiting for a worker.
    pub queue: Duration,
    /// Decoding and checking the navigator.
    pub decode: Duration,
    pub stages: StageTimings,
    /// From the request's arrival to the reply.
    pub total: Duration,
}

/// One navigator's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub index: u32,
    pub status: ReplyStatus,
    /// Why the status is not OK, or what an OK reply confirmed; empty otherwise.
    pub reason: String,
    /// Absent for ERROR replies.
    pub followed: Option<Followed>,
    /// Absent when the pipeline made no estimate.
    pub estimate: Option<EstimateSummary>,
    /// The earlier navigator whose own estimate was sent unconfirmed (the
    /// session's first, under `confirm_first_estimate`) and which this OK
    /// reply confirms: the slice prescribed from it stood on a pose that is
    /// now confirmed. A confirmed jump vouches for nothing, since its
    /// navigator's reply sent the old pose.
    pub vouches_for: Option<u32>,
    pub timings: Option<ReplyTimings>,
}

impl Reply {
    /// A reply with no prescription.
    pub fn error(index: u32, reason: impl Into<String>) -> Reply {
        Reply {
            index,
            status: ReplyStatus::Error,
            reason: reason.into(),
            followed: None,
            estimate: None,
            vouches_for: None,
            timings: None,
        }
    }

    /// The pose the prescription follows.
    pub fn pose(&self) -> Option<Pose> {
        self.followed.map(|f| f.pose)
    }

    /// Puts `note` in front of the reason (a prefix the operator reads first).
    pub fn prefix_reason(&mut self, note: &str) {
        self.reason = if self.reason.is_empty() {
            note.to_string()
        } else {
            format!("{note}; {}", self.reason)
        };
    }

    /// Adds `note` after the reason.
    pub fn append_reason(&mut self, note: &str) {
        if self.reason.is_empty() {
            self.reason = note.to_string();
        } else {
            self.reason = format!("{}; {note}", self.reason);
        }
    }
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

/// How much less an estimate counts in the track: its measurement noise
/// grows with the calibrated P(error > 15°), from 1× (sure) to 5× (a miss).
fn measurement_noise_scale(est: &PoseEstimate) -> f64 {
    let p = est.confidence.p_error_over_15;
    if p.is_finite() { 1.0 + 4.0 * p } else { 1.0 }
}

/// One session's prescription state and rule.
#[derive(Debug)]
pub struct Prescriber {
    plan: StackPlan,
    /// The last confirmed pose and the jump waiting to be confirmed.
    reference: Reference,
    fov_centre: Option<Point3<f64>>,
    mode: TrackingMode,
    /// The head's track (none for a `Raw` session).
    tracker: Option<Tracker>,
}

impl Prescriber {
    /// A `Raw` session over `plan`, its navigator centred at `fov_centre`.
    pub fn new(plan: StackPlan, fov_centre: Option<Point3<f64>>) -> Self {
        Self {
            plan,
            reference: Reference::default(),
            fov_centre,
            mode: TrackingMode::Raw,
            tracker: None,
        }
    }

    /// Makes the session follow the head by `mode`.
    pub fn with_tracking(mut self, mode: TrackingMode, config: &TrackingConfig) -> Self {
        self.mode = mode;
        self.tracker = (mode != TrackingMode::Raw).then(|| Tracker::new(config.clone()));
        self
    }

    pub fn plan(&self) -> &StackPlan {
        &self.plan
    }

    pub fn mode(&self) -> TrackingMode {
        self.mode
    }

    /// Where the next navigator should be centred (the last prescribed
    /// pose's brain centre, or the session's initial centre).
    pub fn fov_centre(&self) -> Option<Point3<f64>> {
        self.fov_centre
    }

    pub fn reference(&self) -> &Reference {
        &self.reference
    }

    /// The pose a reply sends: for a tracking session whose track has
    /// begun, the track at the navigator's time (or predicted to the
    /// slice's); else `pose` as the safety table chose it.
    fn tracked(&self, time_s: f64, pose: Pose, source: PoseSource) -> (Pose, PoseSource, f64) {
        let tracker = self.tracker.as_ref();
        let ahead = match self.mode {
            TrackingMode::Predicted => tracker.map_or(0.0, |t| t.config().slice_delay_s),
            _ => 0.0,
        };
        match tracker.and_then(|t| t.pose_at(time_s + ahead)) {
            Some(p) if ahead > 0.0 => (p, PoseSource::Predicted, ahead),
            Some(p) => (p, PoseSource::Tracked, 0.0),
            None => (pose, source, 0.0),
        }
    }

    /// `pose` (as chosen by the rules) followed through the track, on `plane`.
    fn follow(&self, time_s: f64, pose: Pose, source: PoseSource, plane: &Plane) -> Followed {
        let (pose, source, predicted_ahead_s) = self.tracked(time_s, pose, source);
        Followed {
            pose,
            source,
            predicted_ahead_s,
            next_plane: prescribe(&pose, plane),
            fov_centre: Point3::from(pose.translation),
        }
    }

    /// Turns a pipeline outcome for navigator `index`, acquired at `time_s`,
    /// into the reply, updating the reference by the safety rules and the
    /// track (if there is one).
    pub fn prescribe(
        &mut self,
        index: u32,
        time_s: f64,
        outcome: &Result<PoseEstimate, PipelineError>,
        limits: &SafetyLimits,
    ) -> Reply {
        let Some(plane) = self.plan.slices.get(index as usize).copied() else {
            return Reply::error(
                index,
                format!(
                    "navigator index {index} is beyond the stack plan ({} slices)",
                    self.plan.len()
                ),
            );
        };
        let dropped = self.reference.pending.map(|j| j.index);
        // Without a confirmed pose, the pending estimate was sent as it was.
        let pending_was_sent = self.reference.confirmed.is_none();
        let mut estimate = None;
        let mut vouches_for = None;
        let (status, reason, sent) = match outcome {
            Ok(est) => {
                let c = &est.confidence;
                let calibrated = c.is_calibrated();
                estimate = Some(EstimateSummary {
                    pose: est.pose,
                    brain_volume_ml: est.brain_volume_ml,
                    axis_norms: est.axes.norms,
                    p_error_over_30: calibrated.then_some(c.p_error_over_30),
                    p_error_over_15: calibrated.then_some(c.p_error_over_15),
                });
                let verdict = judge(limits, est, index, &self.reference);
                // The track takes what the safety table accepts; an accepted
                // estimate that the track's gate sets aside is not OK and
                // does not become the reference.
                let mut gated = None;
                if let Some(t) = self.tracker.as_mut() {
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
                    self.reference.update(index, est.pose, &verdict);
                }
                let confirmed = self.reference.confirmed;
                match (verdict, gated) {
                    (Verdict::Ok, Some((d2, gate))) => (
                        ReplyStatus::LowConfidence,
                        format!(
                            "disagrees with the tracked head motion (Mahalanobis d² {d2:.0} > \
                             {gate}); sending the tracked pose, not kept as the reference"
                        ),
                        confirmed.map(|c| (c.pose, PoseSource::Confirmed)),
                    ),
                    (Verdict::Ok, None) => (
                        ReplyStatus::Ok,
                        String::new(),
                        Some((est.pose, PoseSource::Estimate)),
                    ),
                    (Verdict::ConfirmsJump { jump, why }, _) => {
                        if pending_was_sent {
                            vouches_for = Some(jump.index);
                        }
                        (
                            ReplyStatus::Ok,
                            format!(
                                "confirms the jump at navigator {} ({}); this pose is the new reference",
                                jump.index,
                                why.join("; ")
                            ),
                            Some((est.pose, PoseSource::Estimate)),
                        )
                    }
                    (Verdict::FirstUnconfirmed, _) => (
                        ReplyStatus::LowConfidence,
                        "the session's first estimate: sent flagged, unconfirmed until the \
                         next navigator agrees"
                            .to_string(),
                        Some((est.pose, PoseSource::Estimate)),
                    ),
                    (
                        Verdict::AgreesWithTurn {
                            jump,
                            why,
                            agreed,
                            needed,
                            keep,
                        },
                        _,
                    ) => (
                        ReplyStatus::LowConfidence,
                        format!(
                            "agrees with the turn at navigator {} ({}): {agreed} of {needed} \
                             agreeing navigators a turn over {}° needs; {}",
                            jump.index,
                            why.join("; "),
                            limits.large_turn_deg,
                            keeping(&keep, None)
                        ),
                        Some((keep.pose, PoseSource::Confirmed)),
                    ),
                    (Verdict::Jump { why, keep }, _) => (
                        ReplyStatus::LowConfidence,
                        format!(
                            "{} from the last confirmed pose (navigator {}); unconfirmed: \
                             keeping the last confirmed pose until the next navigator agrees",
                            why.join("; "),
                            keep.index
                        ),
                        Some((keep.pose, PoseSource::Confirmed)),
                    ),
                    (
                        Verdict::Implausible {
                            why,
                            keep: Some(keep),
                        },
                        _,
                    ) => (
                        ReplyStatus::Fallback,
                        format!("{}; {}", why.join("; "), keeping(&keep, dropped)),
                        Some((keep.pose, PoseSource::Confirmed)),
                    ),
                    (Verdict::Implausible { why, keep: None }, _) => (
                        ReplyStatus::LowConfidence,
                        format!(
                            "{}; no confirmed pose yet: sent flagged, not kept as the reference",
                            why.join("; ")
                        ),
                        Some((est.pose, PoseSource::Estimate)),
                    ),
                }
            }
            Err(e) => {
                self.reference.failed();
                match self.reference.confirmed {
                    Some(keep) => (
                        ReplyStatus::Fallback,
                        format!("{e}; {}", keeping(&keep, dropped)),
                        Some((keep.pose, PoseSource::Confirmed)),
                    ),
                    None => (ReplyStatus::Error, e.to_string(), None),
                }
            }
        };
        let followed = sent.map(|(pose, source)| self.follow(time_s, pose, source, &plane));
        if let Some(f) = &followed {
            self.fov_centre = Some(f.fov_centre);
        }
        Reply {
            index,
            status,
            reason,
            followed,
            estimate,
            vouches_for,
            timings: None,
        }
    }

    /// The answer to a navigator that was not processed (superseded,
    /// overload, deadline, shutdown, internal error): the last confirmed
    /// pose if there is one (or the track, for a tracking session). It says
    /// nothing about the head, so a pending jump stays pending.
    pub fn unprocessed(&self, index: u32, time_s: f64, why: &str) -> Reply {
        match (
            self.reference.confirmed,
            self.plan.slices.get(index as usize),
        ) {
            (Some(keep), Some(plane)) => Reply {
                index,
                status: ReplyStatus::Fallback,
                reason: format!("{why}; {}", keeping(&keep, None)),
                followed: Some(self.follow(time_s, keep.pose, PoseSource::Confirmed, plane)),
                estimate: None,
                vouches_for: None,
                timings: None,
            },
            _ => Reply::error(index, why),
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

#[cfg(test)]
mod tests {
    use e3pose_core::geometry::Orientation;
    use e3pose_core::nalgebra::{Rotation3, Vector3};

    use super::*;
    use crate::safety::{jumps, test_estimate};

    const OK: ReplyStatus = ReplyStatus::Ok;
    const LOW: ReplyStatus = ReplyStatus::LowConfidence;
    const FALLBACK: ReplyStatus = ReplyStatus::Fallback;
    const ERROR: ReplyStatus = ReplyStatus::Error;

    fn session() -> Prescriber {
        let plan = StackPlan::parallel(Orientation::Axial, 8, 3.0, 3.0).expect("plan");
        Prescriber::new(plan, None)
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

    /// The rows after the first: the session's first plausible estimate is
    /// taken at once, so each test starts from a confirmed navigator 0. The
    /// default (held until the next navigator agrees) has its own tests.
    fn taken_at_once() -> SafetyLimits {
        SafetyLimits {
            confirm_first_estimate: false,
            ..SafetyLimits::default()
        }
    }

    fn run(s: &mut Prescriber, k: u32, outcome: Result<PoseEstimate, PipelineError>) -> Reply {
        s.prescribe(k, 2.0 * k as f64, &outcome, &taken_at_once())
    }

    /// The reply follows exactly `pose`: T, T·P for its slice, the FOV centre.
    fn assert_follows(s: &Prescriber, p: &Reply, pose: &Pose) {
        let f = p.followed.expect("a pose");
        assert!(
            (f.pose.to_matrix() - pose.to_matrix()).norm() < 1e-9,
            "navigator {}: sent {:?}, expected {pose:?}",
            p.index,
            f.pose
        );
        let plane = &s.plan().slices[p.index as usize];
        assert_eq!(f.next_plane, prescribe(pose, plane));
        assert_eq!(f.fov_centre, Point3::from(pose.translation));
    }

    fn confirmed(s: &Prescriber) -> Option<(u32, Pose)> {
        s.reference().confirmed.map(|c| (c.index, c.pose))
    }

    fn pending(s: &Prescriber) -> Option<(u32, Pose)> {
        s.reference().pending.map(|c| (c.index, c.pose))
    }

    #[test]
    fn every_check_passes_sends_the_new_pose_and_makes_it_the_reference() {
        let mut s = session();
        for k in 0..3 {
            let p = run(&mut s, k, good(head(k)));
            assert_eq!((p.status, p.reason.as_str()), (OK, ""));
            assert_follows(&s, &p, &head(k));
            assert_eq!(confirmed(&s), Some((k, head(k))));
        }
        assert_eq!(pending(&s), None);
    }

    #[test]
    fn an_unconfirmed_jump_sends_the_last_confirmed_pose() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        let p = run(&mut s, 1, good(jumped));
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
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        run(&mut s, 1, good(jumped));
        let confirming = turned_about_ez(&jumped, 4.0);
        let p = run(&mut s, 2, good(confirming));
        assert_eq!(p.status, OK);
        assert_eq!(
            p.reason,
            "confirms the jump at navigator 1 (rotation jump 94° > 60°); this pose is the new reference"
        );
        assert_follows(&s, &p, &confirming);
        assert_eq!(confirmed(&s), Some((2, confirming)));
        assert_eq!(pending(&s), None);
        // Later navigators are judged against the confirmed jump.
        let p = run(&mut s, 3, good(turned_about_ez(&confirming, 2.0)));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
    }

    #[test]
    fn two_flips_in_a_row_are_never_ok_and_never_the_reference() {
        let mut s = session();
        for k in 0..2 {
            run(&mut s, k, good(head(k)));
        }
        let p = run(&mut s, 2, good(turned_about_ez(&head(2), 180.0)));
        assert_eq!(p.status, LOW);
        assert_follows(&s, &p, &head(1));
        // The second flip agrees with the first: a large turn needs two.
        let second = turned_about_ez(&head(3), 180.0);
        let p = run(&mut s, 3, good(second));
        assert_eq!(p.status, LOW);
        assert_eq!(
            p.reason,
            "agrees with the turn at navigator 2 (rotation jump 180° > 60°): 1 of 2 agreeing \
             navigators a turn over 120° needs; keeping the last confirmed pose (navigator 1)"
        );
        assert_follows(&s, &p, &head(1));
        assert_eq!(confirmed(&s), Some((1, head(1))));
        assert_eq!(pending(&s), Some((3, second)));
        assert_eq!(s.reference().agreements, 1);
        // The head again: within the limits of the confirmed pose, OK.
        let p = run(&mut s, 4, good(head(4)));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
        assert_follows(&s, &p, &head(4));
        assert_eq!(confirmed(&s), Some((4, head(4))));
        assert_eq!(pending(&s), None);
        assert_eq!(s.reference().agreements, 0);
    }

    #[test]
    fn a_large_turn_becomes_the_reference_after_two_agreeing_navigators() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let turned = |k: u32| turned_about_ez(&head(k), 150.0);
        assert_eq!(run(&mut s, 1, good(turned(1))).status, LOW);
        assert_eq!(run(&mut s, 2, good(turned(2))).status, LOW);
        assert_eq!(confirmed(&s), Some((0, head(0))));
        let p = run(&mut s, 3, good(turned(3)));
        assert_eq!(p.status, OK);
        assert_eq!(
            p.reason,
            "confirms the jump at navigator 2 (rotation jump 150° > 60°); this pose is the new \
             reference"
        );
        assert_follows(&s, &p, &turned(3));
        assert_eq!(confirmed(&s), Some((3, turned(3))));
        assert_eq!(s.reference().agreements, 0);
    }

    #[test]
    fn a_large_turn_that_the_next_navigator_contradicts_starts_over() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let turned = |k: u32| turned_about_ez(&head(k), 180.0);
        run(&mut s, 1, good(turned(1)));
        run(&mut s, 2, good(turned(2)));
        assert_eq!(s.reference().agreements, 1);
        // A third estimate, turned another way: a new pending jump, counted afresh.
        let other = turned_about_ez(&head(3), -90.0);
        let p = run(&mut s, 3, good(other));
        assert_eq!(p.status, LOW);
        assert_eq!(pending(&s), Some((3, other)));
        assert_eq!(s.reference().agreements, 0);
        assert_eq!(confirmed(&s), Some((0, head(0))));
        // An implausible estimate drops the count with the pending turn.
        run(&mut s, 4, good(turned(4)));
        run(&mut s, 5, good(turned(5)));
        assert_eq!(s.reference().agreements, 1);
        run(&mut s, 6, implausible(turned(6)));
        assert_eq!((pending(&s), s.reference().agreements), (None, 0));
    }

    #[test]
    fn with_one_confirmation_a_large_turn_is_confirmed_like_any_jump() {
        let limits = SafetyLimits {
            large_turn_confirmations: 1,
            ..taken_at_once()
        };
        let mut s = session();
        let mut go = |k: u32, pose: Pose| s.prescribe(k, 2.0 * k as f64, &good(pose), &limits);
        go(0, head(0));
        assert_eq!(go(1, turned_about_ez(&head(1), 180.0)).status, LOW);
        assert_eq!(go(2, turned_about_ez(&head(2), 180.0)).status, OK);
    }

    #[test]
    fn an_implausible_estimate_with_a_confirmed_pose_falls_back_to_it() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let p = run(&mut s, 1, implausible(head(1)));
        assert_eq!(p.status, FALLBACK);
        assert_eq!(
            p.reason,
            "brain volume 5 ml outside 15–900 ml; keeping the last confirmed pose (navigator 0)"
        );
        assert_follows(&s, &p, &head(0));
        // The diagnostics are those of the rejected estimate.
        assert_eq!(p.estimate.map(|e| e.brain_volume_ml), Some(5.0));
        assert_eq!(confirmed(&s), Some((0, head(0))));
    }

    #[test]
    fn an_implausible_first_estimate_is_flagged_and_never_the_reference() {
        let mut s = session();
        let first = head(0);
        let p = run(&mut s, 0, implausible(first));
        assert_eq!(p.status, LOW);
        assert_eq!(
            p.reason,
            "brain volume 5 ml outside 15–900 ml; no confirmed pose yet: sent flagged, not kept as the reference"
        );
        assert_follows(&s, &p, &first);
        assert_eq!(confirmed(&s), None);
        // Not the reference: with it, the next (100° away) would be a jump;
        // a second implausible one does not fall back to it either.
        let p = run(&mut s, 1, implausible(head(1)));
        assert_eq!(p.status, LOW);
        assert_follows(&s, &p, &head(1));
        let other = turned_about_ez(&first, 100.0);
        let p = run(&mut s, 2, good(other));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
        assert_follows(&s, &p, &other);
        assert_eq!(confirmed(&s), Some((2, other)));
    }

    #[test]
    fn a_failed_pipeline_with_a_confirmed_pose_falls_back_to_it() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let p = run(&mut s, 1, failed());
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
        let mut s = session();
        let p = run(&mut s, 0, failed());
        assert_eq!(p.status, ERROR);
        assert_eq!(
            p.reason,
            "no brain found: no voxel reached the brain threshold 0.9"
        );
        assert_eq!((p.followed, p.estimate), (None, None));
        // Nor after an implausible (unconfirmed) first estimate.
        let mut s = session();
        run(&mut s, 0, implausible(head(0)));
        assert_eq!(run(&mut s, 1, failed()).status, ERROR);
    }

    #[test]
    fn a_single_flip_is_not_ok_and_leaves_the_reference_on_the_head() {
        let mut s = session();
        let replies: Vec<Reply> = [
            good(head(0)),
            good(head(1)),
            good(turned_about_ez(&head(2), 180.0)),
            good(head(3)),
        ]
        .into_iter()
        .enumerate()
        .map(|(k, o)| run(&mut s, k as u32, o))
        .collect();
        let statuses: Vec<ReplyStatus> = replies.iter().map(|p| p.status).collect();
        assert_eq!(statuses, [OK, OK, LOW, OK]);
        let flip = jumps(
            &taken_at_once(),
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
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        run(&mut s, 1, good(jumped));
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
        let p = run(&mut s, 5, good(jumped));
        assert_eq!(p.status, OK);
        assert!(p.reason.starts_with("confirms the jump at navigator 1"));
        assert_eq!(confirmed(&s), Some((5, jumped)));
    }

    #[test]
    fn unprocessed_navigators_without_a_confirmed_pose_are_errors() {
        let mut s = session();
        let p = s.unprocessed(0, 0.0, "server overloaded");
        assert_eq!((p.status, p.reason.as_str()), (ERROR, "server overloaded"));
        assert_eq!(p.followed, None);
        // An implausible first estimate is not a pose to fall back to.
        run(&mut s, 1, implausible(head(1)));
        let p = s.unprocessed(2, 4.0, "superseded by a newer navigator");
        assert_eq!(p.status, ERROR);
        assert_eq!(p.followed, None);
    }

    #[test]
    fn a_pending_jump_is_dropped_by_an_estimate_that_does_not_confirm_it() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        run(&mut s, 1, good(jumped));
        let p = run(&mut s, 2, implausible(jumped));
        assert_eq!(p.status, FALLBACK);
        assert_eq!(
            p.reason,
            "brain volume 5 ml outside 15–900 ml; keeping the last confirmed pose (navigator 0); \
             the unconfirmed jump at navigator 1 is dropped"
        );
        assert_eq!(pending(&s), None);
        // So the jumped pose needs a confirmation of its own again.
        let p = run(&mut s, 3, good(jumped));
        assert_eq!(p.status, LOW);
        assert_follows(&s, &p, &head(0));
        let p = run(&mut s, 4, failed());
        assert!(
            p.reason
                .ends_with("the unconfirmed jump at navigator 3 is dropped")
        );
        assert_eq!(pending(&s), None);
        // A good pose back within the limit drops it too.
        run(&mut s, 5, good(jumped));
        let p = run(&mut s, 6, good(head(1)));
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
        assert_eq!(pending(&s), None);
    }

    #[test]
    fn a_resent_navigator_does_not_confirm_its_own_jump() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 120.0);
        assert_eq!(run(&mut s, 1, good(jumped)).status, LOW);
        let p = run(&mut s, 1, good(jumped));
        assert_eq!(p.status, LOW);
        assert_follows(&s, &p, &head(0));
        assert_eq!(confirmed(&s), Some((0, head(0))));
    }

    #[test]
    fn an_index_beyond_the_plan_is_an_error_and_changes_nothing() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let p = run(&mut s, 99, good(head(1)));
        assert_eq!(p.status, ERROR);
        assert!(p.reason.contains("beyond the stack plan"), "{}", p.reason);
        assert_eq!(confirmed(&s), Some((0, head(0))));
    }

    // Tracking and confidence.

    fn tracked_session(mode: TrackingMode, config: &TrackingConfig) -> Prescriber {
        let plan = StackPlan::parallel(Orientation::Axial, 24, 3.0, 3.0).expect("plan");
        Prescriber::new(plan, None).with_tracking(mode, config)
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

    fn sent(p: &Reply) -> Pose {
        p.pose().expect("a pose")
    }

    fn source(p: &Reply) -> Option<PoseSource> {
        p.followed.map(|f| f.source)
    }

    fn ahead(p: &Reply) -> Option<f64> {
        p.followed.map(|f| f.predicted_ahead_s)
    }

    fn miss_probabilities(p: &Reply) -> (Option<f64>, Option<f64>) {
        p.estimate
            .map_or((None, None), |e| (e.p_error_over_30, e.p_error_over_15))
    }

    fn degrees_between(a: &Pose, b: &Pose) -> f64 {
        e3pose_core::metrics::rotation_error(&a.rotation, &b.rotation).to_degrees()
    }

    #[test]
    fn a_raw_session_names_where_each_pose_came_from() {
        let mut s = session();
        assert_eq!(s.mode(), TrackingMode::Raw);
        let p = run(&mut s, 0, good(head(0)));
        assert_eq!(source(&p), Some(PoseSource::Estimate));
        assert_eq!(ahead(&p), Some(0.0));
        assert_eq!(p.estimate.map(|e| e.pose), Some(head(0)));
        let p = run(&mut s, 1, implausible(head(1)));
        assert_eq!(source(&p), Some(PoseSource::Confirmed));
        assert_eq!(p.estimate.map(|e| e.pose), Some(head(1)));
        // An uncalibrated model reports no miss probability.
        assert_eq!(miss_probabilities(&p), (None, None));
    }

    #[test]
    fn a_predicting_session_prescribes_for_the_slice_time() {
        let config = TrackingConfig::default();
        let mut predicted = tracked_session(TrackingMode::Predicted, &config);
        let mut tracked = tracked_session(TrackingMode::Tracked, &config);
        let (mut last_p, mut last_t) = (None, None);
        for k in 0..12 {
            let t = 2.0 * k as f64;
            let est = good(moving_head(t));
            last_p = Some(predicted.prescribe(k, t, &est, &taken_at_once()));
            last_t = Some(tracked.prescribe(k, t, &est, &taken_at_once()));
        }
        let (p, t) = (last_p.expect("replies"), last_t.expect("replies"));
        assert_eq!((p.status, t.status), (OK, OK));
        assert_eq!(source(&p), Some(PoseSource::Predicted));
        assert_eq!(ahead(&p), Some(1.0));
        assert_eq!(source(&t), Some(PoseSource::Tracked));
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
            p.followed.map(|f| f.fov_centre),
            Some(Point3::from(sent(&p).translation))
        );
    }

    #[test]
    fn a_tracked_session_keeps_the_track_through_a_flip_and_a_failure() {
        let mut s = tracked_session(TrackingMode::Tracked, &TrackingConfig::default());
        for k in 0..5 {
            run(&mut s, k, good(head(0)));
        }
        // The flip: the table holds it back as an unconfirmed jump; the track is untouched.
        let p = run(&mut s, 5, good(turned_about_ez(&head(0), 180.0)));
        assert_eq!(p.status, LOW);
        assert_eq!(source(&p), Some(PoseSource::Tracked));
        assert!(degrees_between(&sent(&p), &head(0)) < 0.1);
        let p = run(&mut s, 6, failed());
        assert_eq!(p.status, FALLBACK);
        assert!(degrees_between(&sent(&p), &head(0)) < 0.1);
        let p = s.unprocessed(7, 14.0, "server overloaded");
        assert_eq!(source(&p), Some(PoseSource::Tracked));
        assert!(degrees_between(&sent(&p), &head(0)) < 0.1);
        let p = run(&mut s, 8, good(head(0)));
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
        let mut s = tracked_session(TrackingMode::Tracked, &calm);
        for k in 0..6 {
            run(&mut s, k, good(head(0)));
        }
        let odd = turned_about_ez(&head(0), 50.0);
        let p = run(&mut s, 6, good(odd));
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
        let p = run(&mut s, 7, good(odd));
        assert_eq!(p.status, OK);
        assert!(degrees_between(&sent(&p), &odd) < 1e-6);
        assert_eq!(confirmed(&s), Some((7, odd)));
    }

    #[test]
    fn a_confident_miss_is_never_ok_and_never_the_reference() {
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let mut miss = test_estimate(turned_about_ez(&head(0), 20.0));
        miss.confidence.p_error_over_30 = 0.7;
        miss.confidence.p_error_over_15 = 0.9;
        miss.confidence.max_miss_probability = 0.25;
        let p = run(&mut s, 1, Ok(miss.clone()));
        assert_eq!(p.status, FALLBACK);
        assert!(
            p.reason
                .starts_with("low confidence: P(error > 30°) = 0.70 > 0.25"),
            "{}",
            p.reason
        );
        assert_follows(&s, &p, &head(0));
        assert_eq!(miss_probabilities(&p), (Some(0.7), Some(0.9)));
        assert_eq!(confirmed(&s), Some((0, head(0))));
        // The configured limit overrides the bundle's.
        let lenient = SafetyLimits {
            max_miss_probability: Some(0.8),
            ..taken_at_once()
        };
        let p = s.prescribe(2, 4.0, &Ok(miss.clone()), &lenient);
        assert_eq!(p.status, OK);
        // As the first estimate of a session it is flagged, never OK.
        let mut fresh = session();
        let p = run(&mut fresh, 0, Ok(miss));
        assert_eq!(p.status, LOW);
        assert_eq!(confirmed(&fresh), None);
    }

    #[test]
    fn by_default_a_flip_as_the_first_estimate_is_never_ok_nor_the_reference() {
        let held = SafetyLimits::default();
        assert!(held.confirm_first_estimate);
        let mut s = session();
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
        let p = s.prescribe(1, 2.0, &good(head(1)), &held);
        assert_eq!((p.status, p.vouches_for), (LOW, None));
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
        // Navigator 1's reply sent its own estimate, now confirmed.
        assert_eq!(p.vouches_for, Some(1));
        assert_eq!(confirmed(&s), Some((2, head(2))));
        assert_eq!(s.prescribe(3, 6.0, &good(flip), &held).status, LOW);
        assert_eq!(confirmed(&s), Some((2, head(2))));
    }

    #[test]
    fn a_confirmed_jump_vouches_for_nothing() {
        // Its navigator's reply sent the last confirmed pose, not the jump.
        let mut s = session();
        run(&mut s, 0, good(head(0)));
        let jumped = turned_about_ez(&head(0), 90.0);
        run(&mut s, 1, good(jumped));
        let p = run(&mut s, 2, good(turned_about_ez(&jumped, 4.0)));
        assert_eq!((p.status, p.vouches_for), (OK, None));
    }
}
