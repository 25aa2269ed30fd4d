//! The latency soak: many simulated scanners at once, each sending one
//! navigator per TR for the whole run, and the books kept on every reply.
//!
//! `sessions` scanners run, at most `concurrency` at a time (the rest wait
//! for a slot); each streams ⌈duration / TR⌉ navigators of one stack.
//! Starts are staggered over one TR, as independent scanners would be.
//! Navigators come from a small pool simulated up front (a moving head with
//! spin history), so the client's own rendering does not compete with the
//! server for the CPU; every request still carries its own session, index
//! and time.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use e3pose_core::Plane;
use e3pose_proto::v1;
use serde::Serialize;

use crate::link::{LinkError, PoseLink};
use crate::scan::status_name;
use crate::stats::{LedgerReport, ReplyLedger, Summary};
use crate::{
    ArtifactSpec, MotionModel, NavigatorSpec, Phantom, SimError, SpinHistory, acquire_navigator,
};
use e3pose_proto::convert::navigator_from_volume;

/// The latency budget a scanner allows per navigator.
pub const BUDGET_MS: f64 = 1000.0;

#[derive(Debug, Clone)]
pub struct SoakConfig {
    pub sessions: usize,
    pub concurrency: usize,
    pub duration: Duration,
    pub tr_s: f64,
    /// Ask the server to record the sessions (None: its configuration decides).
    pub record: Option<bool>,
}

impl SoakConfig {
    pub fn slices_per_session(&self) -> usize {
        ((self.duration.as_secs_f64() / self.tr_s).ceil() as usize).clamp(1, 4096)
    }

    pub fn validate(&self) -> Result<(), SimError> {
        if self.sessions == 0 || self.sessions > 256 {
            return Err(SimError::param("sessions", "must be 1..=256"));
        }
        if self.concurrency == 0 {
            return Err(SimError::param("concurrency", "must be at least 1"));
        }
        crate::check_range("TR (s)", self.tr_s, 0.01, 60.0)?;
        crate::check_range("duration (s)", self.duration.as_secs_f64(), 0.01, 86_400.0)?;
        Ok(())
    }
}

/// Sees every answered request and its round trip (ms), e.g. for progress.
pub type OnReply = Arc<dyn Fn(&v1::Prescription, f64) + Send + Sync>;

/// Everything the run measured.
#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    pub sessions: usize,
    pub concurrency: usize,
    pub duration_s: f64,
    pub tr_s: f64,
    pub slices_per_session: usize,
    pub wall_s: f64,
    pub requests: u64,
    pub replies: u64,
    pub throughput_per_s: f64,
    /// Client round trip, navigator sent → reply received.
    pub latency_ms: Option<Summary>,
    pub over_budget: usize,
    pub budget_ms: f64,
    /// Server stage timings from the replies that carry them.
    pub stages_ms: BTreeMap<String, Summary>,
    pub status_counts: BTreeMap<String, u64>,
    /// Replies the server gave without running the pipeline, by cause
    /// (shed past the reply budget, superseded, overloaded); they are also
    /// counted in `status_counts` under their FALLBACK/ERROR status.
    pub unestimated_counts: BTreeMap<String, u64>,
    pub ledger: LedgerReport,
    /// Link failures (connect, call, closed stream); timeouts count as lost replies.
    pub link_errors: u64,
    pub first_link_errors: Vec<String>,
    /// The model every opened session ran on, as StartSessionResponse named
    /// it (None when no session opened). Sessions on different models fail
    /// the run ([`SoakError::MixedModels`]).
    pub model_id: Option<String>,
    /// Per scanner, in start order: the session the server opened and the
    /// model it named for it.
    pub session_models: Vec<SessionModel>,
    #[serde(skip)]
    pub latencies_ms: Vec<f64>,
}

/// One scanner's session and the model the server said it runs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SessionModel {
    /// The scanner's number, 0-based, in start order.
    pub scanner: usize,
    /// None: the session never opened (its link error is counted).
    pub session_id: Option<String>,
    pub model_id: Option<String>,
}

/// Why a soak gave no single report.
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The server answered sessions of one run with different models (a
    /// reload mid-run, or several servers behind one address): the
    /// latencies mix models. The report is kept, to be written and read.
    #[error("the soak's sessions ran on different models: {}", describe_models(.models))]
    MixedModels {
        /// Model id → the scanners whose sessions reported it.
        models: BTreeMap<String, Vec<usize>>,
        report: Box<SoakReport>,
    },
}

fn describe_models(models: &BTreeMap<String, Vec<usize>>) -> String {
    models
        .iter()
        .map(|(m, scanners)| {
            let list: Vec<String> = scanners.iter().map(usize::to_string).collect();
            format!("{m:?} (scanners {})", list.join(", "))
        })
        .collect::<Vec<_>>()
        .join(" vs ")
}

impl SoakReport {
    /// Exactly one reply per request and no link failure.
    pub fn passed(&self) -> bool {
        self.ledger.is_clean() && self.link_errors == 0
    }
}

/// Navigators for the pool: one phantom, an active trajectory, each with the
/// spin history of an axial slice through the head acquired 2 s before.
pub fn navigator_pool(
    n: usize,
    seed: u64,
    voxel_mm: f64,
    mut progress: impl FnMut(usize),
) -> Result<Vec<v1::Navigator>, SimError> {
    let phantom = Phantom::sample(30.0, seed)?;
    let motion = MotionModel::active();
    let trajectory = motion.simulate(&phantom.rest_pose(), n.max(1), seed)?;
    let mut pool = Vec::with_capacity(n);
    for (k, s) in trajectory.samples.iter().enumerate() {
        let slice = Plane::new(s.pose);
        let artifacts = ArtifactSpec {
            snr: Some(15.0),
            spin_history: Some(SpinHistory::new(slice, 3.0, 2.0, 4.0)?),
            ..ArtifactSpec::none()
        };
        let spec = NavigatorSpec::new(phantom.uterus_centre()).with_voxel_mm(voxel_mm);
        let a = acquire_navigator(&phantom, &s.pose, &spec, &artifacts, k as u64)?;
        pool.push(navigator_from_volume("", k as u32, 0.0, &a.volume));
        progress(k + 1);
    }
    Ok(pool)
}

#[derive(Debug, Default)]
struct SessionTally {
    /// The session id and model id StartSession returned.
    opened: Option<(String, String)>,
    ledger: ReplyLedger,
    latencies_ms: Vec<f64>,
    stages: BTreeMap<&'static str, Vec<f64>>,
    statuses: BTreeMap<&'static str, u64>,
    unestimated: BTreeMap<&'static str, u64>,
    requests: u64,
    replies: u64,
    link_errors: Vec<String>,
}

impl SessionTally {
    fn reply(&mut self, session: &str, p: &v1::Prescription) {
        self.replies += 1;
        self.ledger.received(session, p.index);
        *self.statuses.entry(status_name(p.status)).or_insert(0) += 1;
        if let Some(cause) = unestimated_cause(&p.reason) {
            *self.unestimated.entry(cause).or_insert(0) += 1;
        }
        if let Some(t) = &p.timings {
            // A failed pipeline (no brain, ...) reports queue, decode and total
            // only; its zeros must not pull the stage percentiles down.
            let completed = t.segment_ms > 0.0;
            for (stage, v) in [
                ("queue", t.queue_ms),
                ("decode", t.decode_ms),
                ("preprocess", t.preprocess_ms),
                ("segment", t.segment_ms),
                ("crop", t.crop_ms),
                ("rotate", t.rotate_ms),
                ("total", t.total_ms),
            ] {
                if completed || matches!(stage, "queue" | "decode" | "total") {
                    self.stages.entry(stage).or_default().push(v);
                }
            }
        }
    }
}

fn plan(slices: usize) -> v1::StackPlan {
    v1::StackPlan {
        kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
            orientation: v1::SliceOrientation::Axial as i32,
            slices: slices as u32,
        })),
        thickness_mm: 3.0,
        spacing_mm: 3.5,
    }
}

async fn one_session<L: PoseLink>(
    link: Result<L, LinkError>,
    n: usize,
    config: SoakConfig,
    pool: Arc<Vec<v1::Navigator>>,
    stagger: Duration,
    on_reply: OnReply,
) -> SessionTally {
    let mut tally = SessionTally::default();
    let mut link = match link {
        Ok(l) => l,
        Err(e) => {
            tally.link_errors.push(e.to_string());
            return tally;
        }
    };
    let slices = config.slices_per_session();
    let opened = link
        .open(v1::StartSessionRequest {
            client_name: format!("e3pose-sim soak {n}"),
            plan: Some(plan(slices)),
            initial_fov: None,
            options: Some(v1::SessionOptions {
                record: config.record,
                label: "soak".into(),
                tracking: None,
            }),
        })
        .await;
    let session = match opened {
        Ok(o) => {
            tally.opened = Some((o.session_id.clone(), o.model_id));
            o.session_id
        }
        Err(e) => {
            tally.link_errors.push(e.to_string());
            return tally;
        }
    };
    tokio::time::sleep(stagger).await;
    let start = tokio::time::Instant::now();
    for k in 0..slices {
        tokio::time::sleep_until(start + Duration::from_secs_f64(k as f64 * config.tr_s)).await;
        let template = &pool[k % pool.len()];
        let mut nav = template.clone();
        nav.session_id = session.clone();
        nav.index = k as u32;
        nav.acquisition_time_s = k as f64 * config.tr_s;
        tally.ledger.sent(&session, nav.index);
        tally.requests += 1;
        let sent = Instant::now();
        match link.exchange(nav).await {
            Ok(p) => {
                let ms = sent.elapsed().as_secs_f64() * 1e3;
                tally.latencies_ms.push(ms);
                tally.reply(&session, &p);
                on_reply(&p, ms);
            }
            // A late reply may still come in: it is read as a stray below.
            Err(LinkError::Timeout { .. }) => {}
            Err(e) => {
                tally.link_errors.push(e.to_string());
                break;
            }
        }
        for p in link.take_stray() {
            tally.reply(&session, &p);
        }
    }
    match link.close().await {
        Ok(closed) => {
            for p in &closed.extra_replies {
                tally.reply(&session, p);
            }
        }
        Err(e) => tally.link_errors.push(e.to_string()),
    }
    tally
}

/// Runs the soak. `connect` makes one link per simulated scanner; `on_reply`
/// sees every answered request (for progress).
///
/// Fails with [`SoakError::MixedModels`] (the report inside) when the
/// sessions that opened did not all report the same model.
pub async fn run_soak<L, F, Fut>(
    connect: F,
    config: &SoakConfig,
    pool: Arc<Vec<v1::Navigator>>,
    on_reply: OnReply,
) -> Result<SoakReport, SoakError>
where
    L: PoseLink + 'static,
    F: Fn() -> Fut,
    Fut: Future<Output = Result<L, LinkError>> + Send + 'static,
{
    config.validate()?;
    if pool.is_empty() {
        return Err(SimError::param("navigator pool", "is empty").into());
    }
    let slots = Arc::new(tokio::sync::Semaphore::new(config.concurrency));
    let t0 = Instant::now();
    let mut tasks = tokio::task::JoinSet::new();
    let wave = config.concurrency.min(config.sessions);
    for n in 0..config.sessions {
        let stagger = Duration::from_secs_f64(config.tr_s * (n % wave) as f64 / wave as f64);
        let link = connect();
        let (cfg, pool, slots, on_reply) = (
            config.clone(),
            pool.clone(),
            slots.clone(),
            on_reply.clone(),
        );
        tasks.spawn(async move {
            let _slot = slots.acquire_owned().await;
            (
                n,
                one_session(link.await, n, cfg, pool, stagger, on_reply).await,
            )
        });
    }
    let mut total = SessionTally::default();
    let mut stages: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
    let mut link_errors = Vec::new();
    let mut session_models: Vec<SessionModel> = (0..config.sessions)
        .map(|scanner| SessionModel {
            scanner,
            session_id: None,
            model_id: None,
        })
        .collect();
    while let Some(done) = tasks.join_next().await {
        let (n, t) = match done {
            Ok(t) => t,
            Err(e) => {
                link_errors.push(format!("session task failed: {e}"));
                continue;
            }
        };
        if let Some((session, model)) = t.opened {
            session_models[n].session_id = Some(session);
            session_models[n].model_id = Some(model);
        }
        total.ledger.merge(t.ledger);
        total.latencies_ms.extend(t.latencies_ms);
        for (k, v) in t.stages {
            stages.entry(k).or_default().extend(v);
        }
        for (k, v) in t.statuses {
            *total.statuses.entry(k).or_insert(0) += v;
        }
        for (k, v) in t.unestimated {
            *total.unestimated.entry(k).or_insert(0) += v;
        }
        total.requests += t.requests;
        total.replies += t.replies;
        link_errors.extend(t.link_errors);
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let mut models: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for s in &session_models {
        if let Some(m) = &s.model_id {
            models.entry(m.clone()).or_default().push(s.scanner);
        }
    }
    let report = SoakReport {
        sessions: config.sessions,
        concurrency: config.concurrency,
        duration_s: config.duration.as_secs_f64(),
        tr_s: config.tr_s,
        slices_per_session: config.slices_per_session(),
        wall_s,
        requests: total.requests,
        replies: total.replies,
        throughput_per_s: total.replies as f64 / wall_s.max(1e-9),
        latency_ms: Summary::of(&total.latencies_ms),
        over_budget: total
            .latencies_ms
            .iter()
            .filter(|&&l| l > BUDGET_MS)
            .count(),
        budget_ms: BUDGET_MS,
        stages_ms: stages
            .into_iter()
            .filter_map(|(k, v)| Summary::of(&v).map(|s| (k.to_string(), s)))
            .collect(),
        status_counts: total
            .statuses
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
        unestimated_counts: total
            .unestimated
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
        ledger: total.ledger.report(),
        link_errors: link_errors.len() as u64,
        first_link_errors: link_errors.into_iter().take(5).collect(),
        model_id: (models.len() == 1)
            .then(|| models.keys().next().cloned())
            .flatten(),
        session_models,
        latencies_ms: total.latencies_ms,
    };
    if models.len() > 1 {
        return Err(SoakError::MixedModels {
            models,
            report: Box::new(report),
        });
    }
    Ok(report)
}

/// Why the server answered without estimating, from the reply's reason (the
/// worker pool's wording: "deadline: …", "superseded …", "server overloaded").
fn unestimated_cause(reason: &str) -> Option<&'static str> {
    if reason.starts_with("deadline") {
        Some("shed past the reply budget")
    } else if reason.starts_with("superseded") {
        Some("superseded")
    } else if reason.starts_with("server overloaded") {
        Some("overloaded")
    } else {
        None
    }
}

/// The text report.
pub fn report_text(r: &SoakReport) -> String {
    let mut s = format!(
        "soak: {} sessions ({} at a time), {} navigators each at TR {} s; {:.1} s wall\n",
        r.sessions, r.concurrency, r.slices_per_session, r.tr_s, r.wall_s
    );
    match (
        &r.model_id,
        r.session_models.iter().any(|m| m.model_id.is_some()),
    ) {
        (Some(m), _) => s.push_str(&format!("model: {m}\n")),
        (None, true) => s.push_str("model: MIXED (see session_models)\n"),
        (None, false) => s.push_str("model: none (no session opened)\n"),
    }
    s.push_str(&format!(
        "requests {}  replies {}  throughput {:.2}/s  over the {} ms budget: {}\n",
        r.requests, r.replies, r.throughput_per_s, r.budget_ms, r.over_budget
    ));
    if let Some(l) = &r.latency_ms {
        s.push_str(&format!(
            "latency ms  p50 {:.1}  p95 {:.1}  p99 {:.1}  max {:.1}  (mean {:.1})\n",
            l.p50, l.p95, l.p99, l.max, l.mean
        ));
    }
    s.push_str("server stage ms      p50      p95      p99      max\n");
    for stage in [
        "queue",
        "decode",
        "preprocess",
        "segment",
        "crop",
        "rotate",
        "total",
    ] {
        if let Some(x) = r.stages_ms.get(stage) {
            s.push_str(&format!(
                "  {:<12} {:>8.1} {:>8.1} {:>8.1} {:>8.1}\n",
                stage, x.p50, x.p95, x.p99, x.max
            ));
        }
    }
    let statuses: Vec<String> = r
        .status_counts
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    s.push_str(&format!("statuses: {}\n", statuses.join(", ")));
    if !r.unestimated_counts.is_empty() {
        let causes: Vec<String> = r
            .unestimated_counts
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        s.push_str(&format!("answered unestimated: {}\n", causes.join(", ")));
    }
    let l = &r.ledger;
    s.push_str(&format!(
        "replies: {} sent, {} answered once, {} lost, {} duplicate, {} unexpected; link errors {}\n",
        l.sent, l.answered_once, l.lost, l.duplicates, l.unexpected, r.link_errors
    ));
    for e in &r.first_link_errors {
        s.push_str(&format!("  link error: {e}\n"));
    }
    s.push_str(if r.passed() {
        "every request got exactly one reply\n"
    } else {
        "FAILED: not every request got exactly one reply\n"
    });
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unestimated_replies_are_told_apart_by_the_servers_reason() {
        let cases = [
            (
                "deadline: waited 1200 ms for a worker; with ~300 ms of compute the reply would miss the 1000 ms budget",
                Some("shed past the reply budget"),
            ),
            ("superseded by a newer navigator", Some("superseded")),
            ("server overloaded", Some("overloaded")),
            ("no brain found above posterior 0.9", None),
            ("", None),
        ];
        for (reason, want) in cases {
            assert_eq!(unestimated_cause(reason), want, "{reason:?}");
        }
    }
}
