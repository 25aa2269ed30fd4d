//! The closed-loop simulated scan over each wire protocol (gRPC, ERTI, MRD)
//! against one real in-process server running the shipped default model:
//! every navigator gets exactly one reply, the session's MCAP holds every
//! exchange, and what each link reports is what the server computed (the
//! recorded prescription): exactly for gRPC and MRD (to rounding), and to the 9 decimals
//! of the ERTI wire for the pose the ERTI link derives as T = P̃·P⁻¹.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use e3pose_client_sim::bridge_link::{BridgePlan, ErtiLink, ErtiLinkOptions, MrdLink};
use e3pose_client_sim::link::{Closed, GrpcLink, LinkError, PoseLink};
use e3pose_client_sim::scan::{Pace, ScanConfig, ScanReport, run_scan, slice_line};
use e3pose_core::geometry::Orientation;
use e3pose_engine::model::Model;
use e3pose_kernels::BackendKind;
use e3pose_proto::convert::{plane_from_wire, pose_from_wire};
use e3pose_proto::v1;
use e3pose_server::config::{Config, PlanSource};
use e3pose_server::serve::{Running, start};

const SLICES: usize = 4;
const WAIT: Duration = Duration::from_secs(120);

/// Keeps a copy of every reply the link hands to the scan.
struct Tap<L> {
    inner: L,
    replies: Vec<v1::Prescription>,
}

impl<L: PoseLink> PoseLink for Tap<L> {
    async fn open(
        &mut self,
        request: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        self.inner.open(request).await
    }
    async fn exchange(&mut self, navigator: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        let p = self.inner.exchange(navigator).await?;
        self.replies.push(p.clone());
        Ok(p)
    }
    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        self.inner.take_stray()
    }
    fn carries_status(&self) -> bool {
        self.inner.carries_status()
    }
    async fn close(&mut self) -> Result<Closed, LinkError> {
        self.inner.close().await
    }
}

fn scan_config() -> ScanConfig {
    ScanConfig {
        slices: SLICES,
        seed: 3,
        orientation: Orientation::Coronal,
        pace: Pace::Fast,
        ..Default::default()
    }
}

async fn server(record_dir: &Path) -> Running {
    let mut cfg = Config::default();
    let any: SocketAddr = "127.0.0.1:0".parse().expect("addr");
    cfg.listen.grpc = any;
    cfg.listen.http = any;
    cfg.recording.enabled = true;
    cfg.recording.dir = record_dir.to_path_buf();
    cfg.workers.threads = 1;
    cfg.erti.enabled = true;
    cfg.erti.images = any;
    cfg.erti.transforms = any;
    cfg.erti.plan = PlanSource::Session;
    cfg.mrd.enabled = true;
    cfg.mrd.listen = any;
    cfg.mrd.plan = PlanSource::Config;
    // The MRD session's plan is the server's own: the scan's plan.
    let c = scan_config();
    cfg.mrd.stack.orientation = c.orientation.name().into();
    cfg.mrd.stack.slices = SLICES as u32;
    cfg.mrd.stack.thickness_mm = c.thickness_mm;
    cfg.mrd.stack.spacing_mm = c.spacing_mm;
    let model_dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/default");
    let model = Model::load(&model_dir, BackendKind::Cpu).expect("default model loads");
    start(&cfg, model).await.expect("server starts")
}

/// The session's recorded messages, once its file is a complete MCAP (a
/// session a bridge ended may still be closing its file).
fn recording(dir: &Path, session_id: &str) -> Vec<(String, Vec<u8>)> {
    let path = dir.join(format!("{session_id}.mcap"));
    let start = std::time::Instant::now();
    let bytes = loop {
        let b = std::fs::read(&path).unwrap_or_default();
        let complete = mcap::MessageStream::new(&b).is_ok_and(|m| m.into_iter().all(|r| r.is_ok()));
        if complete && !b.is_empty() || start.elapsed() > WAIT {
            break b;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    mcap::MessageStream::new(&bytes)
        .unwrap_or_else(|e| panic!("{} is no MCAP: {e}", path.display()))
        .map(|m| {
            let m = m.expect("message");
            (m.channel.topic.clone(), m.data.to_vec())
        })
        .collect()
}

fn topic<M: prost::Message + Default>(rec: &[(String, Vec<u8>)], name: &str) -> Vec<M> {
    rec.iter()
        .filter(|(t, _)| t == name)
        .map(|(_, d)| M::decode(&d[..]).expect("decodes"))
        .collect()
}

/// Largest difference between two replies' poses and planes (rotation
/// entries and mm alike); None if only one of them has a pose.
fn geometry_gap(a: &v1::Prescription, b: &v1::Prescription) -> Option<f64> {
    match (&a.pose, &b.pose) {
        (None, None) => return Some(0.0),
        (Some(_), None) | (None, Some(_)) => return None,
        _ => {}
    }
    let pa = pose_from_wire(a.pose.as_ref()?, "pose").expect("pose");
    let pb = pose_from_wire(b.pose.as_ref()?, "pose").expect("pose");
    let la = plane_from_wire(a.next_plane.as_ref()?, "plane").expect("plane");
    let lb = plane_from_wire(b.next_plane.as_ref()?, "plane").expect("plane");
    let r = (pa.rotation.matrix() - pb.rotation.matrix()).amax();
    let t = (pa.translation - pb.translation).amax();
    let pr = (la.frame.rotation.matrix() - lb.frame.rotation.matrix()).amax();
    let po = (la.origin() - lb.origin()).amax();
    Some(r.max(t).max(pr).max(po))
}

/// What every protocol must show: one reply per navigator, a recording
/// with every exchange, replies that are the recorded prescriptions.
fn check(
    name: &str,
    dir: &Path,
    report: &ScanReport,
    replies: &[v1::Prescription],
    tolerance: f64,
) -> Vec<(String, Vec<u8>)> {
    assert_eq!(report.slices.len(), SLICES, "{name}: slices");
    assert_eq!(replies.len(), SLICES, "{name}: one reply per navigator");
    assert_eq!(report.extra_replies, 0, "{name}: replies beyond one each");
    assert!(!report.session_id.is_empty(), "{name}: session id");
    let rec = recording(dir, &report.session_id);
    let navs: Vec<v1::Navigator> = topic(&rec, "/navigator");
    let recorded: Vec<v1::Prescription> = topic(&rec, "/prescription");
    assert_eq!(navs.len(), SLICES, "{name}: recorded navigators");
    assert_eq!(recorded.len(), SLICES, "{name}: recorded prescriptions");
    assert_eq!(
        topic::<v1::SessionEnded>(&rec, "/session_end").len(),
        1,
        "{name}: session end recorded"
    );
    for (k, (got, want)) in replies.iter().zip(&recorded).enumerate() {
        assert_eq!(want.index, k as u32, "{name}: recorded order");
        assert_eq!(got.index, want.index, "{name}: reply {k} index");
        let gap = geometry_gap(got, want)
            .unwrap_or_else(|| panic!("{name}: reply {k} and the recording disagree on a pose"));
        assert!(
            gap <= tolerance,
            "{name}: reply {k} is {gap:e} from the recorded prescription"
        );
    }
    rec
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_closed_loop_runs_over_grpc_erti_and_mrd() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path()).await;
    let grpc = s.grpc_addr.to_string();
    let (images, transforms) = s.erti_addrs.expect("erti enabled");
    let mrd = s.mrd_addr.expect("mrd enabled");
    let config = scan_config();

    // gRPC: the reference; replies carry the server's own numbers.
    let mut g = Tap {
        inner: GrpcLink::connect(&grpc, WAIT).await.expect("grpc"),
        replies: Vec::new(),
    };
    let report = run_scan(&mut g, &config, |r| eprintln!("{}", slice_line(r)))
        .await
        .expect("grpc scan");
    let rec = check("grpc", dir.path(), &report, &g.replies, 0.0);
    let recorded: Vec<v1::Prescription> = topic(&rec, "/prescription");
    for (r, p) in report.slices.iter().zip(&recorded) {
        assert_eq!(r.status, e3pose_client_sim::scan::status_name(p.status));
    }

    // ERTI: a planning session on gRPC, images and pings on the bridge.
    let mut e = Tap {
        inner: ErtiLink::connect(
            &images.to_string(),
            &transforms.to_string(),
            &grpc,
            ErtiLinkOptions {
                timeout: WAIT,
                ..Default::default()
            },
        )
        .await
        .expect("erti"),
        replies: Vec::new(),
    };
    let report = run_scan(&mut e, &config, |r| eprintln!("{}", slice_line(r)))
        .await
        .expect("erti scan");
    // 16 numbers at %0.9f: the derived pose is the server's to 1e-8 or so.
    let rec = check("erti", dir.path(), &report, &e.replies, 1e-6);
    let recorded: Vec<v1::Prescription> = topic(&rec, "/prescription");
    for (r, p) in report.slices.iter().zip(&recorded) {
        let want = if p.next_plane.is_some() {
            "PING_MATRIX"
        } else {
            "PING_NONE"
        };
        assert_eq!(r.status, want, "ERTI reports what the ping gave");
        assert!(r.server.is_none(), "ERTI carries no server timings");
    }
    let pings = topic::<v1::BridgeExchange>(&rec, "/bridge")
        .into_iter()
        .filter(|b| b.request == "ping")
        .count();
    assert!(pings > SLICES, "every ping is recorded ({pings})");

    // MRD: one connection, the server's configured plan (checked by the link).
    let mut m = Tap {
        inner: MrdLink::connect(&mrd.to_string(), BridgePlan::Config, WAIT)
            .await
            .expect("mrd"),
        replies: Vec::new(),
    };
    let report = run_scan(&mut m, &config, |r| eprintln!("{}", slice_line(r)))
        .await
        .expect("mrd scan");
    // JSON numbers round-trip exactly; the link re-orthonormalises the frame (1 ulp).
    let rec = check("mrd", dir.path(), &report, &m.replies, 1e-12);
    let recorded: Vec<v1::Prescription> = topic(&rec, "/prescription");
    for ((r, p), got) in report.slices.iter().zip(&recorded).zip(&m.replies) {
        assert_eq!(r.status, e3pose_client_sim::scan::status_name(p.status));
        assert_eq!(got.reason, p.reason);
        assert_eq!(
            got.next_fov_centre, p.next_fov_centre,
            "FOV centre over MRD"
        );
    }
    let control: Vec<String> = topic::<v1::BridgeExchange>(&rec, "/bridge")
        .into_iter()
        .map(|b| b.request)
        .collect();
    assert_eq!(control.len(), 3, "CONFIG_FILE, HEADER, CLOSE: {control:?}");
    assert_eq!(control[2], "CLOSE");

    // The same navigators as over gRPC, but with the geometry in MRD's
    // float32 header fields: the same statuses and, to float32 rounding, the
    // same prescriptions (the pipeline is deterministic). ERTI cannot be held
    // to this: its pixels are int16 and its FOV never moves.
    for (k, (mr, gr)) in m.replies.iter().zip(&g.replies).enumerate() {
        assert_eq!(mr.status, gr.status, "slice {k}: MRD and gRPC statuses");
        let gap = geometry_gap(mr, gr).expect("both have a pose or neither");
        assert!(gap < 1e-3, "slice {k}: MRD is {gap:e} from gRPC");
    }
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mrd_on_a_server_with_another_plan_is_refused_clearly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path()).await;
    let mrd = s.mrd_addr.expect("mrd enabled").to_string();
    // The server plans SLICES coronal slices; this scan plans more axial ones.
    let config = ScanConfig {
        orientation: Orientation::Axial,
        slices: SLICES + 2,
        ..scan_config()
    };
    let mut m = MrdLink::connect(&mrd, BridgePlan::Config, WAIT)
        .await
        .expect("mrd");
    let err = run_scan(&mut m, &config, |r| eprintln!("{}", slice_line(r)))
        .await
        .expect_err("another plan must not be scored");
    let text = err.to_string();
    assert!(
        text.contains("another stack plan") || text.contains("another number of slices"),
        "{text}"
    );
    s.shutdown().await.expect("clean shutdown");
}
