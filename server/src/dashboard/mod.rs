//! Dashboard room: the live view an operator watches during the exam.
//!
//! The pipeline side calls [`Dashboard::exchange`] for every reply (a few
//! numbers into a bounded per-session trace; no volume is touched) and,
//! only while a browser is subscribed, hands the navigator and its estimate
//! over with [`Dashboard::offer_slices`] after the reply has been sent. A
//! dedicated thread turns that into three small 8-bit views. Everything
//! reaches browsers through a bounded `tokio::sync::broadcast`: a client
//! that falls behind skips events (and is told so); it never holds up a
//! worker.

pub mod http;
pub mod snapshot;

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::Vector3;
use e3pose_core::{Pose, Volume};
use parking_lot::Mutex;
use serde::Serialize;
use tokio::sync::broadcast;

use crate::recorder::unix_now_ns;
use e3pose_engine::coverage::{CoverageView, ReacquisitionList};
use e3pose_engine::pipeline::PoseEstimate;
use e3pose_engine::prescription::Reply;
use snapshot::MaskOnGrid;

/// Events kept for slow browsers before they start skipping.
pub const EVENT_CAPACITY: usize = 64;
/// Sessions the dashboard remembers (the newest).
pub const MAX_SESSIONS: usize = 16;
/// Exchanges remembered per session (a long exam at 3 s is ~1000).
pub const MAX_POINTS: usize = 4096;

/// One server-sent event, serialised once and shared by every subscriber.
#[derive(Debug)]
pub struct Event {
    /// SSE event name: "exchange" or "slices".
    pub kind: &'static str,
    pub json: String,
}

/// Reply statuses as the dashboard counts them (the wire's, plus inputs
/// refused before estimation).
pub const STATUSES: [&str; 5] = ["OK", "LOW_CONFIDENCE", "FALLBACK", "ERROR", "INVALID_INPUT"];

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StatusCounts {
    #[serde(rename = "OK")]
    pub ok: u64,
    #[serde(rename = "LOW_CONFIDENCE")]
    pub low_confidence: u64,
    #[serde(rename = "FALLBACK")]
    pub fallback: u64,
    #[serde(rename = "ERROR")]
    pub error: u64,
    #[serde(rename = "INVALID_INPUT")]
    pub invalid_input: u64,
}

impl StatusCounts {
    fn add(&mut self, status: &str) {
        match status {
            "OK" => self.ok += 1,
            "LOW_CONFIDENCE" => self.low_confidence += 1,
            "FALLBACK" => self.fallback += 1,
            "INVALID_INPUT" => self.invalid_input += 1,
            _ => self.error += 1,
        }
    }
}

/// Stage wall times of one exchange, ms.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct StageMs {
    pub queue: f64,
    pub decode: f64,
    pub preprocess: f64,
    pub segment: f64,
    pub crop: f64,
    pub rotate: f64,
    pub total: f64,
}

/// The head's rotation relative to the session's first pose, degrees:
/// the angle, and the rotation vector's components about the scanner's
/// L, P and S axes.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RotationDeg {
    pub from_first: f64,
    pub about_lps: [f64; 3],
}

/// What a reply says about trusting its pose.
#[derive(Debug, Clone, Copy)]
struct Confidence {
    p_error_over_30: Option<f64>,
    pose_source: Option<&'static str>,
}

/// One exchange, as the trajectory and latency charts need it.
#[derive(Debug, Clone, Serialize)]
pub struct Point {
    /// The navigator's index in the session (as the scanner sent it).
    pub index: u32,
    pub unix_ms: f64,
    pub status: &'static str,
    pub reason: String,
    pub timings_ms: Option<StageMs>,
    pub rotation_deg: Option<RotationDeg>,
    /// Brain centre (LPS mm) and its displacement from the first pose.
    pub translation_mm: Option<[f64; 3]>,
    pub displacement_mm: Option<f64>,
    pub brain_volume_ml: f64,
    /// Calibrated P(rotation error > 30°) of the navigator's estimate.
    pub p_error_over_30: Option<f64>,
    /// Where the pose sent came from (ESTIMATE, CONFIRMED, TRACKED, PREDICTED).
    pub pose_source: Option<&'static str>,
}

#[derive(Debug)]
struct Trace {
    id: String,
    first: Option<Pose>,
    points: VecDeque<Point>,
    counts: StatusCounts,
    /// The newest "slices" event, for a browser that connects later.
    slices: Option<Arc<Event>>,
    /// The newest "coverage" event, likewise.
    coverage: Option<Arc<Event>>,
}

#[derive(Debug, Serialize)]
struct TraceView<'a> {
    id: &'a str,
    counts: StatusCounts,
    points: &'a VecDeque<Point>,
}

#[derive(Debug, Serialize)]
struct ExchangeEvent<'a> {
    session: &'a str,
    counts: StatusCounts,
    point: &'a Point,
}

#[derive(Debug, Serialize)]
struct SlicesEvent<'a> {
    session: &'a str,
    index: u32,
    status: &'static str,
    #[serde(flatten)]
    snapshot: &'a snapshot::Snapshot,
}

#[derive(Debug, Serialize)]
struct ListedSlice {
    slice_index: u32,
    reason: &'static str,
    restores_fraction: f64,
    misplaced_mm: Option<f64>,
}

#[derive(Debug, Serialize)]
struct CoverageEvent<'a> {
    session: &'a str,
    index: u32,
    coverage_gap: Option<f64>,
    gap_after: Option<f64>,
    slices_acquired: usize,
    listed: Vec<ListedSlice>,
    note: &'a str,
    view: &'a CoverageView,
}

/// A session as the picker lists it.
#[derive(Debug, Clone, Serialize)]
pub struct SessionSummary {
    pub id: String,
    pub exchanges: usize,
    pub last_index: Option<u32>,
    pub last_unix_ms: Option<f64>,
    pub counts: StatusCounts,
}

/// What the dashboard thread draws: moved out of the worker after the
/// reply went, so nothing is copied.
#[derive(Debug)]
pub struct SliceJob {
    pub session: String,
    pub index: u32,
    pub status: &'static str,
    pub volume: Volume,
    pub estimate: Option<PoseEstimate>,
    /// The pose the reply followed (the estimate's, or a fallback's).
    pub pose: Option<Pose>,
}

#[derive(Debug)]
struct Hub {
    events: broadcast::Sender<Arc<Event>>,
    traces: Mutex<VecDeque<Trace>>,
    budget_ms: f64,
    slices_built: AtomicU64,
    events_sent: AtomicU64,
    slices_dropped: AtomicU64,
    /// Set when the server stops: live streams end.
    closing: tokio::sync::watch::Sender<bool>,
}

impl Hub {
    /// Counts the event before a watcher can see it, so a watcher that has
    /// received it never reads a count that leaves it out.
    fn broadcast(&self, event: Arc<Event>) {
        self.events_sent.fetch_add(1, Ordering::SeqCst);
        if self.events.send(event).is_err() {
            self.events_sent.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

/// A cheap handle to the dashboard hub; clones share it.
#[derive(Debug, Clone)]
pub struct Dashboard {
    hub: Arc<Hub>,
    jobs: Sender<SliceJob>,
}

/// Counters for tests and `/metrics`-style checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DashboardStats {
    pub slices_built: u64,
    pub events_sent: u64,
    pub slices_dropped: u64,
}

impl Default for Dashboard {
    fn default() -> Self {
        Self::new(1000.0)
    }
}

impl Dashboard {
    /// `budget_ms` is the scanner's reply budget the latency chart marks.
    /// Starts the drawing thread; it ends when the last handle is dropped.
    pub fn new(budget_ms: f64) -> Self {
        let (events, _) = broadcast::channel(EVENT_CAPACITY);
        let hub = Arc::new(Hub {
            events,
            traces: Mutex::new(VecDeque::new()),
            budget_ms,
            slices_built: AtomicU64::new(0),
            events_sent: AtomicU64::new(0),
            slices_dropped: AtomicU64::new(0),
            closing: tokio::sync::watch::Sender::new(false),
        });
        // One navigator in hand and one waiting: a slow draw drops, never queues.
        let (jobs, rx) = bounded::<SliceJob>(1);
        let thread_hub = hub.clone();
        let spawned = std::thread::Builder::new()
            .name("e3pose-dashboard".into())
            .spawn(move || draw_loop(&thread_hub, rx));
        if let Err(e) = spawned {
            tracing::error!(error = %e, "cannot start the dashboard thread; the dashboard shows no slices");
        }
        Self { hub, jobs }
    }

    pub fn budget_ms(&self) -> f64 {
        self.hub.budget_ms
    }

    /// Whether any browser is subscribed right now.
    pub fn is_watched(&self) -> bool {
        self.hub.events.receiver_count() > 0
    }

    /// Ends every live stream (server shutdown).
    pub fn close(&self) {
        self.hub.closing.send_replace(true);
    }

    pub fn closing(&self) -> tokio::sync::watch::Receiver<bool> {
        self.hub.closing.subscribe()
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Event>> {
        self.hub.events.subscribe()
    }

    pub fn stats(&self) -> DashboardStats {
        DashboardStats {
            slices_built: self.hub.slices_built.load(Ordering::Relaxed),
            events_sent: self.hub.events_sent.load(Ordering::SeqCst),
            slices_dropped: self.hub.slices_dropped.load(Ordering::Relaxed),
        }
    }

    /// Notes one reply: its numbers join the session's trace, and watching
    /// browsers get an "exchange" event.
    pub fn exchange(&self, session: &str, reply: &Reply) {
        let timings_ms = reply.timings.as_ref().map(|t| {
            let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
            StageMs {
                queue: ms(t.queue),
                decode: ms(t.decode),
                preprocess: ms(t.stages.preprocess),
                segment: ms(t.stages.segment),
                crop: ms(t.stages.crop),
                rotate: ms(t.stages.rotate),
                total: ms(t.total),
            }
        });
        self.note(
            session,
            reply.index,
            reply.status.name(),
            &reply.reason,
            timings_ms,
            reply.pose(),
            reply.estimate.map_or(0.0, |e| e.brain_volume_ml),
            Confidence {
                p_error_over_30: reply.estimate.and_then(|e| e.p_error_over_30),
                pose_source: reply
                    .followed
                    .map(|f| crate::convert::pose_source_to_wire(f.source).as_str_name()),
            },
        );
    }

    /// Notes a navigator refused before estimation (it could not be decoded).
    pub fn invalid_input(&self, session: &str, index: u32, reason: &str) {
        let none = Confidence {
            p_error_over_30: None,
            pose_source: None,
        };
        self.note(
            session,
            index,
            "INVALID_INPUT",
            reason,
            None,
            None,
            0.0,
            none,
        );
    }

    #[allow(clippy::too_many_arguments)]
    fn note(
        &self,
        session: &str,
        index: u32,
        status: &'static str,
        reason: &str,
        timings_ms: Option<StageMs>,
        pose: Option<Pose>,
        brain_volume_ml: f64,
        confidence: Confidence,
    ) {
        let mut traces = self.hub.traces.lock();
        let trace = trace_mut(&mut traces, session);
        if trace.first.is_none() {
            trace.first = pose;
        }
        let relative = pose.zip(trace.first).map(|(p, first)| {
            // nalgebra's acos-based angle is NaN about the identity; core's is not.
            let angle = rotation_error(&p.rotation, &first.rotation);
            let v = (p.rotation * first.rotation.inverse())
                .axis()
                .map_or(Vector3::zeros(), |axis| {
                    axis.into_inner() * angle.to_degrees()
                });
            (
                RotationDeg {
                    from_first: angle.to_degrees(),
                    about_lps: [v.x, v.y, v.z],
                },
                (p.translation - first.translation).norm(),
            )
        });
        let point = Point {
            index,
            unix_ms: unix_now_ns() as f64 * 1e-6,
            status,
            reason: reason.to_string(),
            timings_ms,
            rotation_deg: relative.map(|r| r.0),
            translation_mm: pose.map(|p| vec3(&p.translation)),
            displacement_mm: relative.map(|r| r.1),
            brain_volume_ml,
            p_error_over_30: confidence.p_error_over_30,
            pose_source: confidence.pose_source,
        };
        trace.counts.add(status);
        if trace.points.len() >= MAX_POINTS {
            trace.points.pop_front();
        }
        if self.is_watched() {
            let event = ExchangeEvent {
                session,
                counts: trace.counts,
                point: &point,
            };
            match serde_json::to_string(&event) {
                Ok(json) => self.send(Event {
                    kind: "exchange",
                    json,
                }),
                Err(e) => tracing::warn!(error = %e, "dashboard event not serialisable"),
            }
        }
        trace.points.push_back(point);
    }

    fn send(&self, event: Event) {
        self.hub.broadcast(Arc::new(event));
    }

    /// Whether a worker should hand its navigator over after replying.
    pub fn wants_slices(&self) -> bool {
        self.is_watched()
    }

    /// Hands a navigator to the drawing thread; dropped when it is busy.
    pub fn offer_slices(&self, job: SliceJob) {
        match self.jobs.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.hub.slices_dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// The session's coverage map and re-acquisition list after navigator
    /// `index` (from the coverage observer's thread): kept for browsers that
    /// connect later, and sent to those watching.
    pub fn coverage(
        &self,
        session: &str,
        index: u32,
        view: &CoverageView,
        list: &ReacquisitionList,
    ) {
        let event = CoverageEvent {
            session,
            index,
            coverage_gap: list.coverage_gap,
            gap_after: list.gap_after,
            slices_acquired: list.slices_acquired,
            listed: list
                .slices
                .iter()
                .map(|s| ListedSlice {
                    slice_index: s.slice_index,
                    reason: crate::convert::reacquire_reason_to_wire(s.reason).as_str_name(),
                    restores_fraction: s.restores_fraction,
                    misplaced_mm: s.misplaced_mm,
                })
                .collect(),
            note: &list.note,
            view,
        };
        let json = match serde_json::to_string(&event) {
            Ok(json) => json,
            Err(e) => {
                tracing::warn!(error = %e, "coverage event not serialisable");
                return;
            }
        };
        let event = Arc::new(Event {
            kind: "coverage",
            json,
        });
        trace_mut(&mut self.hub.traces.lock(), session).coverage = Some(event.clone());
        if self.is_watched() {
            self.hub.broadcast(event);
        }
    }

    /// Newest first.
    pub fn sessions(&self) -> Vec<SessionSummary> {
        let traces = self.hub.traces.lock();
        traces
            .iter()
            .rev()
            .map(|t| SessionSummary {
                id: t.id.clone(),
                exchanges: t.points.len(),
                last_index: t.points.back().map(|p| p.index),
                last_unix_ms: t.points.back().map(|p| p.unix_ms),
                counts: t.counts,
            })
            .collect()
    }

    /// A session's trace and newest slices as one JSON object, or `None`
    /// for a session the dashboard has not seen.
    pub fn session_json(&self, id: &str) -> Option<String> {
        let traces = self.hub.traces.lock();
        let t = traces.iter().find(|t| t.id == id)?;
        let trace = serde_json::to_string(&TraceView {
            id: &t.id,
            counts: t.counts,
            points: &t.points,
        })
        .ok()?;
        let slices = t.slices.as_ref().map_or("null", |e| e.json.as_str());
        let coverage = t.coverage.as_ref().map_or("null", |e| e.json.as_str());
        Some(format!(
            "{{\"budget_ms\":{},\"trace\":{trace},\"slices\":{slices},\"coverage\":{coverage}}}",
            self.hub.budget_ms
        ))
    }
}

fn vec3(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

fn trace_mut<'a>(traces: &'a mut VecDeque<Trace>, id: &str) -> &'a mut Trace {
    match traces.iter().position(|t| t.id == id) {
        Some(i) => &mut traces[i],
        None => {
            if traces.len() >= MAX_SESSIONS {
                traces.pop_front();
            }
            traces.push_back(Trace {
                id: id.to_string(),
                first: None,
                points: VecDeque::with_capacity(64),
                counts: StatusCounts::default(),
                slices: None,
                coverage: None,
            });
            let last = traces.len() - 1;
            &mut traces[last]
        }
    }
}

fn draw_loop(hub: &Hub, rx: Receiver<SliceJob>) {
    for job in rx.iter() {
        // Nobody left to see it: skip the work.
        if hub.events.receiver_count() == 0 {
            continue;
        }
        let mask = job.estimate.as_ref().map(|e| MaskOnGrid {
            mask: &e.brain_mask,
            grid: &e.unet_grid,
        });
        let snap = snapshot::build(&job.volume, mask, job.pose.as_ref());
        hub.slices_built.fetch_add(1, Ordering::Relaxed);
        let json = match serde_json::to_string(&SlicesEvent {
            session: &job.session,
            index: job.index,
            status: job.status,
            snapshot: &snap,
        }) {
            Ok(j) => j,
            Err(e) => {
                tracing::warn!(error = %e, "dashboard slices not serialisable");
                continue;
            }
        };
        let event = Arc::new(Event {
            kind: "slices",
            json,
        });
        if let Some(t) = hub.traces.lock().iter_mut().find(|t| t.id == job.session) {
            t.slices = Some(event.clone());
        }
        hub.broadcast(event);
    }
}
