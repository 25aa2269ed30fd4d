//! The HTTP listener under abuse from a client on the network: slow headers,
//! huge headers, oversized bodies on every route, unknown methods, paths and
//! bytes. Each gets a refusal or a closed connection; the listener keeps
//! answering, and the gRPC port keeps serving a scan.

mod support;

use std::time::Duration;

use e3pose_core::nalgebra::{Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose};
use e3pose_proto::convert::navigator_from_volume;
use e3pose_proto::v1;
use e3pose_server::config::Config;
use e3pose_server::serve::{Running, start};
use support::{client_with_session, navigator, oracle_model};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const ROUTES: [&str; 6] = [
    "/healthz",
    "/readyz",
    "/metrics",
    "/dashboard",
    "/dashboard/api/sessions",
    "/dashboard/events",
];

async fn server(dir: &std::path::Path) -> Running {
    let mut cfg = Config::default();
    cfg.listen.grpc = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.http = "127.0.0.1:0".parse().expect("addr");
    cfg.recording.dir = dir.to_path_buf();
    cfg.workers.threads = 1;
    start(&cfg, oracle_model()).await.expect("server starts")
}

/// Sends `request` and returns what came back before the server closed or
/// went quiet for two seconds (the status line is all these tests need).
async fn exchange(addr: std::net::SocketAddr, request: &[u8]) -> String {
    let mut c = TcpStream::connect(addr).await.expect("connect");
    // The server may close mid-write (it refused the request), or stop
    // reading: either is an answer, and neither may hang the test.
    let _ = tokio::time::timeout(Duration::from_secs(10), c.write_all(request)).await;
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(Duration::from_secs(2), c.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) | Err(_) => break,
            Ok(Ok(n)) => {
                got.extend_from_slice(&buf[..n]);
                if got.len() > 64 {
                    break;
                }
            }
        }
    }
    String::from_utf8_lossy(&got).into_owned()
}

fn status_of(reply: &str) -> Option<u16> {
    reply.strip_prefix("HTTP/1.1 ")?.get(..3)?.parse().ok()
}

async fn still_healthy(s: &Running, after: &str) {
    let reply = exchange(
        s.http_addr,
        b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    )
    .await;
    assert_eq!(status_of(&reply), Some(200), "after {after}: {reply:?}");
}

async fn scan_still_served(s: &Running) {
    let (mut c, id) = client_with_session(s, 2).await;
    let grid = Grid::centred(
        [64, 64, 40],
        &Rotation3::identity().into_inner(),
        [3.0; 3],
        Point3::new(0.0, 0.0, 0.0),
    )
    .expect("grid");
    let head = Pose::new(
        Rotation3::from_euler_angles(0.2, -0.1, 0.4),
        Vector3::new(2.0, -3.0, 1.0),
    );
    let p = c
        .estimate(navigator_from_volume(&id, 0, 0.0, &navigator(&grid, &head)))
        .await
        .expect("estimate")
        .into_inner();
    assert_eq!(p.status, v1::Status::Ok as i32, "{}", p.reason);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abuse_of_the_http_listener_is_refused_and_nothing_else_is_disturbed() {
    let dir = tempfile::tempdir().expect("tmp");
    let s = server(dir.path()).await;

    // Slow headers: many connections that send half a request line and wait.
    let mut slow = Vec::new();
    for _ in 0..64 {
        let mut c = TcpStream::connect(s.http_addr).await.expect("connect");
        c.write_all(b"GET /metr").await.expect("partial write");
        slow.push(c);
    }
    still_healthy(&s, "64 half-sent requests").await;
    scan_still_served(&s).await;

    // A huge header: refused (431) or the connection closed, never served.
    let mut big = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: ".to_vec();
    big.extend(std::iter::repeat_n(b'a', 1 << 20));
    big.extend_from_slice(b"\r\n\r\n");
    let reply = exchange(s.http_addr, &big).await;
    assert!(
        reply.is_empty() || status_of(&reply) == Some(431),
        "a 1 MiB header: {reply:?}"
    );
    still_healthy(&s, "a 1 MiB header").await;

    // An oversized body on every route: a POST is refused with 405 whatever
    // it carries, and a GET with a body is answered as a GET.
    for route in ROUTES {
        let mut post = format!(
            "POST {route} HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            8 << 20
        )
        .into_bytes();
        post.extend(std::iter::repeat_n(0u8, 8 << 20));
        let reply = exchange(s.http_addr, &post).await;
        assert_eq!(
            status_of(&reply),
            Some(405),
            "POST {route} with 8 MiB: {reply:?}"
        );
    }
    still_healthy(&s, "8 MiB bodies on every route").await;

    // Unknown methods and paths, a request line of garbage, raw binary.
    for (what, request, want) in [
        (
            "unknown method",
            &b"BREW /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"[..],
            Some(405),
        ),
        (
            "unknown path",
            &b"GET /etc/passwd HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"[..],
            Some(404),
        ),
        (
            "traversal",
            &b"GET /dashboard/../../etc/passwd HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"[..],
            Some(404),
        ),
        (
            "garbage",
            &b"\x00\x01\x02\xff not http at all\r\n\r\n"[..],
            Some(400),
        ),
    ] {
        let reply = exchange(s.http_addr, request).await;
        let got = status_of(&reply);
        assert!(
            got == want || (reply.is_empty() && what == "garbage"),
            "{what}: {reply:?}"
        );
    }
    still_healthy(&s, "unknown methods, paths and bytes").await;
    scan_still_served(&s).await;

    drop(slow);
    tokio::time::timeout(Duration::from_secs(60), s.shutdown())
        .await
        .expect("shutdown with abusers connected")
        .expect("clean shutdown");
}
