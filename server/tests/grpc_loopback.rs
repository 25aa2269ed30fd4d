//! The real tonic stack over loopback: sessions, the scanner stream, unary
//! estimates, bad input, concurrency, metrics and the MCAP recording.

mod support;

use std::time::Duration;

use e3pose_core::geometry::{Orientation, StackPlan};
use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose};
use e3pose_proto::convert::{navigator_from_volume, plane_from_wire, pose_from_wire};
use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
use e3pose_server::config::Config;
use e3pose_server::serve::Running;
use support::navigator;
use tonic::Code;
use tonic::transport::Channel;

const SLICES: u32 = 4;

async fn server(record_dir: &std::path::Path, max_message_mib: usize) -> Running {
    server_with(record_dir, |cfg| {
        cfg.limits.max_message_mib = max_message_mib
    })
    .await
}

/// The oracle server on loopback, `adjust` applied to its configuration.
async fn server_with(record_dir: &std::path::Path, adjust: impl FnOnce(&mut Config)) -> Running {
    support::oracle_server(record_dir, adjust).await
}

async fn client(s: &Running) -> PoseFeedbackClient<Channel> {
    PoseFeedbackClient::connect(format!("http://{}", s.grpc_addr))
        .await
        .expect("connect")
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

fn plan() -> v1::StackPlan {
    v1::StackPlan {
        kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
            orientation: v1::SliceOrientation::Coronal as i32,
            slices: SLICES,
        })),
        thickness_mm: 3.0,
        spacing_mm: 3.5,
    }
}

async fn open(c: &mut PoseFeedbackClient<Channel>) -> String {
    c.start_session(v1::StartSessionRequest {
        client_name: "test".into(),
        plan: Some(plan()),
        ..Default::default()
    })
    .await
    .expect("session")
    .into_inner()
    .session_id
}

fn head(k: u32) -> Pose {
    let a = k as f64 * 0.15;
    Pose::new(
        Rotation3::from_euler_angles(0.3 + a, -0.2, 1.0 - a),
        Vector3::new(10.0 + k as f64, -25.0, 40.0),
    )
}

fn grid() -> Grid {
    let dir = Rotation3::from_euler_angles(0.1, 0.2, -0.3).into_inner();
    Grid::centred([80, 80, 48], &dir, [3.0; 3], Point3::new(12.0, -30.0, 40.0)).expect("grid")
}

fn nav(session: &str, k: u32) -> v1::Navigator {
    navigator_from_volume(session, k, 3.0 * k as f64, &navigator(&grid(), &head(k)))
}

fn check_prescription(p: &v1::Prescription, k: u32) {
    assert_eq!(p.index, k);
    support::assert_served(p, k);
    let pose = pose_from_wire(p.pose.as_ref().expect("pose"), "pose").expect("rigid pose");
    assert!(rotation_error(&pose.rotation, &head(k).rotation).to_degrees() < 4.0);
    // The plane must be exactly T_k · P_k.
    let planned =
        StackPlan::parallel(Orientation::Coronal, SLICES as usize, 3.0, 3.5).expect("plan");
    let expected = planned.slices[k as usize].transformed(&pose);
    let got =
        plane_from_wire(p.next_plane.as_ref().expect("plane"), "next_plane").expect("valid plane");
    assert!((got.origin() - expected.origin()).norm() < 1e-6);
    assert!((got.frame.rotation.matrix() - expected.frame.rotation.matrix()).norm() < 1e-6);
    let c = p.next_fov_centre.as_ref().expect("fov centre");
    assert!((Vector3::new(c.x, c.y, c.z) - pose.translation).norm() < 1e-9);
    assert!(p.timings.as_ref().expect("timings").total_ms > 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streamed_session_gets_one_prescription_per_navigator() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), 64).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    let navs: Vec<v1::Navigator> = (0..SLICES).map(|k| nav(&id, k)).collect();
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut replies = c
        .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("stream")
        .into_inner();
    // Scanner cadence: send one, wait for its answer, then the next.
    for (k, n) in navs.into_iter().enumerate() {
        tx.send(n).await.expect("send");
        let p = replies.message().await.expect("reply").expect("one reply");
        check_prescription(&p, k as u32);
    }
    drop(tx);
    assert!(replies.message().await.expect("clean end").is_none());
    let end = c
        .end_session(v1::EndSessionRequest {
            session_id: id.clone(),
            ..Default::default()
        })
        .await
        .expect("end")
        .into_inner();
    assert_eq!((end.navigators, end.prescriptions), (SLICES, SLICES));

    // The recording holds the session, every navigator and prescription, and the end.
    let bytes = std::fs::read(&end.recording).expect("recording exists");
    let mut counts = std::collections::BTreeMap::<String, usize>::new();
    for m in mcap::MessageStream::new(&bytes).expect("mcap") {
        let m = m.expect("message");
        *counts.entry(m.channel.topic.clone()).or_default() += 1;
        if m.channel.topic == "/prescription" {
            let p: v1::Prescription = prost::Message::decode(&m.data[..]).expect("decodes");
            assert_eq!(p.session_id, id);
        }
    }
    assert_eq!(counts.get("/session"), Some(&1));
    assert_eq!(counts.get("/navigator"), Some(&(SLICES as usize)));
    assert_eq!(counts.get("/prescription"), Some(&(SLICES as usize)));
    assert_eq!(counts.get("/session_end"), Some(&1));
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&end.recording)
            .expect("stat")
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "recordings hold patient data: owner-only");
    }
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_refused_with_a_reason_while_a_healthy_session_keeps_going() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), 2).await;
    let mut c = client(&s).await;
    let healthy = open(&mut c).await;
    let victim = open(&mut c).await;

    // A healthy session streams concurrently with the abuse below.
    let mut hc = client(&s).await;
    let healthy_id = healthy.clone();
    let healthy_task = tokio::spawn(async move {
        for k in 0..SLICES {
            let p = hc
                .estimate(nav(&healthy_id, k))
                .await
                .expect("healthy estimate")
                .into_inner();
            check_prescription(&p, k);
        }
    });

    let small = {
        let g = Grid::centred(
            [24, 24, 16],
            &Matrix3::identity(),
            [6.0; 3],
            Point3::origin(),
        )
        .expect("grid");
        navigator_from_volume(&victim, 0, 0.0, &navigator(&g, &head(0)))
    };
    let mut cases: Vec<(&str, v1::Navigator, Code)> = Vec::new();
    let mut n = small.clone();
    n.dims = vec![24, 24];
    cases.push(("wrong rank", n, Code::InvalidArgument));
    let mut n = small.clone();
    n.dims = vec![24, 24, 17];
    cases.push(("wrong size", n, Code::InvalidArgument));
    let mut n = small.clone();
    n.voxel_type = 99;
    cases.push(("unknown dtype", n, Code::InvalidArgument));
    let mut n = small.clone();
    n.voxels[400..404].copy_from_slice(&f32::NAN.to_le_bytes());
    cases.push(("NaN voxel", n, Code::InvalidArgument));
    let mut n = small.clone();
    n.voxels[800..804].copy_from_slice(&f32::INFINITY.to_le_bytes());
    cases.push(("Inf voxel", n, Code::InvalidArgument));
    let mut n = small.clone();
    n.affine = vec![0.0; 16];
    cases.push(("zero affine", n, Code::InvalidArgument));
    let mut n = small.clone();
    n.affine[1] = 2.0;
    cases.push(("non-orthogonal affine", n, Code::InvalidArgument));
    let mut n = small.clone();
    n.session_id = "no-such-session".into();
    cases.push(("unknown session", n, Code::NotFound));
    let mut n = small.clone();
    n.dims = vec![128, 128, 64];
    n.voxels = vec![0u8; 128 * 128 * 64 * 4];
    cases.push(("oversized payload", n, Code::OutOfRange));
    for (what, n, code) in cases {
        let err = c.estimate(n).await.expect_err(what);
        assert_eq!(err.code(), code, "{what}: {}", err.message());
        assert!(!err.message().is_empty(), "{what} needs a reason");
    }

    // A stream that breaks off mid-message must not hurt anything.
    {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let mut sc = client(&s).await;
        let stream = sc
            .stream(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .expect("stream");
        tx.send(small.clone()).await.expect("send");
        drop(stream);
        drop(tx);
    }

    healthy_task.await.expect("healthy session unaffected");
    let p = c
        .estimate(small.clone())
        .await
        .expect("victim session still served")
        .into_inner();
    assert_ne!(p.status, v1::Status::Unspecified as i32);

    // Metrics count what was sent.
    let metrics = http_get(s.http_addr, "/metrics").await;
    assert!(
        metrics.contains("e3pose_rejected_total{code=\"InvalidArgument\"} 7"),
        "{metrics}"
    );
    assert!(metrics.contains("e3pose_replies_total{status=\"STATUS_OK\"}"));
    let ready = http_get(s.http_addr, "/readyz").await;
    assert!(ready.contains("\"ready\":true"), "{ready}");

    let end = c
        .end_session(v1::EndSessionRequest {
            session_id: victim.clone(),
            ..Default::default()
        })
        .await
        .expect("end")
        .into_inner();
    let bytes = std::fs::read(&end.recording).expect("recording");
    let errors: Vec<v1::RecordedError> = mcap::MessageStream::new(&bytes)
        .expect("mcap")
        .filter_map(|m| {
            let m = m.expect("message");
            (m.channel.topic == "/error")
                .then(|| prost::Message::decode(&m.data[..]).expect("decodes"))
        })
        .collect();
    assert_eq!(
        errors.len(),
        7,
        "each invalid navigator of this session is recorded"
    );
    assert!(
        errors
            .iter()
            .all(|e| e.code == "InvalidArgument" && !e.reason.is_empty())
    );
    s.shutdown().await.expect("clean shutdown");
}

async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut sock = tokio::net::TcpStream::connect(addr)
        .await
        .expect("http connect");
    let req = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n");
    sock.write_all(req.as_bytes()).await.expect("write");
    let mut out = String::new();
    tokio::time::timeout(Duration::from_secs(10), sock.read_to_string(&mut out))
        .await
        .expect("http answers")
        .expect("read");
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_session_cap_refuses_the_next_session_and_the_open_ones_are_still_served() {
    const CAP: usize = 3;
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server_with(dir.path(), |cfg| cfg.limits.max_sessions = CAP).await;
    let mut c = client(&s).await;
    let mut open_ids = Vec::new();
    for _ in 0..CAP {
        open_ids.push(open(&mut c).await);
    }
    let refused = c
        .start_session(v1::StartSessionRequest {
            client_name: "one too many".into(),
            plan: Some(plan()),
            ..Default::default()
        })
        .await
        .expect_err("the cap is reached");
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(refused.message().contains("too many open sessions"));
    // Every open session is still served.
    for id in &open_ids {
        let p = c.estimate(nav(id, 0)).await.expect("estimate").into_inner();
        check_prescription(&p, 0);
    }
    // Closing one makes room for exactly one more.
    c.end_session(v1::EndSessionRequest {
        session_id: open_ids[0].clone(),
        ..Default::default()
    })
    .await
    .expect("end");
    let next = open(&mut c).await;
    let p = c
        .estimate(nav(&next, 0))
        .await
        .expect("estimate")
        .into_inner();
    check_prescription(&p, 0);
    let again = c
        .start_session(v1::StartSessionRequest {
            plan: Some(plan()),
            ..Default::default()
        })
        .await
        .expect_err("full again");
    assert_eq!(again.code(), Code::ResourceExhausted);
    // A refused session leaves no recording behind: one file per session
    // that was really opened.
    s.shutdown().await.expect("clean shutdown");
    let files = std::fs::read_dir(dir.path())
        .expect("recordings")
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "mcap"))
        })
        .count();
    assert_eq!(
        files,
        CAP + 1,
        "recordings: one per session opened, none for a refusal"
    );

    let mut bad = Config::default();
    bad.limits.max_sessions = 0;
    let err = bad.validate().expect_err("a cap of 0 is refused");
    assert!(err.to_string().contains("limits.max_sessions"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_navigator_beyond_the_plan_is_an_error_reply_and_the_session_goes_on() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), 64).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    let p = c
        .estimate(nav(&id, 0))
        .await
        .expect("estimate")
        .into_inner();
    check_prescription(&p, 0);
    for beyond in [SLICES, SLICES + 7, u32::MAX] {
        let mut n = nav(&id, 1);
        n.index = beyond;
        let p = c
            .estimate(n)
            .await
            .expect("a reply, not a failed call")
            .into_inner();
        assert_eq!(p.index, beyond);
        assert_eq!(p.status, v1::Status::Error as i32, "{}", p.reason);
        assert!(
            p.reason.contains("beyond the stack plan"),
            "{beyond}: {}",
            p.reason
        );
        assert!(
            p.next_plane.is_none(),
            "no plane to send for a slice that is not planned"
        );
    }
    // The session is unharmed: the next planned navigator is answered as usual.
    let p = c
        .estimate(nav(&id, 1))
        .await
        .expect("estimate")
        .into_inner();
    check_prescription(&p, 1);
    s.shutdown().await.expect("clean shutdown");
}
