//! The e3pose.v1 gRPC service (tonic): sessions, unary Estimate and the
//! bidirectional scanner Stream. Handlers only route; compute runs on the
//! worker pool.

use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use e3pose_core::StackPlan;
use e3pose_core::nalgebra::Point3;
use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_server::PoseFeedback;
use futures::Stream;
use tokio::sync::{mpsc, oneshot};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::convert::{prescription_to_wire, tracking_mode_from_wire, tracking_mode_to_wire};
use crate::metrics::Metrics;
use crate::recorder::{Recorder, unix_now_ns};
use crate::session::{Session, Sessions};
use crate::worker::{Job, JobResult, SubmitError, WorkerPool, finish};
use e3pose_engine::prescription::{Reply, TrackingMode};
use e3pose_engine::tracking::TrackingConfig;
use e3pose_proto::convert::{WireError, plane_to_wire, stack_plan_from_wire};

/// Recording settings.
#[derive(Debug, Clone, Default)]
pub struct RecordingSettings {
    pub dir: Option<PathBuf>,
    /// Record sessions that do not say otherwise.
    pub by_default: bool,
    pub fsync: crate::recorder::Fsync,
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
pub struct AppState {
    pub sessions: Sessions,
    pub pool: parking_lot::Mutex<Option<WorkerPool>>,
    pub model_id: String,
    pub backend: String,
    /// The GPU adapter the backend runs on (`None` on the CPU).
    pub adapter: Option<e3pose_kernels::AdapterSummary>,
    pub metrics: Metrics,
    pub recording: RecordingSettings,
    /// The live dashboard's hub (what the workers publish to).
    pub dashboard: crate::dashboard::Dashboard,
    /// How sessions follow the head unless they ask otherwise.
    pub tracking: TrackingConfig,
}

impl AppState {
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
        self.metrics.navigators.inc();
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
            finish(
                &self.metrics,
                &self.dashboard,
                &job.session,
                &job.navigator,
                &reply,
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
                    dropped: self.metrics.recording_dropped.clone(),
                    failures: self.metrics.recording_failures.clone(),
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
        let session = Arc::new(
            Session::new(
                id.clone(),
                plan,
                self.model_id.clone(),
                recorder,
                fov_centre,
            )
            .with_tracking(mode, &self.tracking),
        );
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
        slot.fill(session.clone());
        self.metrics.sessions_open.set(self.sessions.len() as i64);
        tracing::info!(session = %id, slices = planned.len(), client = %crate::untrusted::loggable(&req.client_name), "session started");
        Ok(session)
    }

    /// Removes a session and closes its recording (off the async threads:
    /// closing waits for the writer).
    pub async fn end_session(
        &self,
        id: &str,
        why: &str,
    ) -> Option<(Arc<Session>, Option<PathBuf>)> {
        let session = self.sessions.remove(id)?;
        self.metrics.sessions_open.set(self.sessions.len() as i64);
        let s = session.clone();
        let why = why.to_string();
        let recording = tokio::task::spawn_blocking(move || close_session(&s, &why))
            .await
            .ok()
            .flatten();
        tracing::info!(session = %id, "session ended");
        Some((session, recording))
    }

    /// Closes every open session's recording (server shutdown).
    pub fn close_all_sessions(&self, why: &str) {
        for s in self.sessions.drain() {
            close_session(&s, why);
        }
        self.metrics.sessions_open.set(0);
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

#[derive(Debug, Clone)]
pub struct Service {
    pub state: Arc<AppState>,
}

fn invalid(e: WireError) -> Status {
    Status::invalid_argument(e.to_string())
}

impl Service {
    fn session(&self, id: &str) -> Result<Arc<Session>, Status> {
        if id.is_empty() {
            return Err(Status::invalid_argument("navigator.session_id is empty"));
        }
        self.state.sessions.get(id).ok_or_else(|| {
            Status::not_found(format!(
                "unknown session {id:?} (start one with StartSession)"
            ))
        })
    }

    fn enqueue(
        &self,
        session: Arc<Session>,
        navigator: v1::Navigator,
    ) -> oneshot::Receiver<JobResult> {
        self.state.enqueue(session, navigator)
    }
}

type PrescriptionStream = Pin<Box<dyn Stream<Item = Result<v1::Prescription, Status>> + Send>>;

#[tonic::async_trait]
impl PoseFeedback for Service {
    async fn start_session(
        &self,
        request: Request<v1::StartSessionRequest>,
    ) -> Result<Response<v1::StartSessionResponse>, Status> {
        let req = request.into_inner();
        let plan = req
            .plan
            .as_ref()
            .ok_or_else(|| invalid(WireError::Missing("plan")))?;
        let plan = stack_plan_from_wire(plan).map_err(invalid)?;
        let session = self
            .state
            .open_session(req, plan, false)
            .await
            .map_err(|e| match e {
                OpenError::TooMany => Status::resource_exhausted("too many open sessions"),
                OpenError::Recorder(why) => Status::internal(why),
            })?;
        let recording = session
            .recorder
            .lock()
            .as_ref()
            .map(|r| r.path().display().to_string())
            .unwrap_or_default();
        Ok(Response::new(v1::StartSessionResponse {
            session_id: session.id.clone(),
            model_id: self.state.model_id.clone(),
            planned_slices: session.plan.slices.iter().map(plane_to_wire).collect(),
            recording,
        }))
    }

    async fn end_session(
        &self,
        request: Request<v1::EndSessionRequest>,
    ) -> Result<Response<v1::EndSessionResponse>, Status> {
        let id = request.into_inner().session_id;
        let (session, recording) = self
            .state
            .end_session(&id, "ended by client")
            .await
            .ok_or_else(|| Status::not_found(format!("unknown session {id:?}")))?;
        let counts = session.counts();
        Ok(Response::new(v1::EndSessionResponse {
            navigators: counts.navigators,
            prescriptions: counts.prescriptions,
            recording: recording
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
        }))
    }

    async fn estimate(
        &self,
        request: Request<v1::Navigator>,
    ) -> Result<Response<v1::Prescription>, Status> {
        let nav = request.into_inner();
        let session = self.session(&nav.session_id)?;
        match self.enqueue(session.clone(), nav).await {
            Ok(Ok(reply)) => Ok(Response::new(prescription_to_wire(
                &session.id,
                &session.model_id,
                &reply,
            ))),
            Ok(Err(e)) => Err(invalid(e)),
            Err(_) => Err(Status::unavailable("worker stopped before answering")),
        }
    }

    type StreamStream = PrescriptionStream;

    /// One reply per navigator. A navigator that cannot be used (unknown
    /// session, invalid data) is answered in the stream with STATUS_ERROR and
    /// the reason, and the stream stays open: one bad frame must not end a scan.
    async fn stream(
        &self,
        request: Request<Streaming<v1::Navigator>>,
    ) -> Result<Response<Self::StreamStream>, Status> {
        let mut inbound = request.into_inner();
        let (out_tx, out_rx) = mpsc::channel::<Result<v1::Prescription, Status>>(64);
        let this = self.clone();
        tokio::spawn(async move {
            let mut pending = tokio::task::JoinSet::new();
            loop {
                let next = inbound.next().await;
                let nav = match next {
                    Some(Ok(nav)) => nav,
                    Some(Err(status)) => {
                        tracing::warn!(code = ?status.code(), message = %status.message(), "scanner stream broke off");
                        break;
                    }
                    None => break,
                };
                let index = nav.index;
                let session_id = nav.session_id.clone();
                let session = match this.session(&session_id) {
                    Ok(s) => s,
                    Err(status) => {
                        this.state
                            .metrics
                            .rejected
                            .with_label_values(&[&format!("{:?}", status.code())])
                            .inc();
                        let reply = Reply::error(index, status.message());
                        let wire = prescription_to_wire(&session_id, "", &reply);
                        if out_tx.send(Ok(wire)).await.is_err() {
                            break;
                        }
                        continue;
                    }
                };
                let rx = this.enqueue(session.clone(), nav);
                let tx = out_tx.clone();
                pending.spawn(async move {
                    let reply = match rx.await {
                        Ok(Ok(reply)) => reply,
                        Ok(Err(e)) => Reply::error(index, format!("invalid navigator: {e}")),
                        Err(_) => Reply::error(index, "worker stopped before answering"),
                    };
                    let wire = prescription_to_wire(&session.id, &session.model_id, &reply);
                    let _ = tx.send(Ok(wire)).await;
                });
            }
            while pending.join_next().await.is_some() {}
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out_rx))))
    }
}
