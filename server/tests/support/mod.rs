//! Shared by the integration tests: the engine's oracle backend (it reads
//! the answer off a synthetic head; `e3pose_engine::oracle`) and that head on
//! any navigator grid; the same backend under a script, for tests that need a
//! given navigator to give an implausible estimate, to fail, or to hold its
//! worker; and servers and clients on loopback built from them.
#![allow(dead_code)]

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};

use e3pose_core::nalgebra::{Point3, Rotation3, Translation3, Vector3};
use e3pose_core::{Grid, Volume};
use e3pose_engine::pipeline::PreprocessConfig;
use e3pose_kernels::{Backend, BackendKind, KernelError, RawAxes, Segmentation};
use ndarray::Array3;

// Each test binary uses its own subset.
#[allow(unused_imports)]
pub use e3pose_engine::oracle::{Oracle, config, navigator, oracle_model};

/// The reason of a session's first reply under the default safety table
/// (`[safety] confirm_first_estimate`): its own estimate, sent flagged until
/// the next navigator agrees with it.
pub const HELD_FIRST_ESTIMATE: &str =
    "the session's first estimate: sent flagged, unconfirmed until the next navigator agrees";

/// What navigator `k` of a session whose estimates all agree gets under the
/// default safety table: the first is held (LOW_CONFIDENCE, its own pose),
/// every later one is OK (the second confirming the first).
pub fn assert_served(p: &e3pose_proto::v1::Prescription, k: u32) {
    use e3pose_proto::v1::Status;
    if k == 0 {
        assert_eq!(
            (p.status, p.reason.as_str()),
            (Status::LowConfidence as i32, HELD_FIRST_ESTIMATE),
            "navigator 0"
        );
    } else {
        assert_eq!(p.status, Status::Ok as i32, "navigator {k}: {}", p.reason);
    }
}

/// What [`Scripted`] does with one navigator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// The oracle's answer.
    Honest,
    /// The oracle's axes scaled by 1e-4: the rotation is the oracle's, but
    /// the estimate is implausible ("weak network output").
    WeakAxes,
    /// A segmentation without brain: the pipeline fails ("no brain found").
    NoBrain,
    /// Holds the worker at the segmentation until [`Script::release`], then
    /// answers as the oracle.
    Hold,
    /// The oracle's axes scaled by 1e-2: still plausible under a zero
    /// agreement limit, but a calibration on the output norms
    /// ([`norm_calibration`]) calls it a likely miss.
    Unsure,
}

/// A confidence calibration that reads only the e_y norm: the oracle's
/// (several voxels) gives P(error > 30°) ≈ 0, [`Act::Unsure`]'s ≈ 1; the
/// threshold is 0.5. No views.
pub fn norm_calibration() -> e3pose_engine::confidence::Calibration {
    use e3pose_engine::confidence::{CALIBRATION_FORMAT, Calibration, Feature, Logistic, Term};
    let model = Logistic {
        intercept: -2.0,
        terms: vec![Term {
            feature: Feature::LogNormEy,
            mean: 0.0,
            scale: 1.0,
            weight: -3.0,
        }],
    };
    Calibration {
        format: CALIBRATION_FORMAT.into(),
        views: 0,
        miss_30: model.clone(),
        miss_15: model,
        max_miss_probability: 0.5,
        eye_stage: None,
        provenance: "test".into(),
    }
}

#[derive(Default)]
struct ScriptState {
    acts: VecDeque<Act>,
    holding: u32,
    released: u32,
}

/// The acts for the coming navigators, in the order their segmentations
/// run ([`Act::Honest`] once it runs out), shared by every backend the
/// model's factory builds.
#[derive(Default)]
pub struct Script {
    state: Mutex<ScriptState>,
    changed: Condvar,
}

impl Script {
    pub fn new() -> Arc<Self> {
        Arc::default()
    }

    /// Queues the act for the next navigator that reaches a backend.
    pub fn push(&self, act: Act) {
        self.state.lock().expect("script").acts.push_back(act);
    }

    /// How many navigators have reached an [`Act::Hold`] so far.
    pub fn holding(&self) -> u32 {
        self.state.lock().expect("script").holding
    }

    /// Lets the longest-held navigator go on.
    pub fn release(&self) {
        self.state.lock().expect("script").released += 1;
        self.changed.notify_all();
    }

    fn next(&self) -> Act {
        let mut s = self.state.lock().expect("script");
        let act = s.acts.pop_front().unwrap_or(Act::Honest);
        if act == Act::Hold {
            s.holding += 1;
            let ticket = s.holding;
            self.changed.notify_all();
            while s.released < ticket {
                s = self.changed.wait(s).expect("script");
            }
        }
        act
    }
}

/// The oracle under a [`Script`].
pub struct Scripted {
    inner: Oracle,
    script: Arc<Script>,
    act: Act,
}

impl Scripted {
    pub fn new(script: Arc<Script>) -> Self {
        Self {
            inner: Oracle::new(),
            script,
            act: Act::Honest,
        }
    }
}

impl Backend for Scripted {
    fn kind(&self) -> BackendKind {
        BackendKind::Cpu
    }
    fn describe(&self) -> String {
        "scripted oracle".into()
    }
    fn unet_input_dims(&self) -> [usize; 3] {
        self.inner.unet_input_dims()
    }
    fn e3cnn_input_size(&self) -> usize {
        self.inner.e3cnn_input_size()
    }
    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        self.act = self.script.next();
        let mut seg = self.inner.segment(input)?;
        if self.act == Act::NoBrain {
            seg.probabilities
                .index_axis_mut(ndarray::Axis(0), 0)
                .fill(1.0);
            seg.probabilities
                .index_axis_mut(ndarray::Axis(0), 1)
                .fill(0.0);
        }
        Ok(seg)
    }
    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        let mut raw = self.inner.rotation_axes(input)?;
        let scale = match self.act {
            Act::WeakAxes => 1e-4,
            Act::Unsure => 1e-2,
            _ => 1.0,
        };
        for axis in [&mut raw.e_x, &mut raw.e_y, &mut raw.e_z] {
            axis.iter_mut().for_each(|c| *c *= scale);
        }
        Ok(raw)
    }
}

/// The navigators' grid of the gRPC tests: 80 × 80 × 48 voxels of 3 mm,
/// obliquely oriented, about the head.
pub fn oblique_grid() -> Grid {
    let dir = Rotation3::from_euler_angles(0.1, 0.2, -0.3).into_inner();
    Grid::centred([80, 80, 48], &dir, [3.0; 3], Point3::new(12.0, -30.0, 40.0)).expect("grid")
}

/// The same voxels under an affine turned by 180° about the world z axis
/// through the grid's centre: the head appears turned by 180°.
pub fn under_turned_affine(v: &Volume) -> Volume {
    let c = v.grid().centre().coords;
    let turn = Translation3::from(c).to_homogeneous()
        * Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI).to_homogeneous()
        * Translation3::from(-c).to_homogeneous();
    Volume::new(v.data().clone(), turn * v.affine()).expect("finite navigator")
}

/// A server on loopback ports (chosen by the OS) with one worker whose
/// backend follows `script`: `cfg` with its listeners, recording directory
/// and worker count set here, the model "scripted-test" on `preprocess`.
pub async fn scripted_server(
    record_dir: &std::path::Path,
    script: &Arc<Script>,
    mut cfg: e3pose_server::config::Config,
    preprocess: PreprocessConfig,
) -> e3pose_server::serve::Running {
    cfg.listen.grpc = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.http = "127.0.0.1:0".parse().expect("addr");
    cfg.recording.dir = record_dir.to_path_buf();
    cfg.workers.threads = 1;
    let script = script.clone();
    let model = e3pose_engine::model::Model {
        id: "scripted-test".into(),
        preprocess,
        eye_stage: None,
        factory: Arc::new(move || Ok(Box::new(Scripted::new(script.clone())) as Box<dyn Backend>)),
    };
    e3pose_server::serve::start(&cfg, model)
        .await
        .expect("server starts")
}

/// The oracle server on loopback ports (chosen by the OS), two workers,
/// recording into `record_dir`, `adjust` applied to its configuration last.
pub async fn oracle_server(
    record_dir: &std::path::Path,
    adjust: impl FnOnce(&mut e3pose_server::config::Config),
) -> e3pose_server::serve::Running {
    let mut cfg = e3pose_server::config::Config::default();
    cfg.listen.grpc = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.http = "127.0.0.1:0".parse().expect("addr");
    cfg.recording.dir = record_dir.to_path_buf();
    cfg.workers.threads = 2;
    adjust(&mut cfg);
    cfg.validate().expect("a valid test configuration");
    e3pose_server::serve::start(&cfg, oracle_model())
        .await
        .expect("server starts")
}

/// A client of `s`'s gRPC port (64 MiB messages) and a new session planned
/// as `slices` axial slices of 3 mm every 3.5 mm.
pub async fn client_with_session(
    s: &e3pose_server::serve::Running,
    slices: u32,
) -> (
    e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient<tonic::transport::Channel>,
    String,
) {
    use e3pose_proto::v1;
    let mut c =
        v1::pose_feedback_client::PoseFeedbackClient::connect(format!("http://{}", s.grpc_addr))
            .await
            .expect("connect")
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20);
    let id = c
        .start_session(v1::StartSessionRequest {
            client_name: "test".into(),
            plan: Some(v1::StackPlan {
                kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
                    orientation: v1::SliceOrientation::Axial as i32,
                    slices,
                })),
                thickness_mm: 3.0,
                spacing_mm: 3.5,
            }),
            ..Default::default()
        })
        .await
        .expect("session")
        .into_inner()
        .session_id;
    (c, id)
}

/// The abuse tests' navigator: the synthetic head, turned and shifted a
/// little, on an axis-aligned 64 × 64 × 40 grid of 3 mm voxels.
pub fn plain_navigator() -> Volume {
    let grid = Grid::centred(
        [64, 64, 40],
        &Rotation3::identity().into_inner(),
        [3.0; 3],
        Point3::new(0.0, 0.0, 0.0),
    )
    .expect("grid");
    let head = e3pose_core::Pose::new(
        Rotation3::from_euler_angles(0.2, -0.1, 0.4),
        Vector3::new(2.0, -3.0, 1.0),
    );
    navigator(&grid, &head)
}

/// Reads `c` until the server closes it (end of stream or reset) and gives
/// what it sent before closing; an error if it is still open after `limit`.
pub async fn closed_within(
    c: &mut tokio::net::TcpStream,
    limit: std::time::Duration,
) -> Result<Vec<u8>, String> {
    use tokio::io::AsyncReadExt;
    let t = std::time::Instant::now();
    let mut got = Vec::new();
    let mut buf = [0u8; 1024];
    loop {
        match tokio::time::timeout(limit.saturating_sub(t.elapsed()), c.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return Ok(got),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => {
                return Err(format!(
                    "still open after {limit:?}; sent {:?}",
                    String::from_utf8_lossy(&got)
                ));
            }
        }
    }
}
