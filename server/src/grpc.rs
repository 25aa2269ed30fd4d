//! The e3pose.v1 gRPC adapter (tonic): sessions, unary Estimate and the
//! bidirectional scanner Stream. Handlers translate the wire and call the
//! application service ([`crate::app::App`]); compute runs on its worker pool.

use std::pin::Pin;
use std::sync::Arc;

use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_server::PoseFeedback;
use futures::Stream;
use tokio::sync::{mpsc, oneshot};
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::app::{App, OpenError, SessionEnd};
use crate::convert::prescription_to_wire;
use crate::coverage::QueryError;
use crate::session::Session;
use crate::worker::JobResult;
use e3pose_core::Plane;
use e3pose_engine::prescription::Reply;
use e3pose_proto::convert::{WireError, plane_from_wire, plane_to_wire, stack_plan_from_wire};

#[derive(Debug, Clone)]
pub struct Service {
    pub state: Arc<App>,
}

fn invalid(e: WireError) -> Status {
    Status::invalid_argument(e.to_string())
}

/// The optional `last_slice` of an end or re-acquisition request.
fn last_slice(p: Option<&v1::Plane>) -> Result<Option<Plane>, Status> {
    p.map(|p| plane_from_wire(p, "last_slice"))
        .transpose()
        .map_err(invalid)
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
        let req = request.into_inner();
        let end = SessionEnd {
            reacquire_count: req.reacquire_count as usize,
            last_slice: last_slice(req.last_slice.as_ref())?,
        };
        let id = req.session_id;
        let ended = self
            .state
            .end_session(&id, "ended by client", end)
            .await
            .ok_or_else(|| Status::not_found(format!("unknown session {id:?}")))?;
        let counts = ended.session.counts();
        Ok(Response::new(v1::EndSessionResponse {
            navigators: counts.navigators,
            prescriptions: counts.prescriptions,
            recording: ended
                .recording
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            reacquisition: ended.reacquisition,
        }))
    }

    async fn reacquisition(
        &self,
        request: Request<v1::ReacquisitionRequest>,
    ) -> Result<Response<v1::ReacquisitionList>, Status> {
        let req = request.into_inner();
        let last = last_slice(req.last_slice.as_ref())?;
        let session = self.session(&req.session_id)?;
        match self
            .state
            .reacquisition(&session, req.count as usize, last)
            .await
        {
            Ok(list) => Ok(Response::new(list)),
            Err(e @ QueryError::Disabled) => Err(Status::failed_precondition(e.to_string())),
            Err(e) => Err(Status::unavailable(e.to_string())),
        }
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
                            .observers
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
