//! The live dashboard against the real server: its page and headers, one
//! well-formed SSE event per exchange (and the drawn slices), the JSON API,
//! and no dashboard work at all while nobody watches.

mod support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use e3pose_core::geometry::{Orientation, StackPlan};
use e3pose_core::nalgebra::{Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose};
use e3pose_engine::model::Model;
use e3pose_engine::safety::SafetyLimits;
use e3pose_proto::convert::navigator_from_volume;
use e3pose_server::config::Config;
use e3pose_server::dashboard::{Dashboard, DashboardStats};
use e3pose_server::metrics::Metrics;
use e3pose_server::observers::Observers;
use e3pose_server::serve::{Running, start};
use e3pose_server::session::Session;
use e3pose_server::worker::{Job, WorkerPool, WorkerSettings};
use serde_json::Value;
use support::navigator;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

fn oracle() -> Model {
    support::oracle_model()
}

async fn server() -> Running {
    let mut cfg = Config::default();
    cfg.listen.grpc = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.http = "127.0.0.1:0".parse().expect("addr");
    cfg.recording.enabled = false;
    cfg.workers.threads = 1;
    start(&cfg, oracle()).await.expect("server starts")
}

fn grid() -> Grid {
    let dir = Rotation3::from_euler_angles(0.1, 0.2, -0.3).into_inner();
    Grid::centred([80, 80, 48], &dir, [3.0; 3], Point3::new(12.0, -30.0, 40.0)).expect("grid")
}

fn head(k: u32) -> Pose {
    Pose::new(
        Rotation3::from_euler_angles(0.3 + 0.1 * k as f64, -0.2, 1.0),
        Vector3::new(10.0, -25.0, 40.0),
    )
}

/// A minimal HTTP/1.1 GET: status line, headers (lower-cased names), and
/// a reader for the (possibly chunked) body.
struct Http {
    stream: TcpStream,
    buf: Vec<u8>,
    chunked: bool,
    status: u16,
    headers: Vec<(String, String)>,
}

impl Http {
    async fn get(addr: std::net::SocketAddr, path: &str) -> Http {
        let mut stream = TcpStream::connect(addr).await.expect("connect");
        let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: */*\r\n\r\n");
        stream.write_all(req.as_bytes()).await.expect("request");
        let mut h = Http {
            stream,
            buf: Vec::new(),
            chunked: false,
            status: 0,
            headers: Vec::new(),
        };
        let end = loop {
            if let Some(i) = find(&h.buf, b"\r\n\r\n") {
                break i;
            }
            h.fill().await;
        };
        let head = String::from_utf8(h.buf[..end].to_vec()).expect("ascii head");
        h.buf.drain(..end + 4);
        let mut lines = head.split("\r\n");
        h.status = lines
            .next()
            .and_then(|l| l.split(' ').nth(1))
            .and_then(|s| s.parse().ok())
            .expect("status line");
        for l in lines {
            let (k, v) = l.split_once(':').expect("header line");
            h.headers
                .push((k.trim().to_lowercase(), v.trim().to_string()));
        }
        h.chunked = h.header("transfer-encoding") == Some("chunked");
        h
    }

    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }

    async fn fill(&mut self) {
        let mut chunk = [0u8; 16384];
        let n = tokio::time::timeout(Duration::from_secs(60), self.stream.read(&mut chunk))
            .await
            .expect("the server answers within a minute")
            .expect("read");
        assert!(n > 0, "connection closed early");
        self.buf.extend_from_slice(&chunk[..n]);
    }

    /// The whole body of a non-streaming response.
    async fn body(mut self) -> String {
        if let Some(len) = self.header("content-length") {
            let len: usize = len.parse().expect("length");
            while self.buf.len() < len {
                self.fill().await;
            }
            return String::from_utf8(self.buf[..len].to_vec()).expect("utf-8");
        }
        let mut out = Vec::new();
        while let Some(c) = self.chunk().await {
            out.extend(c);
        }
        String::from_utf8(out).expect("utf-8")
    }

    /// The next chunk of a chunked body; `None` at its end.
    async fn chunk(&mut self) -> Option<Vec<u8>> {
        assert!(self.chunked, "not a chunked body");
        let line = loop {
            if let Some(i) = find(&self.buf, b"\r\n") {
                break i;
            }
            self.fill().await;
        };
        let size = usize::from_str_radix(
            std::str::from_utf8(&self.buf[..line])
                .expect("ascii")
                .trim(),
            16,
        )
        .expect("chunk size");
        self.buf.drain(..line + 2);
        while self.buf.len() < size + 2 {
            self.fill().await;
        }
        let data = self.buf[..size].to_vec();
        self.buf.drain(..size + 2);
        (size > 0).then_some(data)
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Server-sent events, parsed strictly: every block is one `event:` line
/// and one `data:` line of JSON (or a keep-alive comment).
struct Sse {
    http: Http,
    text: String,
    /// "coverage" events seen by [`Sse::next_in_order`], which skips them:
    /// they come from the coverage thread, in no fixed order with the rest.
    coverage: Vec<Value>,
}

impl Sse {
    async fn next(&mut self) -> (String, Value) {
        loop {
            if let Some(i) = self.text.find("\n\n") {
                let block: String = self.text.drain(..i + 2).collect();
                let lines: Vec<&str> = block.trim_end().lines().collect();
                if lines.iter().all(|l| l.starts_with(':')) {
                    continue;
                }
                assert_eq!(
                    lines.len(),
                    2,
                    "one event line and one data line: {block:?}"
                );
                let kind = lines[0].strip_prefix("event: ").expect("event line");
                let data = lines[1].strip_prefix("data: ").expect("data line");
                let json = serde_json::from_str(data).expect("data is JSON");
                return (kind.to_string(), json);
            }
            let c = self.http.chunk().await.expect("the stream stays open");
            self.text.push_str(std::str::from_utf8(&c).expect("utf-8"));
        }
    }

    async fn next_in_order(&mut self) -> (String, Value) {
        loop {
            let (k, v) = self.next().await;
            if k == "coverage" {
                self.coverage.push(v);
            } else {
                return (k, v);
            }
        }
    }

    async fn next_of(&mut self, kind: &str) -> Value {
        loop {
            let (k, v) = self.next().await;
            if k == kind {
                return v;
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_page_is_self_contained_and_guarded_by_headers() {
    let s = server().await;
    let page = Http::get(s.http_addr, "/dashboard").await;
    assert_eq!(page.status, 200);
    assert!(
        page.header("content-type")
            .expect("type")
            .starts_with("text/html")
    );
    let csp = page
        .header("content-security-policy")
        .expect("CSP")
        .to_string();
    assert!(
        csp.contains("default-src 'none'") && csp.contains("script-src 'self'"),
        "{csp}"
    );
    assert!(page.header("cache-control").is_some());
    let html = page.body().await;
    assert!(html.contains("/dashboard/dashboard.js") && html.contains("slice-index"));
    // Nothing is loaded from elsewhere.
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "{html}"
    );
    for (path, ty) in [
        ("/dashboard/dashboard.js", "text/javascript"),
        ("/dashboard/dashboard.css", "text/css"),
    ] {
        let r = Http::get(s.http_addr, path).await;
        assert_eq!(r.status, 200, "{path}");
        assert!(r.header("content-type").expect("type").starts_with(ty));
        assert!(r.header("content-security-policy").is_some());
        let body = r.body().await;
        assert!(
            !body.contains("https://") && !body.contains("http://"),
            "{path} fetches from elsewhere"
        );
    }
    let api = Http::get(s.http_addr, "/dashboard/api/sessions").await;
    assert_eq!(api.status, 200);
    assert_eq!(api.header("cache-control"), Some("no-store"));
    let v: Value = serde_json::from_str(&api.body().await).expect("json");
    assert_eq!(v["model_id"], "oracle-test");
    assert_eq!(v["sessions"].as_array().map(Vec::len), Some(0));
    let missing = Http::get(s.http_addr, "/dashboard/api/session/nope").await;
    assert_eq!(missing.status, 404);
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_exchange_is_one_event_and_its_slices_follow() {
    const N: u32 = 3;
    let s = server().await;
    let http = Http::get(s.http_addr, "/dashboard/events").await;
    assert_eq!(http.status, 200);
    assert!(
        http.header("content-type")
            .expect("type")
            .starts_with("text/event-stream")
    );
    let mut sse = Sse {
        http,
        text: String::new(),
        coverage: Vec::new(),
    };
    let hello = sse.next_of("hello").await;
    assert_eq!(hello["budget_ms"], 1000.0);

    let (mut c, id) = support::client_with_session(&s, N).await;
    for k in 0..N {
        let nav = navigator_from_volume(&id, k, 3.0 * k as f64, &navigator(&grid(), &head(k)));
        let reply = c.estimate(nav).await.expect("estimate").into_inner();
        support::assert_served(&reply, k);
        // Exactly one exchange event for this navigator, with its numbers.
        let (kind, ev) = sse.next_in_order().await;
        assert_eq!(kind, "exchange", "{ev}");
        assert_eq!(ev["session"], id.as_str());
        let p = &ev["point"];
        assert_eq!(p["index"], k);
        // The held first estimate, then OK.
        let status = if k == 0 { "LOW_CONFIDENCE" } else { "OK" };
        assert_eq!(p["status"], status);
        assert_eq!(ev["counts"]["LOW_CONFIDENCE"], 1);
        assert_eq!(ev["counts"]["OK"], k);
        let total = reply.timings.as_ref().expect("timings").total_ms;
        assert_eq!(p["timings_ms"]["total"].as_f64(), Some(total));
        let from_first = p["rotation_deg"]["from_first"].as_f64().expect("angle");
        // head(k) turns 0.1 rad per navigator about one axis; the oracle finds it.
        assert!(
            (from_first - (0.1 * k as f64).to_degrees()).abs() < 8.0,
            "{from_first}"
        );
        // Then its drawing: three views of the declared size, mask outline drawn.
        let (kind, sl) = sse.next_in_order().await;
        assert_eq!(kind, "slices", "{sl}");
        assert_eq!(
            (sl["session"].as_str(), sl["index"].as_u64()),
            (Some(id.as_str()), Some(k as u64))
        );
        assert_eq!(sl["centred_on"], "brain centre");
        let views = sl["views"].as_array().expect("views");
        let names: Vec<&str> = views.iter().filter_map(|v| v["name"].as_str()).collect();
        assert_eq!(names, ["axial", "coronal", "sagittal"]);
        for v in views {
            use base64::Engine;
            let decode = |f: &str| {
                base64::engine::general_purpose::STANDARD
                    .decode(v[f].as_str().expect("base64"))
                    .expect("valid base64")
            };
            let (w, h) = (
                v["width"].as_u64().expect("w"),
                v["height"].as_u64().expect("h"),
            );
            let (gray, outline) = (decode("gray"), decode("outline"));
            assert_eq!(gray.len() as u64, w * h);
            assert_eq!(outline.len() as u64, w * h);
            assert!(
                gray.iter().any(|&g| g > 100),
                "{}: the head is visible",
                v["name"]
            );
            assert!(
                outline.contains(&1),
                "{}: the mask outline is drawn",
                v["name"]
            );
            assert_eq!(v["axes_px"].as_array().map(Vec::len), Some(3));
        }
    }
    // One coverage event per navigator from the first trusted brain on (the
    // held first estimate brings none), in order, the last one kept for
    // browsers that connect later.
    while sse.coverage.len() < N as usize - 1 {
        let (kind, ev) = sse.next().await;
        if kind == "coverage" {
            sse.coverage.push(ev);
        }
    }
    let indices: Vec<u64> = sse
        .coverage
        .iter()
        .filter_map(|c| c["index"].as_u64())
        .collect();
    assert_eq!(indices, (1..N as u64).collect::<Vec<_>>());
    let last = &sse.coverage[N as usize - 2];
    assert_eq!(last["slices_acquired"], N);
    let view = &last["view"];
    let cells = view["uncovered"].as_array().expect("cells").len() as u64;
    assert_eq!(
        Some(cells),
        view["rows"]
            .as_u64()
            .zip(view["cols"].as_u64())
            .map(|(r, c)| r * c)
    );
    let sessions = Http::get(s.http_addr, "/dashboard/api/sessions").await;
    let v: Value = serde_json::from_str(&sessions.body().await).expect("json");
    let listed = &v["sessions"][0];
    assert_eq!(listed["id"], id.as_str());
    assert_eq!(
        (listed["exchanges"].as_u64(), listed["last_index"].as_u64()),
        (Some(N as u64), Some(N as u64 - 1))
    );
    assert_eq!(listed["open"], true);
    let one = Http::get(s.http_addr, &format!("/dashboard/api/session/{id}")).await;
    let v: Value = serde_json::from_str(&one.body().await).expect("json");
    let idx: Vec<u64> = v["trace"]["points"]
        .as_array()
        .expect("points")
        .iter()
        .filter_map(|p| p["index"].as_u64())
        .collect();
    assert_eq!(idx, [0, 1, 2]);
    assert_eq!(v["slices"]["index"], N - 1);
    assert_eq!(v["coverage"]["index"], N - 1);
    assert_eq!(
        s.state.observers.dashboard.stats(),
        DashboardStats {
            slices_built: N as u64,
            // An exchange and a slices event per navigator, a coverage
            // event for all but the first.
            events_sent: 3 * N as u64 - 1,
            slices_dropped: 0
        }
    );
    // An open dashboard does not hold up the shutdown: its stream ends.
    tokio::time::timeout(Duration::from_secs(60), s.shutdown())
        .await
        .expect("shutdown with a dashboard connected")
        .expect("clean shutdown");
    while sse.http.chunk().await.is_some() {}
}

fn wait_until(mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(60), "timed out");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn nobody_watching_means_no_dashboard_work() {
    let dashboard = Dashboard::default();
    let settings = WorkerSettings {
        threads: 1,
        queue_capacity: 4,
        reply_budget: None,
        max_voxels: 1 << 24,
        limits: SafetyLimits::default(),
    };
    let mut pool = WorkerPool::start(
        oracle(),
        settings,
        Observers::new(Metrics::new(), dashboard.clone()).expect("coverage thread"),
    )
    .expect("pool");
    let plan = StackPlan::parallel(Orientation::Axial, 4, 3.0, 3.0).expect("plan");
    let session = Arc::new(Session::new(
        "quiet".into(),
        plan,
        "oracle".into(),
        None,
        None,
    ));
    let run = |k: u32| {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let nav = navigator_from_volume("quiet", k, 0.0, &navigator(&grid(), &head(k)));
        pool.submit(Job {
            session: session.clone(),
            navigator: nav,
            enqueued: Instant::now(),
            reply: tx,
        })
        .expect("queued");
        let reply = rx.blocking_recv().expect("reply").expect("prescription");
        // Estimated: the first held (its own pose, flagged), the second OK.
        let expected = if k == 0 {
            e3pose_engine::prescription::ReplyStatus::LowConfidence
        } else {
            e3pose_engine::prescription::ReplyStatus::Ok
        };
        assert_eq!(reply.status, expected, "{}", reply.reason);
    };
    run(0);
    run(1);
    // The numbers are kept (a browser that connects later sees the trace);
    // nothing was drawn, serialised or sent.
    assert_eq!(dashboard.sessions()[0].exchanges, 2);
    assert_eq!(
        dashboard.stats(),
        DashboardStats {
            slices_built: 0,
            events_sent: 0,
            slices_dropped: 0
        }
    );
    // A subscriber turns the drawing on.
    let mut rx = dashboard.subscribe();
    run(2);
    // Navigator 1's aftermath runs after its reply, so it can still be
    // running when the subscriber arrives: its slices are then drawn and
    // sent too (a browser that connects just after a reply sees it). Those
    // are told apart by their index and counted; navigator 2 must give one
    // exchange event and one slices event.
    let index = |e: &e3pose_server::dashboard::Event| -> u64 {
        let v: serde_json::Value = serde_json::from_str(&e.json).expect("event JSON");
        v["index"].as_u64().expect("slices index")
    };
    let (mut exchanges, mut slices, mut late) = (0, 0, 0);
    while exchanges < 1 || slices < 1 {
        let e = rx.blocking_recv().expect("an event");
        match e.kind {
            "exchange" => exchanges += 1,
            "slices" if index(&e) == 2 => slices += 1,
            "slices" if index(&e) == 1 => late += 1,
            // The coverage observer's own events, when it sends any.
            "coverage" => {}
            other => panic!("unexpected {other} event: {}", e.json),
        }
    }
    assert_eq!((exchanges, slices), (1, 1));
    assert!(late <= 1, "navigator 1's slices sent {late} times");
    wait_until(|| dashboard.stats().slices_built == 1 + late);
    // And its leaving turns it off again.
    drop(rx);
    run(3);
    assert_eq!(dashboard.stats().slices_built, 1 + late);
    assert_eq!(dashboard.stats().events_sent, 2 + late);
    pool.shutdown();
}
