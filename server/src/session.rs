//! Sessions: a stack plan, the last good pose, a recording, and the rule
//! that turns one estimate into one prescription.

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
use crate::safety::{SafetyLimits, Verdict, judge};

#[derive(Debug, Default)]
pub struct SessionState {
    pub last_good: Option<Pose>,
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
                last_good: None,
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
    /// updating the session's last good pose by the safety rules.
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
        let (status, reason, pose) = match outcome {
            Ok(est) => {
                reply.brain_volume_ml = est.brain_volume_ml;
                reply.axis_norms = est.axes.norms.to_vec();
                match judge(limits, est, state.last_good.as_ref()) {
                    Verdict::Ok => {
                        state.last_good = Some(est.pose);
                        (v1::Status::Ok, String::new(), Some(est.pose))
                    }
                    Verdict::LowConfidence(why) => {
                        state.last_good = Some(est.pose);
                        (v1::Status::LowConfidence, why.join("; "), Some(est.pose))
                    }
                    Verdict::Fallback(why) => (
                        v1::Status::Fallback,
                        format!("{}; reusing the last good pose", why.join("; ")),
                        state.last_good,
                    ),
                }
            }
            Err(e) => match state.last_good {
                Some(p) => (
                    v1::Status::Fallback,
                    format!("{e}; reusing the last good pose"),
                    Some(p),
                ),
                None => (v1::Status::Error, e.to_string(), None),
            },
        };
        reply.status = status as i32;
        reply.reason = reason;
        if let Some(pose) = pose {
            follow(&mut reply, &pose, plane);
            state.fov_centre = Some(Point3::from(pose.translation));
        }
        reply
    }

    /// The answer to a navigator that was not processed (superseded, overload, shutdown).
    pub fn unprocessed(&self, index: u32, why: &str) -> v1::Prescription {
        let state = self.state.lock();
        let mut reply = v1::Prescription {
            session_id: self.id.clone(),
            index,
            model_id: self.model_id.clone(),
            reason: why.to_string(),
            ..Default::default()
        };
        match (state.last_good, self.plan.slices.get(index as usize)) {
            (Some(pose), Some(plane)) => {
                reply.status = v1::Status::Fallback as i32;
                reply.reason = format!("{why}; reusing the last good pose");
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
