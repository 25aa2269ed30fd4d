//! A GPU failure mid-exam, seen from the scanner: the navigator is still
//! answered (by the CPU), its reply says FALLBACK with the reason, the
//! server keeps serving, and `/readyz` and `/metrics` show the adapter and
//! the switch. The "GPU" is the test oracle wrapped to report an adapter and
//! to fail over on its third navigator, as `e3pose_kernels::Engine` does.

mod support;

use std::sync::Arc;

use e3pose_core::nalgebra::{Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose};
use e3pose_engine::model::Model;
use e3pose_kernels::{AdapterSummary, Backend, BackendKind, KernelError, RawAxes, Segmentation};
use e3pose_proto::convert::navigator_from_volume;
use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
use e3pose_server::config::Config;
use e3pose_server::serve::start;
use ndarray::Array3;
use support::{Oracle, config, navigator};

const FAIL_AT: usize = 3;

fn adapter() -> AdapterSummary {
    AdapterSummary {
        name: "Test GPU".into(),
        device_type: "DiscreteGpu".into(),
        driver: "testdrv".into(),
        driver_info: "1.0".into(),
        api: "Vulkan".into(),
        software: false,
    }
}

/// The oracle, "on a GPU" until its `FAIL_AT`-th segmentation fails over.
struct FailingGpu {
    inner: Oracle,
    calls: usize,
    notice: Option<String>,
}

impl Backend for FailingGpu {
    fn kind(&self) -> BackendKind {
        if self.calls >= FAIL_AT {
            BackendKind::Cpu
        } else {
            BackendKind::Gpu
        }
    }
    fn describe(&self) -> String {
        "gpu Test GPU".into()
    }
    fn unet_input_dims(&self) -> [usize; 3] {
        self.inner.unet_input_dims()
    }
    fn e3cnn_input_size(&self) -> usize {
        self.inner.e3cnn_input_size()
    }
    fn segment(&mut self, input: &Array3<f32>) -> Result<Segmentation, KernelError> {
        self.calls += 1;
        if self.calls == FAIL_AT {
            self.notice = Some(
                "GPU backend on Test GPU failed (device lost); answered by the CPU backend".into(),
            );
        }
        self.inner.segment(input)
    }
    fn rotation_axes(&mut self, input: &Array3<f32>) -> Result<RawAxes, KernelError> {
        self.inner.rotation_axes(input)
    }
    fn adapter(&self) -> Option<AdapterSummary> {
        (self.calls < FAIL_AT).then(adapter)
    }
    fn take_fallback_notice(&mut self) -> Option<String> {
        self.notice.take()
    }
}

fn head(k: u32) -> Pose {
    Pose::new(
        Rotation3::from_euler_angles(0.3 + 0.05 * k as f64, -0.2, 1.0),
        Vector3::new(10.0 + k as f64, -25.0, 40.0),
    )
}

async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await
    .expect("write");
    let mut out = String::new();
    s.read_to_string(&mut out).await.expect("read");
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_gpu_failure_is_answered_by_the_cpu_and_flagged() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = Config::default();
    cfg.listen.grpc = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.http = "127.0.0.1:0".parse().expect("addr");
    cfg.recording.dir = dir.path().to_path_buf();
    cfg.workers.threads = 1;
    let model = Model {
        id: "fallback-test".into(),
        preprocess: config(),
        eye_stage: None,
        factory: Arc::new(|| {
            Ok(Box::new(FailingGpu {
                inner: Oracle::new(),
                calls: 0,
                notice: None,
            }) as Box<dyn Backend>)
        }),
    };
    let s = start(&cfg, model).await.expect("server starts");
    let ready = http_get(s.http_addr, "/readyz").await;
    assert!(ready.contains("\"name\":\"Test GPU\""), "{ready}");
    assert!(ready.contains("\"backend_fallbacks\":0"), "{ready}");
    let metrics = http_get(s.http_addr, "/metrics").await;
    assert!(
        metrics.contains("e3pose_gpu_adapter_info{api=\"Vulkan\",device_type=\"DiscreteGpu\",driver=\"testdrv\",name=\"Test GPU\"} 1"),
        "{metrics}"
    );

    let mut c = PoseFeedbackClient::connect(format!("http://{}", s.grpc_addr))
        .await
        .expect("connect")
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    let id = c
        .start_session(v1::StartSessionRequest {
            client_name: "test".into(),
            plan: Some(v1::StackPlan {
                kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
                    orientation: v1::SliceOrientation::Coronal as i32,
                    slices: 4,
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
    let dirm = Rotation3::from_euler_angles(0.1, 0.2, -0.3).into_inner();
    let grid = Grid::centred(
        [80, 80, 48],
        &dirm,
        [3.0; 3],
        Point3::new(12.0, -30.0, 40.0),
    )
    .expect("grid");
    // The warm-up navigator was call 1; navigators 0, 1, 2 are calls 2, 3, 4.
    let mut statuses = Vec::new();
    for k in 0..3u32 {
        let n = navigator_from_volume(&id, k, 3.0 * k as f64, &navigator(&grid, &head(k)));
        let p = c.estimate(n).await.expect("answered").into_inner();
        assert!(p.pose.is_some(), "navigator {k} has no pose: {}", p.reason);
        statuses.push((p.status, p.reason));
    }
    // The session's first estimate, held until navigator 1 agrees.
    assert_eq!(
        (statuses[0].0, statuses[0].1.as_str()),
        (
            v1::Status::LowConfidence as i32,
            support::HELD_FIRST_ESTIMATE
        )
    );
    assert_eq!(
        statuses[1].0,
        v1::Status::Fallback as i32,
        "{}",
        statuses[1].1
    );
    assert!(
        statuses[1].1.contains("answered by the CPU"),
        "{}",
        statuses[1].1
    );
    assert_eq!(
        statuses[2].0,
        v1::Status::Ok as i32,
        "the CPU keeps serving: {}",
        statuses[2].1
    );
    let metrics = http_get(s.http_addr, "/metrics").await;
    assert!(
        metrics.contains("e3pose_backend_fallbacks_total 1"),
        "{metrics}"
    );
    let ready = http_get(s.http_addr, "/readyz").await;
    assert!(ready.contains("\"backend_fallbacks\":1"), "{ready}");
    s.shutdown().await.expect("clean shutdown");
}
