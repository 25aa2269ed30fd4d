//! The worker pool's overload policy, deterministically: a backend that
//! blocks until released holds the only worker while the queue fills.

mod support;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use e3pose_core::geometry::{Orientation, StackPlan};
use e3pose_core::nalgebra::{Matrix3, Point3};
use e3pose_core::{Grid, Pose};
use e3pose_engine::model::Model;
use e3pose_engine::prescription::ReplyStatus;
use e3pose_engine::safety::SafetyLimits;
use e3pose_kernels::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use e3pose_proto::convert::navigator_from_volume;
use e3pose_server::dashboard::Dashboard;
use e3pose_server::metrics::Metrics;
use e3pose_server::observers::Observers;
use e3pose_server::session::Session;
use e3pose_server::worker::{Job, SubmitError, WorkerPool, WorkerSettings};
use ndarray::Array3;
use support::{Oracle, config, navigator};
use tokio::sync::oneshot;

/// The oracle, but each segmentation after the start-up warm-up waits until
/// the gate opens.
struct Gated {
    inner: Oracle,
    gate: Arc<(Mutex<bool>, std::sync::Condvar)>,
    started: Arc<Mutex<u32>>,
    warmed_up: bool,
}

impl Backend for Gated {
    fn kind(&self) -> BackendKind {
        BackendKind::Cpu
    }
    fn describe(&self) -> String {
        "gated oracle".into()
    }
    fn unet_input_dims(&self) -> [usize; 3] {
        self.inner.unet_input_dims()
    }
    fn e3cnn_input_size(&self) -> usize {
        self.inner.e3cnn_input_size()
    }
    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        if !self.warmed_up {
            self.warmed_up = true;
            return self.inner.segment(input);
        }
        *self.started.lock().expect("lock") += 1;
        let (open, cv) = &*self.gate;
        let mut g = open.lock().expect("lock");
        while !*g {
            g = cv.wait(g).expect("wait");
        }
        drop(g);
        self.inner.segment(input)
    }
    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        self.inner.rotation_axes(input)
    }
}

fn session(id: &str) -> Arc<Session> {
    let plan = StackPlan::parallel(Orientation::Axial, 8, 3.0, 3.0).expect("plan");
    Arc::new(Session::new(id.into(), plan, "gated".into(), None, None))
}

fn job(s: &Arc<Session>, k: u32) -> (Job, oneshot::Receiver<e3pose_server::worker::JobResult>) {
    let g = Grid::centred(
        [80, 80, 48],
        &Matrix3::identity(),
        [3.0; 3],
        Point3::new(12.0, -30.0, 40.0),
    )
    .expect("grid");
    let nav = navigator_from_volume(&s.id, k, 0.0, &navigator(&g, &Pose::identity()));
    let (tx, rx) = oneshot::channel();
    (
        Job {
            session: s.clone(),
            navigator: nav,
            enqueued: Instant::now(),
            reply: tx,
        },
        rx,
    )
}

fn wait_until(mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(30), "timed out");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn newest_wins_overload_is_answered_and_nothing_is_lost() {
    let gate = Arc::new((Mutex::new(false), std::sync::Condvar::new()));
    let started = Arc::new(Mutex::new(0u32));
    let (g, s2) = (gate.clone(), started.clone());
    let model = Model {
        id: "gated".into(),
        preprocess: config(),
        eye_stage: None,
        factory: Arc::new(move || {
            Ok(Box::new(Gated {
                inner: Oracle::new(),
                gate: g.clone(),
                started: s2.clone(),
                warmed_up: false,
            }) as Box<dyn Backend>)
        }),
    };
    let settings = WorkerSettings {
        threads: 1,
        queue_capacity: 1,
        reply_budget: None,
        max_voxels: 1 << 24,
        limits: SafetyLimits::default(),
    };
    let mut pool = WorkerPool::start(
        model,
        settings,
        Observers::new(Metrics::new(), Dashboard::default()).expect("coverage thread"),
    )
    .expect("pool");
    let (a, b, c) = (session("a"), session("b"), session("c"));

    // a0 occupies the only worker.
    let (j, a0) = job(&a, 0);
    pool.submit(j).expect("queued");
    wait_until(|| *started.lock().expect("lock") == 1);
    // b0 waits in the queue (capacity 1); b1 replaces it and b0 is answered at once.
    let (j, mut b0) = job(&b, 0);
    pool.submit(j).expect("queued");
    let (j, b1) = job(&b, 1);
    pool.submit(j).expect("replaces b0");
    let b0 = b0
        .try_recv()
        .expect("b0 answered immediately")
        .expect("a prescription");
    assert!(b0.reason.contains("superseded"), "{}", b0.reason);
    assert_eq!(
        b0.status,
        ReplyStatus::Error,
        "no good pose yet: ERROR, not a guess"
    );
    // c0 finds the queue full: refused synchronously, the caller answers it.
    let (j, _c0) = job(&c, 0);
    match pool.submit(j) {
        Err(SubmitError::Overloaded(j)) => assert_eq!(j.session.id, "c"),
        other => panic!("expected Overloaded, got {other:?}"),
    }

    // Open the gate: a0 and b1 complete with real prescriptions.
    *gate.0.lock().expect("lock") = true;
    gate.1.notify_all();
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .expect("rt");
    let a0 = rt.block_on(a0).expect("a0 answered").expect("valid");
    let b1 = rt.block_on(b1).expect("b1 answered").expect("valid");
    // Both estimated, each its session's first estimate: held, flagged.
    for (p, k) in [(&a0, 0), (&b1, 1)] {
        assert_eq!(
            (p.index, p.status, p.reason.as_str()),
            (k, ReplyStatus::LowConfidence, support::HELD_FIRST_ESTIMATE)
        );
    }
    pool.shutdown();
}

#[test]
fn a_navigator_that_waited_past_the_deadline_is_answered_unestimated() {
    let gate = Arc::new((Mutex::new(false), std::sync::Condvar::new()));
    let started = Arc::new(Mutex::new(0u32));
    let (g, s2) = (gate.clone(), started.clone());
    let model = Model {
        id: "gated".into(),
        preprocess: config(),
        eye_stage: None,
        factory: Arc::new(move || {
            Ok(Box::new(Gated {
                inner: Oracle::new(),
                gate: g.clone(),
                started: s2.clone(),
                warmed_up: false,
            }) as Box<dyn Backend>)
        }),
    };
    // Wide enough that picking up a fresh navigator never nears it on a loaded
    // machine: only b0's deliberate wait (3× the budget) may cross it.
    let limit = Duration::from_millis(500);
    let settings = WorkerSettings {
        threads: 1,
        queue_capacity: 4,
        reply_budget: Some(limit),
        max_voxels: 1 << 24,
        limits: SafetyLimits::default(),
    };
    let mut pool = WorkerPool::start(
        model,
        settings,
        Observers::new(Metrics::new(), Dashboard::default()).expect("coverage thread"),
    )
    .expect("pool");
    let (a, b) = (session("a"), session("b"));
    let (j, a0) = job(&a, 0);
    pool.submit(j).expect("queued");
    wait_until(|| *started.lock().expect("lock") == 1);
    // b0 waits behind a0 for longer than the limit.
    let (j, b0) = job(&b, 0);
    pool.submit(j).expect("queued");
    std::thread::sleep(limit * 3);
    *gate.0.lock().expect("lock") = true;
    gate.1.notify_all();
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .expect("rt");
    let a0 = rt.block_on(a0).expect("a0 answered").expect("valid");
    let b0 = rt.block_on(b0).expect("b0 answered").expect("valid");
    assert_eq!(
        (a0.index, a0.status, a0.reason.as_str()),
        (0, ReplyStatus::LowConfidence, support::HELD_FIRST_ESTIMATE)
    );
    assert!(b0.reason.contains("deadline"), "{}", b0.reason);
    assert_eq!(
        b0.status,
        ReplyStatus::Error,
        "no good pose yet in session b: ERROR, not a guess"
    );
    // Only a0 reached the backend: b0 was never estimated.
    assert_eq!(*started.lock().expect("lock"), 1);
    // A fresh navigator of b is estimated normally, although the gated a0 made
    // the compute average longer than the whole budget.
    let (j, b1) = job(&b, 1);
    pool.submit(j).expect("queued");
    let b1 = rt.block_on(b1).expect("b1 answered").expect("valid");
    // b's first estimate: held, flagged.
    assert_eq!(
        (b1.index, b1.status, b1.reason.as_str()),
        (1, ReplyStatus::LowConfidence, support::HELD_FIRST_ESTIMATE)
    );
    pool.shutdown();
}
