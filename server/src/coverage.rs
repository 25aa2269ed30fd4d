//! The coverage observer: one thread that places each answered navigator's
//! slice in its session's head frame, votes the first trusted brain masks
//! into the session's brain, and answers re-acquisition queries. The workers
//! only hand it what they already have, so the reply path never waits on it.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};

use e3pose_core::Plane;
use e3pose_engine::coverage::{BrainEvidence, NavigatorObservation, ReacquisitionList};
use e3pose_engine::pipeline::PoseEstimate;
use e3pose_engine::prescription::{PoseSource, Reply, ReplyStatus};
use e3pose_proto::convert::plane_from_wire;
use e3pose_proto::v1;
use tokio::sync::oneshot;

use crate::dashboard::Dashboard;
use crate::metrics::Metrics;
use crate::session::Session;

/// Pending observations the thread may hold before new ones are counted as
/// missed (a navigator per worker per second would need minutes to fill it).
const QUEUE: usize = 4096;

/// How long a query waits for the thread before it gives up.
pub const QUERY_TIMEOUT: Duration = Duration::from_secs(5);

// Observations are the common job and queries rare: boxing the larger
// variant would allocate on the worker for every navigator instead.
#[allow(clippy::large_enum_variant)]
enum Job {
    Observe {
        session: Arc<Session>,
        observation: NavigatorObservation,
        /// Boxed: only a session's first few navigators carry one.
        brain: Option<Box<BrainEvidence>>,
    },
    Query {
        session: Arc<Session>,
        count: usize,
        last_slice: Option<Plane>,
        reply: oneshot::Sender<ReacquisitionList>,
    },
}

/// Why a query has no answer.
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error("coverage is switched off on this server ([coverage] enabled = false)")]
    Disabled,
    #[error("the coverage observer is busy; try again")]
    Busy,
    #[error("the coverage observer did not answer within {0:?}")]
    Timeout(Duration),
    #[error("the coverage observer has stopped")]
    Stopped,
}

/// The handle the workers and the handlers share (cheap to clone).
#[derive(Debug, Clone)]
pub struct CoverageObserver {
    tx: SyncSender<Job>,
    metrics: Metrics,
}

/// Where the thread reports.
struct Sinks {
    metrics: Metrics,
    dashboard: Dashboard,
}

impl CoverageObserver {
    /// Starts the thread; it ends when the last handle is dropped.
    pub fn spawn(metrics: Metrics, dashboard: Dashboard) -> std::io::Result<Self> {
        let (tx, rx) = sync_channel(QUEUE);
        let sinks = Sinks {
            metrics: metrics.clone(),
            dashboard,
        };
        std::thread::Builder::new()
            .name("e3pose-coverage".into())
            .spawn(move || run(rx, sinks))?;
        Ok(Self { tx, metrics })
    }

    /// Hands over one answered navigator of `session` (a no-op for sessions
    /// without coverage). The brain mask is copied only while the session's
    /// brain still wants votes and the estimate was trusted.
    pub fn observe(
        &self,
        session: &Arc<Session>,
        navigator: &v1::Navigator,
        reply: &Reply,
        estimate: Option<&PoseEstimate>,
    ) {
        if session.coverage.is_none() {
            return;
        }
        let trusted = reply.status == ReplyStatus::Ok;
        let sent_own_estimate = reply
            .followed
            .is_some_and(|f| f.source == PoseSource::Estimate);
        let observation = NavigatorObservation {
            index: reply.index,
            time_s: navigator.acquisition_time_s,
            trusted_pose: reply.estimate.filter(|_| trusted).map(|e| e.pose),
            unconfirmed_pose: reply
                .estimate
                .filter(|_| !trusted && sent_own_estimate)
                .map(|e| e.pose),
            vouches_for: reply.vouches_for,
            prescribed: reply.followed.map(|f| f.next_plane),
            untrusted_reply: !trusted,
            previous_slice: navigator
                .previous_slice
                .as_ref()
                .and_then(|p| plane_from_wire(p, "previous_slice").ok()),
        };
        let brain = estimate
            .filter(|_| trusted && session.wants_brain())
            .map(|e| {
                Box::new(BrainEvidence {
                    mask: e.brain_mask.clone(),
                    grid: e.unet_grid.clone(),
                    pose: e.pose,
                })
            });
        let job = Job::Observe {
            session: session.clone(),
            observation,
            brain,
        };
        // Counted without the coverage lock, which the observer may hold for
        // a whole snapshot: the reply path never waits on it.
        if let Err(TrySendError::Full(Job::Observe { session, .. })) = self.tx.try_send(job) {
            self.metrics.coverage_missed.inc();
            session.note_coverage_missed();
        }
    }

    /// The session's coverage and re-acquisition list, after every
    /// observation handed over before this call.
    pub async fn query(
        &self,
        session: &Arc<Session>,
        count: usize,
        last_slice: Option<Plane>,
    ) -> Result<ReacquisitionList, QueryError> {
        if session.coverage.is_none() {
            return Err(QueryError::Disabled);
        }
        let (reply, rx) = oneshot::channel();
        let job = Job::Query {
            session: session.clone(),
            count,
            last_slice,
            reply,
        };
        self.tx.try_send(job).map_err(|e| match e {
            TrySendError::Full(_) => QueryError::Busy,
            TrySendError::Disconnected(_) => QueryError::Stopped,
        })?;
        match tokio::time::timeout(QUERY_TIMEOUT, rx).await {
            Ok(Ok(list)) => Ok(list),
            Ok(Err(_)) => Err(QueryError::Stopped),
            Err(_) => Err(QueryError::Timeout(QUERY_TIMEOUT)),
        }
    }
}

fn run(rx: Receiver<Job>, sinks: Sinks) {
    let metrics = &sinks.metrics;
    while let Ok(job) = rx.recv() {
        match job {
            Job::Observe {
                session,
                observation,
                brain,
            } => {
                let Some(c) = &session.coverage else { continue };
                let t = Instant::now();
                let mut c = c.lock();
                c.add_missed(session.take_coverage_missed());
                if let Some(b) = &brain {
                    c.add_brain(b);
                    session.set_wants_brain(c.wants_brain());
                }
                let index = observation.index;
                c.observe(observation);
                // The live map, with the list as it stands (the latest
                // slice is placed as prescribed until the next navigator
                // reports it).
                if let (list, Some(view)) = c.snapshot(0, None) {
                    sinks.dashboard.coverage(&session.id, index, &view, &list);
                }
                metrics
                    .coverage_seconds
                    .with_label_values(&["observe"])
                    .observe(t.elapsed().as_secs_f64());
            }
            Job::Query {
                session,
                count,
                last_slice,
                reply,
            } => {
                let Some(c) = &session.coverage else { continue };
                let t = Instant::now();
                let list = {
                    let mut c = c.lock();
                    c.add_missed(session.take_coverage_missed());
                    c.reacquisition(count, last_slice.as_ref())
                };
                metrics
                    .coverage_seconds
                    .with_label_values(&["query"])
                    .observe(t.elapsed().as_secs_f64());
                let _ = reply.send(list);
            }
        }
    }
}
