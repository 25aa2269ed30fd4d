//! Sessions: a stack plan, the safety reference (last confirmed pose and a
//! pending jump), a recording, and the rule that turns one estimate into one
//! prescription (the decision table is in [`crate::safety`]).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};

use e3pose_core::geometry::prescribe;
use e3pose_core::nalgebra::Point3;
use e3pose_core::{Pose, StackPlan};
use e3pose_proto::v1;
use parking_lot::Mutex;

use crate::convert::{plane_to_wire, point3, pose_to_wire};
use crate::pipeline::{PipelineError, PoseEstimate};
use crate::recorder::Recorder;
use crate::safety::{NavigatorPose, Reference, SafetyLimits, Verdict, judge};

#[derive(Debug, Default)]
pub struct SessionState {
    /// The last confirmed pose and the jump waiting to be confirmed.
    pub reference: Reference,
    pub fov_centre: Option<Point3<f64>>,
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

/// Upper bound on concurrently open sessions (each holds a file and a thread).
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
                reference: Reference::default(),
                fov_centre,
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

    /// Turns a pipeline outcome for navigator `index` into the prescription,
    /// updating the session's reference by the safety rules.
    pub fn prescribe(
        &self,
        index: u32,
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
        let reference = &mut state.reference;
        let dropped = reference.pending.map(|j| j.index);
        let (status, reason, pose) = match outcome {
            Ok(est) => {
                reply.brain_volume_ml = est.brain_volume_ml;
                reply.axis_norms = est.axes.norms.to_vec();
                let verdict = judge(limits, est, index, reference);
                reference.update(index, est.pose, &verdict);
                match verdict {
                    Verdict::Ok => (v1::Status::Ok, String::new(), Some(est.pose)),
                    Verdict::ConfirmsJump { jump, why } => (
                        v1::Status::Ok,
                        format!(
                            "confirms the jump at navigator {} ({}); this pose is the new reference",
                            jump.index,
                            why.join("; ")
                        ),
                        Some(est.pose),
                    ),
                    Verdict::Jump { why, keep } => (
                        v1::Status::LowConfidence,
                        format!(
                            "{} from the last confirmed pose (navigator {}); unconfirmed: \
                             keeping the last confirmed pose until the next navigator agrees",
                            why.join("; "),
                            keep.index
                        ),
                        Some(keep.pose),
                    ),
                    Verdict::Implausible {
                        why,
                        keep: Some(keep),
                    } => (
                        v1::Status::Fallback,
                        format!("{}; {}", why.join("; "), keeping(&keep, dropped)),
                        Some(keep.pose),
                    ),
                    Verdict::Implausible { why, keep: None } => (
                        v1::Status::LowConfidence,
                        format!(
                            "{}; no confirmed pose yet: sent flagged, not kept as the reference",
                            why.join("; ")
                        ),
                        Some(est.pose),
                    ),
                }
            }
            Err(e) => {
                reference.failed();
                match reference.confirmed {
                    Some(keep) => (
                        v1::Status::Fallback,
                        format!("{e}; {}", keeping(&keep, dropped)),
                        Some(keep.pose),
                    ),
                    None => (v1::Status::Error, e.to_string(), None),
                }
            }
        };
        reply.status = status as i32;
        reply.reason = reason;
        if let Some(pose) = pose {
            follow(&mut reply, &pose, plane);
            state.fov_centre = Some(Point3::from(pose.translation));
        }
        reply
    }

    /// The answer to a navigator that was not processed (superseded,
    /// overload, deadline, shutdown, internal error): the last confirmed
    /// pose if there is one. It says nothing about the head, so a pending
    /// jump stays pending.
    pub fn unprocessed(&self, index: u32, why: &str) -> v1::Prescription {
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
                follow(&mut reply, &keep.pose, plane);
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
#[derive(Debug, Default)]
pub struct Sessions {
    map: Mutex<HashMap<String, Arc<Session>>>,
}

impl Sessions {
    pub fn get(&self, id: &str) -> Option<Arc<Session>> {
        self.map.lock().get(id).cloned()
    }

    /// Inserts unless the limit is reached.
    pub fn insert(&self, session: Arc<Session>) -> Result<(), Arc<Session>> {
        let mut map = self.map.lock();
        if map.len() >= MAX_SESSIONS {
            return Err(session);
        }
        map.insert(session.id.clone(), session);
        Ok(())
    }

    /// Claims the newest open session no bridge has taken (a planning tool
    /// opened it with StartSession; the scanner's images arrive over a bridge).
    pub fn claim_newest(&self) -> Option<Arc<Session>> {
        let map = self.map.lock();
        let mut open: Vec<&Arc<Session>> = map.values().filter(|s| !s.is_claimed()).collect();
        open.sort_by_key(|s| std::cmp::Reverse(s.opened));
        open.into_iter().find(|s| s.claim()).cloned()
    }

    pub fn remove(&self, id: &str) -> Option<Arc<Session>> {
        self.map.lock().remove(id)
    }

    pub fn len(&self) -> usize {
        self.map.lock().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn drain(&self) -> Vec<Arc<Session>> {
        self.map.lock().drain().map(|(_, s)| s).collect()
    }
}

#[cfg(test)]
mod tests {
    use e3pose_core::geometry::Orientation;
    use e3pose_core::nalgebra::{Rotation3, Vector3};

    use super::*;
    use crate::convert::pose_from_wire;
    use crate::safety::{jumps, test_estimate};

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
        s.prescribe(k, &outcome, &SafetyLimits::default())
    }

    /// The reply follows exactly `pose`: T, T·P for its slice, the FOV centre.
    fn assert_follows(s: &Session, p: &v1::Prescription, pose: &Pose) {
        let got = pose_from_wire(p.pose.as_ref().expect("a pose")).expect("rigid");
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
            let p = s.unprocessed(k, why);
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
        let p = s.unprocessed(0, "server overloaded");
        assert_eq!((p.status, p.reason.as_str()), (ERROR, "server overloaded"));
        assert_eq!(p.pose, None);
        // An implausible first estimate is not a pose to fall back to.
        run(&s, 1, implausible(head(1)));
        let p = s.unprocessed(2, "superseded by a newer navigator");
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
}
