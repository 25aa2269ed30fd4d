//! What watches the exchanges: the metrics, the live dashboard, each
//! session's counters and its recording, and the optional live Foxglove
//! view. Every interface and the worker pool
//! publish one [`Exchange`] per navigator to [`Observers::publish`], so the
//! bookkeeping is written once. The coverage observer works on its own thread.

use std::sync::Arc;

use bytes::Bytes;
use e3pose_engine::pipeline::PoseEstimate;
use e3pose_engine::prescription::{Reply, ReplyStatus};
use e3pose_proto::convert::WireError;
use e3pose_proto::v1;
use prost::Message;

use crate::convert::{pose_source_to_wire, prescription_to_wire, status_to_wire};
use crate::coverage::CoverageObserver;
use crate::dashboard::Dashboard;
use crate::live::LiveView;
use crate::metrics::Metrics;
use crate::recorder::unix_now_ns;
use crate::session::Session;
use crate::views::MaskView;

/// One navigator's exchange.
#[derive(Debug, Clone, Copy)]
pub enum Exchange<'a> {
    /// Answered with a reply (by the pipeline, or without it: superseded,
    /// overload, deadline, shutdown, internal error).
    Answered {
        navigator: &'a v1::Navigator,
        reply: &'a Reply,
        /// The pipeline's estimate behind the reply, when it ran.
        estimate: Option<&'a PoseEstimate>,
    },
    /// Refused before estimation: the navigator could not be decoded.
    Invalid {
        navigator: &'a v1::Navigator,
        error: &'a WireError,
    },
}

/// The observers, shared by the application service and its worker pool
/// (cheap to clone: each part is a handle).
#[derive(Debug, Clone)]
pub struct Observers {
    pub metrics: Metrics,
    pub dashboard: Dashboard,
    pub coverage: CoverageObserver,
    /// The live Foxglove view, when `[foxglove] live` is on.
    pub live: Option<LiveView>,
}

impl Observers {
    /// Starts the coverage observer's thread.
    pub fn new(metrics: Metrics, dashboard: Dashboard) -> std::io::Result<Self> {
        let coverage = CoverageObserver::spawn(metrics.clone(), dashboard.clone())?;
        Ok(Self {
            metrics,
            dashboard,
            coverage,
            live: None,
        })
    }

    pub fn with_live(mut self, live: Option<LiveView>) -> Self {
        self.live = live;
        self
    }

    /// The live view, while a Foxglove client watches it.
    fn watched_live(&self) -> Option<&LiveView> {
        self.live.as_ref().filter(|l| l.watched())
    }

    /// Whether anything takes `session`'s brain masks (its recording, or a
    /// watched live view): only then is a mask handed over.
    pub fn wants_brain_mask(&self, session: &Session) -> bool {
        let mut recorded = false;
        session.record(|r| recorded = r.accepting());
        recorded || self.watched_live().is_some()
    }

    /// A navigator's brain mask, once its reply has gone out.
    pub fn brain_mask(&self, session: &Session, view: MaskView) {
        let view = Arc::new(view);
        session.record(|r| r.brain_mask(view.clone()));
        if let Some(live) = self.watched_live() {
            live.brain_mask(&session.id, view);
        }
    }

    /// Counts, shows and records one exchange of `session`.
    pub fn publish(&self, session: &Arc<Session>, exchange: Exchange<'_>) {
        match exchange {
            Exchange::Answered {
                navigator,
                reply,
                estimate,
            } => {
                self.answered(session, navigator, reply);
                self.coverage.observe(session, navigator, reply, estimate);
            }
            Exchange::Invalid { navigator, error } => self.invalid(session, navigator, error),
        }
    }

    fn answered(&self, session: &Session, navigator: &v1::Navigator, reply: &Reply) {
        let m = &self.metrics;
        m.replies
            .with_label_values(&[status_to_wire(reply.status).as_str_name()])
            .inc();
        if let Some(p) = reply.estimate.and_then(|e| e.p_error_over_30) {
            m.miss_probability.observe(p);
        }
        if let Some(f) = &reply.followed {
            m.pose_sources
                .with_label_values(&[pose_source_to_wire(f.source).as_str_name()])
                .inc();
        }
        session.note_reply(reply);
        self.dashboard.exchange(&session.id, reply);
        // The navigator is encoded once, for the recording and the live view.
        let mut encoded: Option<Bytes> = None;
        let mut encode = || {
            encoded
                .get_or_insert_with(|| Bytes::from(navigator.encode_to_vec()))
                .clone()
        };
        let wire = prescription_to_wire(&session.id, &session.model_id, reply);
        session.record(|r| {
            if r.accepting() {
                r.navigator_encoded(encode());
            }
            r.prescription(&wire);
        });
        if let Some(live) = self.watched_live() {
            live.exchange(&session.id, Some(encode()), wire);
        }
        if reply.status != ReplyStatus::Ok {
            tracing::info!(session = %session.id, index = reply.index, status = reply.status.name(), reason = %reply.reason, "non-OK prescription");
        }
    }

    fn invalid(&self, session: &Session, navigator: &v1::Navigator, e: &WireError) {
        self.metrics
            .rejected
            .with_label_values(&["InvalidArgument"])
            .inc();
        session.note_invalid();
        tracing::warn!(session = %session.id, index = navigator.index, error = %e, "invalid navigator");
        self.dashboard
            .invalid_input(&session.id, navigator.index, &e.to_string());
        session.record(|r| {
            r.navigator(navigator);
            r.error(&v1::RecordedError {
                session_id: session.id.clone(),
                index: navigator.index,
                code: "InvalidArgument".into(),
                reason: e.to_string(),
                unix_s: unix_now_ns() as f64 * 1e-9,
            });
        });
    }
}
