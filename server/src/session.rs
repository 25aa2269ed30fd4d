//! Sessions: what the daemon keeps per exam (the stack plan, the
//! prescription rule's state, a recording, counters) and the set of open
//! sessions. The rule itself, one estimate to one reply, is the engine's
//! [`e3pose_engine::prescription`].

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};

use e3pose_core::StackPlan;
use e3pose_core::nalgebra::Point3;
use parking_lot::Mutex;

use crate::recorder::Recorder;
use e3pose_engine::coverage::{CoverageConfig, SessionCoverage};
use e3pose_engine::pipeline::{PipelineError, PoseEstimate};
use e3pose_engine::prescription::{Prescriber, Reply, ReplyStatus, TrackingMode};
use e3pose_engine::safety::{Reference, SafetyLimits};
use e3pose_engine::tracking::TrackingConfig;

/// A session's exchange counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SessionCounts {
    pub navigators: u32,
    pub prescriptions: u32,
    pub errors: u32,
}

#[derive(Debug)]
pub struct Session {
    pub id: String,
    pub plan: StackPlan,
    pub model_id: String,
    prescriber: Mutex<Prescriber>,
    pub recorder: Mutex<Option<Recorder>>,
    navigators: AtomicU32,
    prescriptions: AtomicU32,
    errors: AtomicU32,
    /// Opening order among all sessions (newest = largest).
    pub opened: u64,
    /// Taken by a scanner bridge (ERTI series, MRD connection).
    claimed: AtomicBool,
    /// Where the slices landed and what to re-acquire (None: coverage off);
    /// updated by the coverage observer's thread only.
    pub coverage: Option<Mutex<SessionCoverage>>,
    /// The brain still wants trusted masks (mirrors the coverage state, so
    /// the workers copy a mask only when it will be used).
    wants_brain: AtomicBool,
    /// Observations the coverage observer could not take (its queue was
    /// full), counted here without its lock and handed over by its thread.
    coverage_missed: AtomicU32,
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
            prescriber: Mutex::new(Prescriber::new(plan.clone(), fov_centre)),
            plan,
            model_id,
            recorder: Mutex::new(recorder),
            navigators: AtomicU32::new(0),
            prescriptions: AtomicU32::new(0),
            errors: AtomicU32::new(0),
            opened: OPENED.fetch_add(1, Ordering::Relaxed),
            claimed: AtomicBool::new(false),
            coverage: None,
            wants_brain: AtomicBool::new(false),
            coverage_missed: AtomicU32::new(0),
        }
    }

    /// Keeps coverage for this session (off unless called).
    pub fn with_coverage(mut self, config: CoverageConfig) -> Self {
        self.coverage = Some(Mutex::new(SessionCoverage::new(config, self.plan.clone())));
        self.wants_brain = AtomicBool::new(true);
        self
    }

    pub fn wants_brain(&self) -> bool {
        self.wants_brain.load(Ordering::Relaxed)
    }

    pub fn set_wants_brain(&self, wants: bool) {
        self.wants_brain.store(wants, Ordering::Relaxed);
    }

    /// One observation the coverage observer could not take.
    pub fn note_coverage_missed(&self) {
        self.coverage_missed.fetch_add(1, Ordering::Relaxed);
    }

    /// The observations missed since the last call.
    pub fn take_coverage_missed(&self) -> usize {
        self.coverage_missed.swap(0, Ordering::Relaxed) as usize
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
            let mut p = self.prescriber.lock();
            let raw = Prescriber::new(self.plan.clone(), p.fov_centre());
            *p = raw.with_tracking(mode, config);
        }
        self
    }

    pub fn tracking_mode(&self) -> TrackingMode {
        self.prescriber.lock().mode()
    }

    /// The safety reference now (the last confirmed pose, a pending jump).
    pub fn reference(&self) -> Reference {
        self.prescriber.lock().reference().clone()
    }

    /// Where this session's next navigator should be centred.
    pub fn fov_centre(&self) -> Option<Point3<f64>> {
        self.prescriber.lock().fov_centre()
    }

    /// Turns a pipeline outcome for navigator `index`, acquired at `time_s`,
    /// into the reply by the prescription rule.
    pub fn prescribe(
        &self,
        index: u32,
        time_s: f64,
        outcome: &Result<PoseEstimate, PipelineError>,
        limits: &SafetyLimits,
    ) -> Reply {
        let mut reply = self
            .prescriber
            .lock()
            .prescribe(index, time_s, outcome, limits);
        self.mark_unrecorded(&mut reply);
        reply
    }

    /// The answer to a navigator that was not processed (superseded,
    /// overload, deadline, shutdown, internal error).
    pub fn unprocessed(&self, index: u32, time_s: f64, why: &str) -> Reply {
        let mut reply = self.prescriber.lock().unprocessed(index, time_s, why);
        self.mark_unrecorded(&mut reply);
        reply
    }

    /// Why this session's recording stopped, once a write failed.
    pub fn recording_failure(&self) -> Option<String> {
        self.recorder.lock().as_ref().and_then(Recorder::failure)
    }

    /// A reply of a session whose recording has stopped says so: the
    /// operator must not count on the MCAP file for this exchange.
    fn mark_unrecorded(&self, reply: &mut Reply) {
        if let Some(why) = self.recording_failure() {
            reply.append_reason(&format!("not recorded ({why})"));
        }
    }

    /// A navigator arrived.
    pub fn note_navigator(&self) {
        self.navigators.fetch_add(1, Ordering::Relaxed);
    }

    /// A reply went out.
    pub fn note_reply(&self, reply: &Reply) {
        self.prescriptions.fetch_add(1, Ordering::Relaxed);
        if reply.status == ReplyStatus::Error {
            self.errors.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// A navigator was refused before estimation (it could not be decoded).
    pub fn note_invalid(&self) {
        self.errors.fetch_add(1, Ordering::Relaxed);
    }

    pub fn counts(&self) -> SessionCounts {
        SessionCounts {
            navigators: self.navigators.load(Ordering::Relaxed),
            prescriptions: self.prescriptions.load(Ordering::Relaxed),
            errors: self.errors.load(Ordering::Relaxed),
        }
    }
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
    use e3pose_core::Pose;
    use e3pose_core::geometry::Orientation;
    use e3pose_core::nalgebra::{Rotation3, Vector3};
    use e3pose_proto::v1;

    use super::*;
    use e3pose_engine::safety::test_estimate;

    fn session() -> Session {
        let plan = StackPlan::parallel(Orientation::Axial, 8, 3.0, 3.0).expect("plan");
        Session::new("s".into(), plan, "test".into(), None, None)
    }

    fn head(k: u32) -> Pose {
        Pose::new(
            Rotation3::from_euler_angles(0.3 + (3.0 * k as f64).to_radians(), -0.2, 1.0),
            Vector3::new(10.0 + k as f64, -25.0, 40.0),
        )
    }

    fn good(pose: Pose) -> Result<PoseEstimate, PipelineError> {
        Ok(test_estimate(pose))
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
            r.prescription(&crate::convert::prescription_to_wire("s", "test", &first));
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
            ReplyStatus::Ok,
            "the reply itself is unchanged"
        );
        // Its own reason (it confirms the held first estimate), then the note.
        let (own, _) = next
            .reason
            .split_once("; not recorded (recording write failed")
            .unwrap_or_else(|| panic!("{}", next.reason));
        assert!(
            own.starts_with("confirms the jump at navigator 0 (the session's first estimate)"),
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
