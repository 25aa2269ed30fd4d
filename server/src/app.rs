//! The application service: the open sessions, the worker pool, recording
//! and the refusal policy, shared by every interface (gRPC, the ERTI and MRD
//! bridges, HTTP). The adapters translate their wire and call it.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use e3pose_core::nalgebra::Point3;
use e3pose_core::{Plane, StackPlan};
use e3pose_engine::coverage::CoverageConfig;
use e3pose_engine::prescription::TrackingMode;
use e3pose_engine::tracking::TrackingConfig;
use e3pose_proto::convert::plane_to_wire;
use e3pose_proto::v1;
use tokio::sync::oneshot;

use crate::convert::{reacquisition_to_wire, tracking_mode_from_wire, tracking_mode_to_wire};
use crate::coverage::QueryError;
use crate::observers::{Exchange, Observers};
use crate::recorder::{Recorder, unix_now_ns};
use crate::session::{Session, Sessions};
use crate::worker::{Job, JobResult, SubmitError, WorkerPool};

/// Recording settings.
#[derive(Debug, Clone, Default)]
pub struct RecordingSettings {
    pub dir: Option<PathBuf>,
    /// Record sessions that do not say otherwise.
    pub by_default: bool,
    pub fsync: crate::recorder::Fsync,
}

/// What the scanner says at the end of a session.
#[derive(Debug, Clone, Copy, Default)]
pub struct SessionEnd {
    /// Slices the re-acquisition list may name (0: the configured default).
    pub reacquire_count: usize,
    /// Where the last slice was acquired (world), when known.
    pub last_slice: Option<Plane>,
}

/// A session that was ended.
#[derive(Debug)]
pub struct EndedSession {
    pub session: Arc<Session>,
    pub recording: Option<PathBuf>,
    /// None when coverage is off or the observer could not answer.
    pub reacquisition: Option<v1::ReacquisitionList>,
}

/// Why a session could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    #[error("too many open sessions")]
    TooMany,
    #[error("{0}")]
    Recorder(String),
}

/// Everything the handlers share.
#[derive(Debug)]
pub struct App {
    pub sessions: Sessions,
    pub pool: parking_lot::Mutex<Option<WorkerPool>>,
    pub model_id: String,
    pub backend: String,
    /// The GPU adapter the backend runs on (`None` on the CPU).
    pub adapter: Option<e3pose_kernels::AdapterSummary>,
    /// The metrics, the dashboard hub: what every exchange is published to.
    pub observers: Observers,
    pub recording: RecordingSettings,
    /// How sessions follow the head unless they ask otherwise.
    pub tracking: TrackingConfig,
    /// Coverage and re-acquisition (`enabled = false`: none).
    pub coverage: CoverageConfig,
}

impl App {
    fn submit(&self, job: Job) -> Result<(), SubmitError> {
        match self.pool.lock().as_ref() {
            Some(pool) => pool.submit(job),
            None => Err(SubmitError::ShuttingDown(Box::new(job))),
        }
    }

    /// Queues a navigator; the receiver yields exactly one result. Refusals
    /// (overload, shutdown) are answered, counted and recorded here, so every
    /// interface (gRPC, the bridges) follows one policy.
    pub fn enqueue(
        &self,
        session: Arc<Session>,
        navigator: v1::Navigator,
    ) -> oneshot::Receiver<JobResult> {
        self.observers.metrics.navigators.inc();
        session.note_navigator();
        let (tx, rx) = oneshot::channel();
        let job = Job {
            session,
            navigator,
            enqueued: Instant::now(),
            reply: tx,
        };
        if let Err(refused) = self.submit(job) {
            let (job, why) = match refused {
                SubmitError::Overloaded(j) => (j, "server overloaded"),
                SubmitError::ShuttingDown(j) => (j, "server shutting down"),
            };
            let reply =
                job.session
                    .unprocessed(job.navigator.index, job.navigator.acquisition_time_s, why);
            self.observers.publish(
                &job.session,
                Exchange::Answered {
                    navigator: &job.navigator,
                    reply: &reply,
                    estimate: None,
                },
            );
            let _ = job.reply.send(Ok(reply));
        }
        rx
    }

    /// Opens a session: its recording (unless the request or the settings
    /// say not to), the `/session` record, and its place among the open
    /// sessions. `claimed` marks a session a bridge owns from the start.
    pub async fn open_session(
        &self,
        req: v1::StartSessionRequest,
        plan: StackPlan,
        claimed: bool,
    ) -> Result<Arc<Session>, OpenError> {
        let fov_centre = req
            .initial_fov
            .as_ref()
            .and_then(|f| f.centre.as_ref())
            .map(|c| Point3::new(c.x, c.y, c.z));
        // The place first: a full server refuses before it creates a file.
        let slot = self.sessions.reserve().ok_or(OpenError::TooMany)?;
        let id = uuid::Uuid::new_v4().simple().to_string();
        let record = req
            .options
            .as_ref()
            .and_then(|o| o.record)
            .unwrap_or(self.recording.by_default);
        let recorder = match (&self.recording.dir, record) {
            (Some(dir), true) => {
                let dir = dir.clone();
                let hooks = crate::recorder::RecorderHooks {
                    dropped: self.observers.metrics.recording_dropped.clone(),
                    failures: self.observers.metrics.recording_failures.clone(),
                    fsync: self.recording.fsync,
                };
                let sid = id.clone();
                let r = tokio::task::spawn_blocking(move || Recorder::create(&dir, &sid, hooks))
                    .await
                    .map_err(|e| OpenError::Recorder(format!("recorder task failed: {e}")))?
                    .map_err(|e| OpenError::Recorder(e.to_string()))?;
                Some(r)
            }
            _ => None,
        };
        let planned: Vec<v1::Plane> = plan.slices.iter().map(plane_to_wire).collect();
        let mode = req
            .options
            .as_ref()
            .and_then(|o| o.tracking)
            .and_then(tracking_mode_from_wire)
            .unwrap_or_else(|| TrackingMode::configured(&self.tracking));
        let mut session = Session::new(
            id.clone(),
            plan,
            self.model_id.clone(),
            recorder,
            fov_centre,
        )
        .with_tracking(mode, &self.tracking);
        if self.coverage.enabled {
            session = session.with_coverage(CoverageConfig {
                slice_delay_s: self.tracking.slice_delay_s,
                ..self.coverage
            });
        }
        let session = Arc::new(session);
        if claimed {
            session.claim();
        }
        session.record(|r| {
            r.session_started(&v1::SessionStarted {
                session_id: id.clone(),
                request: Some(req.clone()),
                model_id: self.model_id.clone(),
                server_version: env!("CARGO_PKG_VERSION").into(),
                started_unix_s: unix_now_ns() as f64 * 1e-9,
                planned_slices: planned.clone(),
                tracking: tracking_mode_to_wire(mode) as i32,
                slice_delay_s: self.tracking.slice_delay_s,
            })
        });
        if let Some(live) = &self.observers.live {
            live.session_started(&id, session.plan.slices.clone(), session.plan.thickness_mm);
        }
        slot.fill(session.clone());
        self.observers
            .metrics
            .sessions_open
            .set(self.sessions.len() as i64);
        tracing::info!(session = %id, slices = planned.len(), client = %crate::untrusted::loggable(&req.client_name), "session started");
        Ok(session)
    }

    /// The session's coverage and the slices to re-acquire, recorded.
    pub async fn reacquisition(
        &self,
        session: &Arc<Session>,
        count: usize,
        last_slice: Option<Plane>,
    ) -> Result<v1::ReacquisitionList, QueryError> {
        let list = self
            .observers
            .coverage
            .query(session, count, last_slice)
            .await?;
        let wire = reacquisition_to_wire(&session.id, &list, unix_now_ns() as f64 * 1e-9);
        session.record(|r| r.reacquisition(&wire));
        Ok(wire)
    }

    /// Removes a session, answers its final re-acquisition list (recorded
    /// before the recording closes) and closes its recording (off the async
    /// threads: closing waits for the writer).
    pub async fn end_session(&self, id: &str, why: &str, end: SessionEnd) -> Option<EndedSession> {
        // The list first, while the session is still open: once it is out
        // of `sessions`, a shutdown would not close its recording.
        let open = self.sessions.get(id)?;
        let reacquisition = match self
            .reacquisition(&open, end.reacquire_count, end.last_slice)
            .await
        {
            Ok(list) => Some(list),
            Err(QueryError::Disabled) => None,
            Err(e) => {
                tracing::warn!(session = %id, error = %e, "no re-acquisition list at the end of the session");
                None
            }
        };
        let session = self.sessions.remove(id)?;
        self.observers
            .metrics
            .sessions_open
            .set(self.sessions.len() as i64);
        if let Some(live) = &self.observers.live {
            live.session_ended(id);
        }
        let s = session.clone();
        let why = why.to_string();
        let recording = tokio::task::spawn_blocking(move || close_session(&s, &why))
            .await
            .ok()
            .flatten();
        tracing::info!(session = %id, "session ended");
        Some(EndedSession {
            session,
            recording,
            reacquisition,
        })
    }

    /// Closes every open session's recording (server shutdown).
    pub fn close_all_sessions(&self, why: &str) {
        for s in self.sessions.drain() {
            if let Some(live) = &self.observers.live {
                live.session_ended(&s.id);
            }
            close_session(&s, why);
        }
        self.observers.metrics.sessions_open.set(0);
    }
}

fn close_session(s: &Session, why: &str) -> Option<PathBuf> {
    let recorder = s.recorder.lock().take();
    recorder.map(|r| {
        let path = r.path().to_path_buf();
        let counts = s.counts();
        r.close(&v1::SessionEnded {
            session_id: s.id.clone(),
            navigators: counts.navigators,
            prescriptions: counts.prescriptions,
            errors: counts.errors,
            why: why.to_string(),
        });
        path
    })
}
