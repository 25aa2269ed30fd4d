//! The ERTI and MRD bridges over loopback against the scanner-side clients
//! of `e3pose-client-sim` (encoders written apart from the server's
//! decoders): poses and prescriptions through each protocol, the ping
//! rules, the recording, and bad senders (wrong magic, absurd sizes,
//! truncation, slow-loris, unknown ids) that are refused while the
//! listener keeps serving.

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use e3pose_client_sim::bridge_client::erti::{ErtiClient, ErtiOptions, PingReply};
use e3pose_client_sim::bridge_client::mrd::MrdClient;
use e3pose_client_sim::bridge_client::{SliceFrame, erti as erti_client};
use e3pose_core::geometry::{Orientation, StackPlan, prescribe};
use e3pose_core::nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose, Volume};
use e3pose_engine::oracle::{navigator, oracle_model};
use e3pose_proto::v1;
use e3pose_server::config::{Config, PlanSource};
use e3pose_server::serve::{Running, start};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const SLICES: u32 = 4;
const WAIT: Duration = Duration::from_secs(60);

async fn server(record_dir: &Path, tweak: impl FnOnce(&mut Config)) -> Running {
    let mut cfg = Config::default();
    let any: SocketAddr = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.grpc = any;
    cfg.listen.http = any;
    cfg.recording.dir = record_dir.to_path_buf();
    cfg.workers.threads = 1;
    for stack in [&mut cfg.erti.stack, &mut cfg.mrd.stack] {
        stack.orientation = "coronal".into();
        stack.slices = SLICES;
    }
    cfg.erti.enabled = true;
    cfg.erti.images = any;
    cfg.erti.transforms = any;
    cfg.mrd.enabled = true;
    cfg.mrd.listen = any;
    tweak(&mut cfg);
    let model = oracle_model();
    start(&cfg, model).await.expect("server starts")
}

fn head(k: u32) -> Pose {
    let a = k as f64 * 0.12;
    Pose::new(
        Rotation3::from_euler_angles(0.25 + a, -0.3, 0.9 - a),
        Vector3::new(8.0 + 2.0 * k as f64, -22.0, 35.0),
    )
}

fn grid() -> Grid {
    let dir = Rotation3::from_euler_angles(-0.2, 0.15, 0.4).into_inner();
    Grid::centred([80, 80, 48], &dir, [3.0; 3], Point3::new(10.0, -25.0, 38.0)).expect("grid")
}

fn volume(k: u32) -> Volume {
    navigator(&grid(), &head(k))
}

/// The slice frame T_k · P_k would give with the true pose.
fn expected_frame(k: u32) -> SliceFrame {
    let plan = StackPlan::parallel(Orientation::Coronal, SLICES as usize, 3.0, 3.5).expect("plan");
    SliceFrame(
        prescribe(&head(k), &plan.slices[k as usize])
            .frame
            .to_matrix(),
    )
}

fn check_frame(got: &SliceFrame, k: u32) {
    let want = expected_frame(k);
    let angle = |a: Vector3<f64>, b: Vector3<f64>| a.angle(&b).to_degrees();
    for (name, g, w) in [
        ("read", got.read(), want.read()),
        ("phase", got.phase(), want.phase()),
        ("normal", got.normal(), want.normal()),
    ] {
        assert!(
            angle(g, w) < 4.0,
            "navigator {k}: {name} off by {:.2}°",
            angle(g, w)
        );
    }
    let off = (got.centre() - want.centre()).norm();
    assert!(off < 4.0, "navigator {k}: slice centre off by {off:.2} mm");
    let r = got.0.fixed_view::<3, 3>(0, 0).into_owned();
    assert!(
        (r.transpose() * r - Matrix3::identity()).norm() < 1e-6,
        "frame is a rotation"
    );
}

/// Every recording's messages. A session a bridge ended just before the
/// shutdown may still be closing its file on a blocking thread: wait
/// (bounded) until each file is a complete MCAP.
fn recordings(dir: &Path) -> Vec<Vec<(String, Vec<u8>)>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).expect("record dir") {
        let path = e.expect("entry").path();
        let start = std::time::Instant::now();
        let bytes = loop {
            let b = std::fs::read(&path).expect("read");
            let complete =
                mcap::MessageStream::new(&b).is_ok_and(|m| m.into_iter().all(|r| r.is_ok()));
            if complete || start.elapsed() > WAIT {
                break b;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        out.push(
            mcap::MessageStream::new(&bytes)
                .expect("mcap")
                .map(|m| {
                    let m = m.expect("message");
                    (m.channel.topic.clone(), m.data.to_vec())
                })
                .collect(),
        );
    }
    out
}

fn count(rec: &[(String, Vec<u8>)], topic: &str) -> usize {
    rec.iter().filter(|(t, _)| t == topic).count()
}

fn errors(rec: &[(String, Vec<u8>)]) -> Vec<v1::RecordedError> {
    rec.iter()
        .filter(|(t, _)| t == "/error")
        .map(|(_, d)| prost::Message::decode(&d[..]).expect("decodes"))
        .collect()
}

async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    tokio::task::spawn_blocking(f).await.expect("client thread")
}

/// Waits (bounded) until the server has counted a refused message.
async fn refused(s: &Running, protocol: &str, kind: &str, at_least: u64) {
    let c = s
        .state
        .observers
        .metrics
        .bridge_errors
        .with_label_values(&[protocol, kind]);
    tokio::time::timeout(WAIT, async {
        while c.get() < at_least {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .unwrap_or_else(|_| panic!("{protocol}:{kind} was never counted"));
}

/// Reads until the server closes the connection; returns what it sent.
async fn until_closed(sock: &mut TcpStream) -> Vec<u8> {
    let mut got = Vec::new();
    tokio::time::timeout(WAIT, sock.read_to_end(&mut got))
        .await
        .expect("server closes the connection")
        .ok();
    got
}

/// A served navigator under the default safety table: a session's first
/// estimate is held until the next navigator agrees (LOW_CONFIDENCE, its own
/// pose sent), every later one is OK.
fn assert_served(status: &str, reason: &str, first_of_session: bool) {
    if first_of_session {
        assert_eq!(
            (status, reason),
            (
                "LOW_CONFIDENCE",
                "the session's first estimate: sent flagged, unconfirmed until the next navigator agrees"
            )
        );
    } else {
        assert_eq!(status, "OK", "{reason}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn erti_images_give_prescriptions_by_ping() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), |_| {}).await;
    let (images, transforms) = s.erti_addrs.expect("erti enabled");
    blocking(move || {
        let opts = ErtiOptions {
            pre_header: true,
            mosaic: false,
        };
        let mut c =
            ErtiClient::connect(images, transforms, "1.2.826.7", opts, WAIT).expect("connect");
        assert_eq!(
            c.ping().expect("ping"),
            PingReply::None,
            "nothing before any image"
        );
        for k in 0..SLICES {
            // Alternate the layouts and the pre-header: all must mean the same volume.
            c.options = ErtiOptions {
                pre_header: k % 2 == 0,
                mosaic: k >= 2,
            };
            let frame = c
                .exchange(&volume(k), Duration::from_millis(20), WAIT)
                .expect("prescription");
            check_frame(&frame, k);
            assert_eq!(
                c.ping().expect("ping"),
                PingReply::None,
                "a matrix is handed out once"
            );
        }
    })
    .await;
    // Anything but "ping" is refused with the protocol's words.
    let mut sock = TcpStream::connect(transforms).await.expect("connect");
    sock.write_all(b"pong").await.expect("write");
    let mut reply = vec![0u8; 64];
    let n = sock.read(&mut reply).await.expect("reply");
    assert!(reply[..n].starts_with(b"unrecognized request 'pong'"));
    assert_eq!(reply[n - 1], 0);
    drop(sock);
    s.shutdown().await.expect("clean shutdown");
    let recs = recordings(dir.path());
    assert_eq!(recs.len(), 1, "one series, one session");
    let r = &recs[0];
    assert_eq!(count(r, "/navigator"), SLICES as usize);
    assert_eq!(count(r, "/prescription"), SLICES as usize);
    assert!(
        count(r, "/bridge") >= 2 * SLICES as usize,
        "pings are recorded"
    );
    assert_eq!(count(r, "/session_end"), 1);
    assert_eq!(errors(r).len(), 1, "the unrecognized request");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mrd_navigators_are_answered_in_text_and_close_ends_the_session() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), |_| {}).await;
    let addr = s.mrd_addr.expect("mrd enabled");
    blocking(move || {
        let mut c = MrdClient::connect(addr, WAIT).expect("connect");
        for k in 0..SLICES {
            let r = c.exchange(&volume(k)).expect("reply");
            assert_served(&r.status, &r.reason, k == 0);
            assert_eq!(r.index, Some(k));
            check_frame(&r.frame.expect("matrix"), k);
            let centre = r.fov_centre.expect("fov centre");
            assert!((centre.coords - head(k).translation).norm() < 4.0);
        }
        assert!(c.close().expect("close").is_empty());
    })
    .await;
    // The session ends with the connection (just after the server's CLOSE).
    tokio::time::timeout(WAIT, async {
        while !s.state.sessions.is_empty() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await
    .expect("the MRD session ends with its connection");
    s.shutdown().await.expect("clean shutdown");
    let recs = recordings(dir.path());
    assert_eq!(recs.len(), 1);
    let r = &recs[0];
    assert_eq!(count(r, "/navigator"), SLICES as usize);
    assert_eq!(count(r, "/prescription"), SLICES as usize);
    // CONFIG_FILE, HEADER, CLOSE.
    assert_eq!(count(r, "/bridge"), 3);
    let end: v1::SessionEnded =
        prost::Message::decode(&r.iter().find(|(t, _)| t == "/session_end").expect("end").1[..])
            .expect("decodes");
    assert_eq!(end.why, "MRD CLOSE");
}

fn erti_bytes(k: u32) -> Vec<u8> {
    let opts = ErtiOptions {
        pre_header: false,
        mosaic: false,
    };
    erti_client::encode_image(&volume(k), "1.2.826.9", 1, opts).expect("encode")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_erti_senders_are_cut_off_and_recorded_while_the_listener_serves() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), |c| c.erti.message_timeout_s = 0.3).await;
    let (images, transforms) = s.erti_addrs.expect("erti enabled");
    let good = erti_bytes(0);
    // A whole exchange first, so the errors have a series to be recorded in.
    let exchange = move |k: u32, mosaic: bool| {
        let opts = ErtiOptions {
            pre_header: true,
            mosaic,
        };
        let mut c =
            ErtiClient::connect(images, transforms, "1.2.826.9", opts, WAIT).expect("connect");
        let f = c
            .exchange(&volume(k), Duration::from_millis(20), WAIT)
            .expect("served");
        check_frame(&f, k);
    };
    blocking(move || exchange(0, false)).await;

    // Wrong magic.
    let mut sock = TcpStream::connect(images).await.expect("connect");
    let mut bad = good.clone();
    bad[..4].copy_from_slice(b"MRI!");
    sock.write_all(&bad).await.ok();
    until_closed(&mut sock).await;
    refused(&s, "erti", "frame", 1).await;
    // Absurd sizes: 2^31 × 2^31 × 2^31 voxels.
    let mut sock = TcpStream::connect(images).await.expect("connect");
    let mut absurd = good[..616].to_vec();
    for at in [464, 468, 472] {
        absurd[at..at + 4].copy_from_slice(&i32::MAX.to_le_bytes());
    }
    sock.write_all(&absurd).await.expect("write");
    until_closed(&mut sock).await;
    refused(&s, "erti", "frame", 2).await;
    // Truncated pixels: the sender hangs up mid-message.
    let mut sock = TcpStream::connect(images).await.expect("connect");
    sock.write_all(&good[..good.len() / 2])
        .await
        .expect("write");
    drop(sock);
    refused(&s, "erti", "truncated", 1).await;
    // Slow-loris: half a header, then silence.
    let mut sock = TcpStream::connect(images).await.expect("connect");
    sock.write_all(&good[..300]).await.expect("write");
    until_closed(&mut sock).await;
    refused(&s, "erti", "timeout", 1).await;

    // The listener still serves a whole exchange.
    blocking(move || exchange(1, true)).await;
    s.shutdown().await.expect("clean shutdown");
    let recs = recordings(dir.path());
    assert_eq!(recs.len(), 1);
    let codes: Vec<String> = errors(&recs[0]).into_iter().map(|e| e.code).collect();
    for want in ["erti:frame", "erti:truncated", "erti:timeout"] {
        assert!(
            codes.iter().any(|c| c == want),
            "{want} recorded in {codes:?}"
        );
    }
    assert_eq!(codes.iter().filter(|c| *c == "erti:frame").count(), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_mrd_streams_are_answered_recorded_and_closed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), |c| c.mrd.message_timeout_s = 0.3).await;
    let addr = s.mrd_addr.expect("mrd enabled");
    // An unknown message id: a TEXT naming it, then CLOSE.
    let mut sock = TcpStream::connect(addr).await.expect("connect");
    sock.write_all(&4242u16.to_le_bytes()).await.expect("write");
    let got = until_closed(&mut sock).await;
    let text = String::from_utf8_lossy(&got);
    assert!(text.contains("unknown MRD message id 4242"), "{text}");
    assert_eq!(&got[..2], &5u16.to_le_bytes(), "TEXT first");
    assert_eq!(&got[got.len() - 2..], &4u16.to_le_bytes(), "CLOSE last");
    refused(&s, "mrd", "frame", 1).await;
    // An image cut off mid-pixels.
    let image = e3pose_client_sim::bridge_client::mrd::encode_image(&volume(0), 0).expect("encode");
    let mut sock = TcpStream::connect(addr).await.expect("connect");
    sock.write_all(&image[..image.len() - 100])
        .await
        .expect("write");
    sock.shutdown().await.expect("half-close");
    until_closed(&mut sock).await;
    refused(&s, "mrd", "truncated", 1).await;
    // A slow sender.
    let mut sock = TcpStream::connect(addr).await.expect("connect");
    sock.write_all(&image[..100]).await.expect("write");
    until_closed(&mut sock).await;
    refused(&s, "mrd", "timeout", 1).await;
    // An absurd image: 65535³ voxels announced.
    let mut absurd = image[..2 + 198 + 8].to_vec();
    for a in 0..3 {
        absurd[2 + 16 + 2 * a..2 + 18 + 2 * a].copy_from_slice(&u16::MAX.to_le_bytes());
    }
    let mut sock = TcpStream::connect(addr).await.expect("connect");
    sock.write_all(&absurd).await.expect("write");
    let got = until_closed(&mut sock).await;
    assert!(String::from_utf8_lossy(&got).contains("exceed the limit"));
    refused(&s, "mrd", "frame", 2).await;
    // A whole image that is no navigator (zero read direction) is answered
    // and the stream goes on.
    let mut flat = image.clone();
    flat[2 + 48..2 + 60].fill(0);
    blocking(move || {
        use std::io::Write;
        let mut c = MrdClient::connect(addr, WAIT).expect("connect");
        let mut raw = std::net::TcpStream::connect(addr).expect("raw");
        raw.write_all(&flat).expect("write");
        drop(raw);
        let r = c.exchange(&volume(2)).expect("still served");
        // A new connection is a new session: its first estimate is held.
        assert_served(&r.status, &r.reason, true);
        c.close().expect("close");
    })
    .await;
    refused(&s, "mrd", "image", 1).await;
    s.shutdown().await.expect("clean shutdown");
    let all: Vec<String> = recordings(dir.path())
        .iter()
        .flat_map(|r| errors(r).into_iter().map(|e| e.code))
        .collect();
    for want in ["mrd:frame", "mrd:truncated", "mrd:timeout", "mrd:image"] {
        assert!(all.iter().any(|c| c == want), "{want} recorded in {all:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grpc_session_can_lend_its_plan_to_the_bridge() {
    use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), |c| c.erti.plan = PlanSource::Session).await;
    let (images, transforms) = s.erti_addrs.expect("erti enabled");
    // No session yet: the image is refused (and counted).
    let mut sock = TcpStream::connect(images).await.expect("connect");
    sock.write_all(&erti_bytes(0)).await.expect("write");
    drop(sock);
    refused(&s, "erti", "session", 1).await;
    let mut g = PoseFeedbackClient::connect(format!("http://{}", s.grpc_addr))
        .await
        .expect("grpc");
    let id = g
        .start_session(v1::StartSessionRequest {
            client_name: "planning console".into(),
            plan: Some(v1::StackPlan {
                kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
                    orientation: v1::SliceOrientation::Coronal as i32,
                    slices: SLICES,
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
    blocking(move || {
        let opts = ErtiOptions {
            pre_header: false,
            mosaic: false,
        };
        let mut c =
            ErtiClient::connect(images, transforms, "1.2.826.10", opts, WAIT).expect("connect");
        for k in 0..2 {
            let f = c
                .exchange(&volume(k), Duration::from_millis(20), WAIT)
                .expect("prescription");
            check_frame(&f, k);
        }
    })
    .await;
    let end = g
        .end_session(v1::EndSessionRequest {
            session_id: id,
            ..Default::default()
        })
        .await
        .expect("end")
        .into_inner();
    assert_eq!((end.navigators, end.prescriptions), (2, 2));
    s.shutdown().await.expect("clean shutdown");
}
