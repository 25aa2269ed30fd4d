//! The compute pool: worker threads, each owning one backend, fed by a
//! bounded queue that holds at most one waiting navigator per session.
//!
//! Overload policy: when a session's navigator is still waiting and a newer
//! one arrives, the newer one takes its place and the older is answered at
//! once (FALLBACK, "superseded"). When the queue is full, a new navigator is
//! answered at once (FALLBACK or ERROR, "server overloaded"). When a worker
//! takes a navigator whose queue wait plus the recent compute time (a moving
//! average) would overrun the reply budget, it answers it without estimating
//! (FALLBACK or ERROR, "deadline"): a reply after the scanner's budget is of
//! no use, and under sustained overload shedding keeps the estimated replies
//! inside it instead of growing a backlog that makes every reply late. A
//! navigator may always have waited a tenth of the budget, so a machine whose
//! compute alone nears or passes the budget still answers with poses, late by
//! at most that tenth beyond its compute. Every navigator gets exactly one
//! reply.

use std::collections::{HashMap, VecDeque};
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use e3pose_kernels::Backend;
use e3pose_proto::v1;
use parking_lot::{Condvar, Mutex};
use tokio::sync::oneshot;

use crate::convert::navigator_volume;
use crate::dashboard::SliceJob;
use crate::metrics::Metrics;
use crate::observers::{Exchange, Observers};
use crate::session::Session;
use crate::views::MaskView;
use e3pose_core::Volume;
use e3pose_engine::eye_stage::EyeSegmenter;
use e3pose_engine::model::Model;
use e3pose_engine::pipeline::{PoseEstimate, StageTimings, estimate_pose_with_eyes};
use e3pose_engine::prescription::{Reply, ReplyStatus, ReplyTimings};
use e3pose_engine::safety::SafetyLimits;
use e3pose_proto::convert::WireError;

/// What a navigator gets back.
pub type JobResult = Result<Reply, WireError>;

#[derive(Debug)]
pub struct Job {
    pub session: Arc<Session>,
    pub navigator: v1::Navigator,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<JobResult>,
}

#[derive(Default)]
struct QueueState {
    order: VecDeque<String>,
    pending: HashMap<String, Job>,
    closed: bool,
}

/// Settings shared by all workers.
#[derive(Debug, Clone)]
pub struct WorkerSettings {
    pub threads: usize,
    pub queue_capacity: usize,
    /// The scanner's reply budget; `None` never sheds.
    pub reply_budget: Option<Duration>,
    pub max_voxels: u64,
    pub limits: SafetyLimits,
}

struct Shared {
    queue: Mutex<QueueState>,
    ready: Condvar,
    settings: WorkerSettings,
    model: Model,
    observers: Observers,
    /// Moving average of decode-to-reply compute time, µs (0 until measured).
    compute_us: AtomicU64,
}

pub struct WorkerPool {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    pub backend_description: String,
    /// The GPU adapter the workers run on, if any.
    pub adapter: Option<e3pose_kernels::AdapterSummary>,
}

impl std::fmt::Debug for WorkerPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WorkerPool")
            .field("threads", &self.threads.len())
            .field("backend", &self.backend_description)
            .finish()
    }
}

/// Refused before it reached the queue.
#[derive(Debug)]
pub enum SubmitError {
    Overloaded(Box<Job>),
    ShuttingDown(Box<Job>),
}

impl WorkerPool {
    /// Builds one backend per thread up front, so a model that cannot run
    /// fails here, at start-up, and not on the first navigator.
    pub fn start(
        model: Model,
        settings: WorkerSettings,
        observers: Observers,
    ) -> Result<Self, e3pose_kernels::KernelError> {
        let threads = settings.threads.max(1);
        let mut backends = Vec::with_capacity(threads);
        for _ in 0..threads {
            let mut b = (model.factory)()?;
            warm_up(b.as_mut())?;
            if let Some(why) = b.take_fallback_notice() {
                tracing::warn!(reason = %why, "backend fell back during warm-up");
                observers.metrics.backend_fallbacks.inc();
            }
            backends.push(b);
        }
        let backend_description = backends[0].describe();
        let adapter = backends[0].adapter();
        let shared = Arc::new(Shared {
            queue: Mutex::new(QueueState::default()),
            ready: Condvar::new(),
            settings,
            model,
            observers,
            compute_us: AtomicU64::new(0),
        });
        let threads = backends
            .into_iter()
            .enumerate()
            .map(|(i, backend)| {
                let shared = shared.clone();
                let name = format!("e3pose-worker-{i}");
                std::thread::Builder::new()
                    .name(name.clone())
                    .spawn(move || worker_loop(&shared, backend))
                    .map_err(|source| e3pose_kernels::KernelError::ThreadSpawn { name, source })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            shared,
            threads,
            backend_description,
            adapter,
        })
    }

    pub fn model(&self) -> &Model {
        &self.shared.model
    }

    /// Queues a navigator. A waiting navigator of the same session is answered
    /// as superseded. Fails when the queue is full or closed.
    pub fn submit(&self, job: Job) -> Result<(), SubmitError> {
        let mut q = self.shared.queue.lock();
        if q.closed {
            return Err(SubmitError::ShuttingDown(Box::new(job)));
        }
        let key = job.session.id.clone();
        if let Some(old) = q.pending.remove(&key) {
            let reply = old.session.unprocessed(
                old.navigator.index,
                old.navigator.acquisition_time_s,
                "superseded by a newer navigator",
            );
            self.shared.observers.publish(
                &old.session,
                Exchange::Answered {
                    navigator: &old.navigator,
                    reply: &reply,
                    estimate: None,
                },
            );
            let _ = old.reply.send(Ok(reply));
            q.pending.insert(key, job);
            return Ok(());
        }
        if q.pending.len() >= self.shared.settings.queue_capacity {
            return Err(SubmitError::Overloaded(Box::new(job)));
        }
        q.order.push_back(key.clone());
        q.pending.insert(key, job);
        self.shared
            .observers
            .metrics
            .queue_depth
            .set(q.pending.len() as i64);
        drop(q);
        self.shared.ready.notify_one();
        Ok(())
    }

    /// Stops taking work, lets the workers finish what is queued, joins them.
    pub fn shutdown(&mut self) {
        self.shared.queue.lock().closed = true;
        self.shared.ready.notify_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// Runs both networks once on blank inputs, so the first navigator of an
/// exam does not pay for first-touch costs and a backend that cannot run
/// fails at start-up. `/readyz` turns ready only after this.
fn warm_up(backend: &mut dyn Backend) -> Result<(), e3pose_kernels::KernelError> {
    let [x, y, z] = backend.unet_input_dims();
    backend.segment(&ndarray::Array3::zeros((x, y, z)))?;
    let n = backend.e3cnn_input_size();
    // A blank crop may give degenerate (zero) axes; only the run matters here.
    backend.rotation_axes(&ndarray::Array3::zeros((n, n, n)))?;
    Ok(())
}

fn worker_loop(shared: &Shared, mut backend: Box<dyn Backend>) {
    let mut eyes = shared.model.eye_segmenter();
    if let Some(stage) = eyes.as_mut() {
        stage.warm_up();
    }
    loop {
        let job = {
            let mut q = shared.queue.lock();
            loop {
                if let Some(key) = q.order.pop_front() {
                    if let Some(job) = q.pending.remove(&key) {
                        shared
                            .observers
                            .metrics
                            .queue_depth
                            .set(q.pending.len() as i64);
                        break job;
                    }
                    continue;
                }
                if q.closed {
                    return;
                }
                shared.ready.wait(&mut q);
            }
        };
        let Job {
            session,
            navigator,
            enqueued,
            reply,
        } = job;
        let waited = enqueued.elapsed();
        let compute = Duration::from_micros(shared.compute_us.load(Ordering::Relaxed));
        if let Some(budget) = shared
            .settings
            .reply_budget
            .filter(|b| waited > allowed_wait(*b, compute))
        {
            let why = format!(
                "deadline: waited {} ms for a worker; with ~{} ms of compute the reply would miss the {} ms budget",
                waited.as_millis(),
                compute.as_millis(),
                budget.as_millis()
            );
            tracing::warn!(session = %session.id, index = navigator.index, waited_ms = waited.as_millis() as u64, "navigator answered unestimated: it would miss the reply budget");
            let p = session.unprocessed(navigator.index, navigator.acquisition_time_s, &why);
            shared.observers.publish(
                &session,
                Exchange::Answered {
                    navigator: &navigator,
                    reply: &p,
                    estimate: None,
                },
            );
            let _ = reply.send(Ok(p));
            continue;
        }
        let started = Instant::now();
        let run = std::panic::catch_unwind(AssertUnwindSafe(|| {
            process(
                shared,
                backend.as_mut(),
                eyes.as_mut(),
                &session,
                &navigator,
                enqueued,
            )
        }));
        let took = started.elapsed().as_micros() as u64;
        let old = shared.compute_us.load(Ordering::Relaxed);
        let avg = if old == 0 { took } else { (4 * old + took) / 5 };
        shared.compute_us.store(avg, Ordering::Relaxed);
        let (result, leftover) = match run {
            Ok(r) => r,
            Err(_) => {
                tracing::error!(session = %session.id, index = navigator.index, "worker panicked; rebuilding its backend");
                if let Ok(b) = (shared.model.factory)() {
                    backend = b;
                }
                eyes = shared.model.eye_segmenter();
                let p = session.unprocessed(
                    navigator.index,
                    navigator.acquisition_time_s,
                    "internal error while estimating the pose",
                );
                shared.observers.publish(
                    &session,
                    Exchange::Answered {
                        navigator: &navigator,
                        reply: &p,
                        estimate: None,
                    },
                );
                (Ok(p), None)
            }
        };
        // The requester may have gone (stream closed); the reply is recorded anyway.
        let _ = reply.send(result);
        // The brain mask's views and the dashboard's drawing start only
        // once the reply is on its way.
        if let Some(left) = leftover {
            aftermath(shared, &session, left);
        }
    }
}

/// What is left of an estimated navigator once its reply is sent.
struct Leftover {
    index: u32,
    status: &'static str,
    volume: Volume,
    estimate: Option<PoseEstimate>,
    pose: Option<e3pose_core::Pose>,
}

/// After the reply: the brain mask goes to the recording and the live view
/// (when either takes it), the navigator and its estimate to a watched
/// dashboard; otherwise they are freed here.
fn aftermath(shared: &Shared, session: &Session, left: Leftover) {
    let observers = &shared.observers;
    if let Some(e) = &left.estimate
        && observers.wants_brain_mask(session)
    {
        observers.brain_mask(
            session,
            MaskView {
                index: left.index,
                grid: e.unet_grid.clone(),
                mask: e.brain_mask.clone(),
            },
        );
    }
    if observers.dashboard.wants_slices() {
        observers.dashboard.offer_slices(SliceJob {
            session: session.id.clone(),
            index: left.index,
            status: left.status,
            volume: left.volume,
            estimate: left.estimate,
            pose: left.pose,
        });
    }
}

/// Estimates one navigator. Besides the reply, it gives back the navigator
/// and its estimate for [`aftermath`], which runs after the reply is sent.
fn process(
    shared: &Shared,
    backend: &mut dyn Backend,
    eyes: Option<&mut EyeSegmenter>,
    session: &Arc<Session>,
    navigator: &v1::Navigator,
    enqueued: Instant,
) -> (JobResult, Option<Leftover>) {
    let queue_s = enqueued.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let volume = match navigator_volume(navigator, shared.settings.max_voxels) {
        Ok(v) => v,
        Err(e) => {
            shared.observers.publish(
                session,
                Exchange::Invalid {
                    navigator,
                    error: &e,
                },
            );
            return (Err(e), None);
        }
    };
    let decode_s = t0.elapsed().as_secs_f64();
    let mut stages = StageTimings::default();
    let outcome = estimate_pose_with_eyes(
        backend,
        eyes,
        &shared.model.preprocess,
        &volume,
        &mut stages,
    );
    let mut reply = session.prescribe(
        navigator.index,
        navigator.acquisition_time_s,
        &outcome,
        &shared.settings.limits,
    );
    let m = &shared.observers.metrics;
    if let Some(why) = backend.take_fallback_notice() {
        flag_backend_fallback(m, session, &mut reply, why);
    }
    m.observe_stage("queue", queue_s);
    m.observe_stage("decode", decode_s);
    // Stage times are reported for failed estimates too (a "no brain" still
    // shows what the segmentation cost); a stage that never ran reads 0 in
    // the reply and stays out of the histograms.
    let t = &stages;
    for (stage, d) in [
        ("preprocess", t.preprocess),
        ("segment", t.segment),
        ("crop", t.crop),
        ("rotate", t.rotate),
        ("confidence", t.confidence),
    ] {
        if !d.is_zero() {
            m.observe_stage(stage, d.as_secs_f64());
        }
    }
    let total = queue_s + t0.elapsed().as_secs_f64();
    m.observe_stage("total", total);
    reply.timings = Some(ReplyTimings {
        queue: Duration::from_secs_f64(queue_s),
        decode: Duration::from_secs_f64(decode_s),
        stages,
        total: Duration::from_secs_f64(total),
    });
    let pose = reply.pose();
    shared.observers.publish(
        session,
        Exchange::Answered {
            navigator,
            reply: &reply,
            estimate: outcome.as_ref().ok(),
        },
    );
    // Moved, not copied: what the aftermath needs, after the reply.
    let left = Leftover {
        index: reply.index,
        status: reply.status.name(),
        volume,
        estimate: outcome.ok(),
        pose,
    };
    (Ok(reply), Some(left))
}

/// The GPU failed while estimating this navigator and the CPU answered it:
/// the reply says so (FALLBACK unless it is already worse), and the worker
/// stays on the CPU.
fn flag_backend_fallback(metrics: &Metrics, session: &Session, reply: &mut Reply, why: String) {
    tracing::warn!(session = %session.id, index = reply.index, reason = %why, "compute backend fell back to the CPU");
    metrics.backend_fallbacks.inc();
    if !matches!(reply.status, ReplyStatus::Fallback | ReplyStatus::Error) {
        reply.status = ReplyStatus::Fallback;
    }
    reply.prefix_reason(&why);
}

/// How long a navigator may have waited for a worker and still be estimated:
/// what the budget leaves after the recent compute time, and never less than
/// a tenth of the budget. (Allowing the whole budget once compute passes it,
/// as before, let a reply take wait + compute, about twice the budget: at 12
/// sessions on 2 cores 45% of replies were over 1 s, p95 2.0 s.)
fn allowed_wait(budget: Duration, compute: Duration) -> Duration {
    budget.saturating_sub(compute).max(budget / 10)
}

#[cfg(test)]
mod deadline_tests {
    use super::*;

    #[test]
    fn the_allowed_wait_is_what_the_budget_leaves_but_never_under_a_tenth() {
        let b = Duration::from_millis(1000);
        let ms = Duration::from_millis;
        assert_eq!(allowed_wait(b, ms(0)), ms(1000));
        assert_eq!(allowed_wait(b, ms(400)), ms(600));
        assert_eq!(allowed_wait(b, ms(900)), ms(100));
        assert_eq!(allowed_wait(b, ms(950)), ms(100));
        // Compute past the budget: poses still come, a tenth late at most.
        assert_eq!(allowed_wait(b, ms(1030)), ms(100));
        assert_eq!(allowed_wait(b, ms(5000)), ms(100));
    }
}
