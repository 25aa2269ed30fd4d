//! The HTTP listener under abuse from a client on the network: slow headers,
//! huge headers, oversized bodies on every route, unknown methods, paths and
//! bytes. Each gets a refusal or a closed connection; the listener keeps
//! answering, and the gRPC port keeps serving a scan.

mod support;

use std::time::Duration;

use e3pose_proto::convert::navigator_from_volume;
use e3pose_proto::v1;
use e3pose_server::config::Config;
use e3pose_server::serve::{Running, start};
use support::{client_with_session, oracle_model, plain_navigator};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Every route the listener serves (`http.rs`, `dashboard/http.rs`).
const ROUTES: [&str; 10] = [
    "/healthz",
    "/readyz",
    "/metrics",
    "/dashboard",
    "/dashboard/dashboard.js",
    "/dashboard/dashboard.css",
    "/dashboard/favicon.svg",
    "/dashboard/api/sessions",
    "/dashboard/api/session/00000000-0000-4000-8000-000000000000",
    "/dashboard/events",
];

async fn server(dir: &std::path::Path) -> Running {
    server_with(dir, |_| {}).await
}

async fn server_with(dir: &std::path::Path, edit: impl FnOnce(&mut Config)) -> Running {
    let mut cfg = Config::default();
    cfg.listen.grpc = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.http = "127.0.0.1:0".parse().expect("addr");
    cfg.recording.dir = dir.to_path_buf();
    cfg.workers.threads = 1;
    edit(&mut cfg);
    cfg.validate().expect("valid config");
    start(&cfg, oracle_model()).await.expect("server starts")
}

/// [`support::closed_within`], with what was sent as text.
async fn closed_within(c: &mut TcpStream, limit: Duration) -> Result<String, String> {
    support::closed_within(c, limit)
        .await
        .map(|got| String::from_utf8_lossy(&got).into_owned())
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
    let volume = plain_navigator();
    let p = c
        .estimate(navigator_from_volume(&id, 0, 0.0, &volume))
        .await
        .expect("estimate")
        .into_inner();
    support::assert_served(&p, 0);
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
    let gets = ["/healthz", "/readyz", "/metrics", "/dashboard/api/sessions"];
    let cases = ROUTES.iter().map(|r| ("POST", *r, 405));
    for (method, route, want) in cases.chain(gets.iter().map(|r| ("GET", *r, 200))) {
        let mut request = format!(
            "{method} {route} HTTP/1.1\r\nHost: x\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            8 << 20
        )
        .into_bytes();
        request.extend(std::iter::repeat_n(0u8, 8 << 20));
        let reply = exchange(s.http_addr, &request).await;
        assert_eq!(
            status_of(&reply),
            Some(want),
            "{method} {route} with 8 MiB: {reply:?}"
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

/// A client that sends half a request and waits is disconnected once
/// `limits.http_header_timeout_s` has passed; connections beyond
/// `limits.http_max_connections` are closed on arrival and counted. While the
/// listener is full the gRPC port serves a scan, and once the slow clients
/// are cut off the listener answers again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_headers_are_cut_off_and_connections_beyond_the_cap_are_refused() {
    const CAP: usize = 16;
    let dir = tempfile::tempdir().expect("tmp");
    let s = server_with(dir.path(), |cfg| {
        cfg.limits.http_header_timeout_s = 1.0;
        cfg.limits.http_max_connections = CAP;
    })
    .await;
    let refused = || s.state.observers.metrics.http_refused.get();

    let mut slow = Vec::new();
    for _ in 0..CAP {
        let mut c = TcpStream::connect(s.http_addr).await.expect("connect");
        c.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            .await
            .expect("partial write");
        slow.push(c);
    }
    // Let the accept loop take all of them before the next knocks.
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert_eq!(refused(), 0, "the cap was not reached yet");
    let mut extra = TcpStream::connect(s.http_addr).await.expect("connect");
    let _ = extra
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await;
    // Closed, not held until a slot frees (then it would be served: the
    // reply would not be empty) and not served at once (no cap).
    let reply = closed_within(&mut extra, Duration::from_secs(5))
        .await
        .expect("a connection beyond the cap is closed at once");
    assert!(
        reply.is_empty(),
        "nothing is served beyond the cap: {reply:?}"
    );
    assert_eq!(refused(), 1);
    scan_still_served(&s).await;

    // Each slow client is cut off (hyper answers 408 or just closes).
    for (i, c) in slow.iter_mut().enumerate() {
        let reply = closed_within(c, Duration::from_secs(5))
            .await
            .unwrap_or_else(|e| panic!("slow client {i}: {e}"));
        assert!(
            reply.is_empty() || status_of(&reply) == Some(408),
            "slow client {i}: {reply:?}"
        );
    }
    still_healthy(&s, "the slow clients were cut off").await;
    assert_eq!(refused(), 1);

    // A kept-alive connection that goes quiet after a request is cut off too.
    let mut idle = TcpStream::connect(s.http_addr).await.expect("connect");
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .expect("write");
    let t = std::time::Instant::now();
    let reply = closed_within(&mut idle, Duration::from_secs(5))
        .await
        .unwrap_or_else(|e| panic!("an idle kept-alive connection: {e}"));
    assert_eq!(status_of(&reply), Some(200), "{reply:?}");
    assert!(
        t.elapsed() >= Duration::from_millis(900),
        "closed after {:?}, before the timeout",
        t.elapsed()
    );

    // The limit is on reading requests, not on answering them: a dashboard
    // stream open for several timeouts still gets the next exchange.
    let mut stream = TcpStream::connect(s.http_addr).await.expect("connect");
    stream
        .write_all(b"GET /dashboard/events HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .expect("write");
    tokio::time::sleep(Duration::from_millis(2500)).await;
    scan_still_served(&s).await;
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    while !String::from_utf8_lossy(&got).contains("event: exchange") {
        match tokio::time::timeout(Duration::from_secs(10), stream.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => got.extend_from_slice(&buf[..n]),
            other => panic!(
                "the stream ended or stalled ({other:?}) after {:?}",
                String::from_utf8_lossy(&got)
            ),
        }
    }

    tokio::time::timeout(Duration::from_secs(60), s.shutdown())
        .await
        .expect("shutdown")
        .expect("clean shutdown");
}

/// A dashboard client that opens the event stream and never reads it, while
/// a long scan floods it with events: the scan is answered in full, and the
/// listener keeps answering others.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dashboard_stream_that_is_never_read_holds_nothing_up() {
    let dir = tempfile::tempdir().expect("tmp");
    let s = server(dir.path()).await;
    // A small receive window, so that the stream backs up into the server:
    // 120 navigators make about 5 MB of events (measured once by reading them
    // all), beyond what this window and the server's send buffer hold.
    let socket = tokio::net::TcpSocket::new_v4().expect("socket");
    socket.set_recv_buffer_size(4096).expect("SO_RCVBUF");
    let mut deaf = socket.connect(s.http_addr).await.expect("connect");
    deaf.write_all(b"GET /dashboard/events HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .expect("write");
    let slices = 120u32;
    let (mut c, id) = client_with_session(&s, slices).await;
    let volume = plain_navigator();
    for k in 0..slices {
        let p = tokio::time::timeout(
            Duration::from_secs(30),
            c.estimate(navigator_from_volume(&id, k, 3.0 * f64::from(k), &volume)),
        )
        .await
        .unwrap_or_else(|_| panic!("navigator {k} not answered in 30 s"))
        .expect("estimate")
        .into_inner();
        assert_eq!(p.index, k);
        assert_ne!(p.status, v1::Status::Error as i32, "{k}: {}", p.reason);
    }
    still_healthy(&s, "120 navigators' events at a client that never reads").await;
    scan_still_served(&s).await;
    drop(deaf);
    tokio::time::timeout(Duration::from_secs(60), s.shutdown())
        .await
        .expect("shutdown")
        .expect("clean shutdown");
}
