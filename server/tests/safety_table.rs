//! The safety table (`e3pose_engine::safety`, docs/server.md, "Safety rules") row by
//! row, over the real tonic stack: for each row the status, the reason, and
//! which pose the reply carries. The estimates come from the test oracle,
//! which reads the pose off the synthetic head each navigator shows; a
//! script makes chosen navigators implausible, failed, or held in the
//! worker (for superseded, overloaded and deadline replies).

mod support;

use std::sync::Arc;
use std::time::{Duration, Instant};

use e3pose_core::Pose;
use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Rotation3, Vector3};
use e3pose_proto::convert::{navigator_from_volume, pose_from_wire};
use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
use e3pose_server::config::Config;
use e3pose_server::serve::Running;
use support::{
    Act, Script, config, navigator, norm_calibration, oblique_grid, scripted_server,
    under_turned_affine,
};
use tonic::transport::Channel;

const OK: i32 = v1::Status::Ok as i32;
const LOW: i32 = v1::Status::LowConfidence as i32;
const FALLBACK: i32 = v1::Status::Fallback as i32;
const ERROR: i32 = v1::Status::Error as i32;

const SLICES: u32 = 8;
const UNCONFIRMED: &str =
    "unconfirmed: keeping the last confirmed pose until the next navigator agrees";

/// A server on one worker whose backend follows `script`; `budget_ms` is
/// the reply budget (0 never sheds) and `queue` the queue's capacity.
async fn server(
    record_dir: &std::path::Path,
    script: &Arc<Script>,
    budget_ms: u64,
    queue: usize,
) -> Running {
    scripted_server(record_dir, script, rows_config(budget_ms, queue), config()).await
}

/// The configuration the rows are tested under. The rows after the first
/// start from a confirmed navigator 0: the session's first estimate is taken
/// at once here. The default holds it until the next navigator agrees;
/// `default_session` tests that, and the flip and turned-affine cases, under
/// the shipped configuration.
fn rows_config(budget_ms: u64, queue: usize) -> Config {
    let mut cfg = Config::default();
    cfg.workers.reply_budget_ms = budget_ms;
    cfg.workers.queue_capacity = queue;
    cfg.safety.confirm_first_estimate = false;
    cfg
}

/// A server, a client and a session open on it (the folder must outlive the server).
type OpenSession = (
    tempfile::TempDir,
    Running,
    PoseFeedbackClient<Channel>,
    String,
);

/// A server under `cfg` whose backend is the honest oracle, a client and a
/// session open on it.
async fn session_under(cfg: Config) -> OpenSession {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    let s = scripted_server(dir.path(), &script, cfg, config()).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    (dir, s, c, id)
}

/// A session on a server under the rows' configuration that never sheds.
async fn plain_session() -> OpenSession {
    session_under(rows_config(0, 32)).await
}

/// A session on a server with the shipped safety configuration (it never sheds).
async fn default_session() -> OpenSession {
    let mut cfg = Config::default();
    cfg.workers.reply_budget_ms = 0;
    session_under(cfg).await
}

/// A server whose model carries [`norm_calibration`], with the agreement
/// check off, so only the confidence can call an estimate a miss.
async fn calibrated(record_dir: &std::path::Path, script: &Arc<Script>) -> Running {
    calibrated_with(record_dir, script, false).await
}

async fn calibrated_with(
    record_dir: &std::path::Path,
    script: &Arc<Script>,
    confirm_first_estimate: bool,
) -> Running {
    let mut cfg = Config::default();
    cfg.safety.confirm_first_estimate = confirm_first_estimate;
    cfg.workers.reply_budget_ms = 0;
    cfg.safety.min_axis_agreement = 0.0;
    let mut preprocess = config();
    preprocess.calibration = Some(norm_calibration());
    scripted_server(record_dir, script, cfg, preprocess).await
}

/// A server that never sheds.
async fn plain(record_dir: &std::path::Path, script: &Arc<Script>) -> Running {
    server(record_dir, script, 0, 32).await
}

async fn client(s: &Running) -> PoseFeedbackClient<Channel> {
    PoseFeedbackClient::connect(format!("http://{}", s.grpc_addr))
        .await
        .expect("connect")
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

async fn open(c: &mut PoseFeedbackClient<Channel>) -> String {
    c.start_session(v1::StartSessionRequest {
        client_name: "safety-table".into(),
        plan: Some(v1::StackPlan {
            kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
                orientation: v1::SliceOrientation::Axial as i32,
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
    .session_id
}

/// The head at navigator `k`: a slow drift (about 3° and 1 mm per navigator).
fn head(k: u32) -> Pose {
    let a = (3.0 * k as f64).to_radians();
    Pose::new(
        Rotation3::from_euler_angles(0.3 + a, -0.2, 1.0 - a / 2.0),
        Vector3::new(10.0 + k as f64, -25.0, 40.0),
    )
}

/// `pose` turned by `deg` about its own axis `axis` (e_x: a nod; e_z, 180°:
/// a front/back flip).
fn turned(pose: &Pose, axis: Vector3<f64>, deg: f64) -> Pose {
    let r = Rotation3::from_axis_angle(
        &e3pose_core::nalgebra::Unit::new_normalize(axis),
        deg.to_radians(),
    );
    Pose::new(pose.rotation * r, pose.translation)
}

fn nav(session: &str, k: u32, head: &Pose) -> v1::Navigator {
    navigator_from_volume(
        session,
        k,
        3.0 * k as f64,
        &navigator(&oblique_grid(), head),
    )
}

async fn estimate(
    c: &mut PoseFeedbackClient<Channel>,
    session: &str,
    k: u32,
    head: &Pose,
) -> v1::Prescription {
    let p = c
        .estimate(nav(session, k, head))
        .await
        .expect("answered")
        .into_inner();
    assert_eq!(p.index, k);
    p
}

fn sent(p: &v1::Prescription) -> Pose {
    pose_from_wire(p.pose.as_ref().expect("a pose"), "pose").expect("rigid pose")
}

/// The reply's pose is the oracle's reading of `head` (its plane and FOV
/// centre follow from it; `grpc_loopback` checks T·P itself).
fn assert_reads(p: &v1::Prescription, head: &Pose) {
    let got = sent(p);
    let err = rotation_error(&got.rotation, &head.rotation).to_degrees();
    assert!(err < 4.0, "navigator {}: {err:.1}° off the head", p.index);
    assert!((got.translation - head.translation).norm() < 6.0);
    assert!(p.next_plane.is_some() && p.next_fov_centre.is_some());
}

/// The reply carries exactly the pose of `earlier` (an earlier reply), with
/// the plane for its own slice.
fn assert_keeps(p: &v1::Prescription, earlier: &v1::Prescription) {
    assert_eq!(
        p.pose, earlier.pose,
        "navigator {} should keep the pose sent for navigator {}",
        p.index, earlier.index
    );
    assert!(p.next_plane.is_some() && p.next_fov_centre.is_some());
}

fn confirmed(s: &Running, session: &str) -> Option<u32> {
    let session = s.state.sessions.get(session).expect("open session");
    session.reference().confirmed.map(|c| c.index)
}

fn pending(s: &Running, session: &str) -> Option<u32> {
    let session = s.state.sessions.get(session).expect("open session");
    session.reference().pending.map(|c| c.index)
}

async fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "timed out waiting: {what}"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_check_passing_is_ok_and_follows_the_new_pose() {
    let (_dir, s, mut c, id) = plain_session().await;
    for k in 0..3 {
        let p = estimate(&mut c, &id, k, &head(k)).await;
        assert_eq!((p.status, p.reason.as_str()), (OK, ""));
        assert_reads(&p, &head(k));
        assert_eq!(confirmed(&s, &id), Some(k));
    }
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_jump_is_held_back_until_the_next_navigator_confirms_it() {
    let (_dir, s, mut c, id) = plain_session().await;
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    let r1 = estimate(&mut c, &id, 1, &head(1)).await;
    assert_eq!((r0.status, r1.status), (OK, OK));
    // The head nods by 90°: beyond the 60° limit, otherwise plausible.
    let nodded = |k| turned(&head(k), Vector3::x(), 90.0);
    let r2 = estimate(&mut c, &id, 2, &nodded(2)).await;
    assert_eq!(r2.status, LOW, "{}", r2.reason);
    assert!(r2.reason.starts_with("rotation jump "), "{}", r2.reason);
    assert!(
        r2.reason.ends_with(&format!(
            "from the last confirmed pose (navigator 1); {UNCONFIRMED}"
        )),
        "{}",
        r2.reason
    );
    assert_keeps(&r2, &r1);
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (Some(1), Some(2)));
    // The next navigator shows the same nodded head: the jump is confirmed,
    // and the confirming estimate is sent and becomes the reference.
    let r3 = estimate(&mut c, &id, 3, &nodded(3)).await;
    assert_eq!(r3.status, OK, "{}", r3.reason);
    assert!(
        r3.reason
            .starts_with("confirms the jump at navigator 2 (rotation jump ")
            && r3.reason.ends_with("); this pose is the new reference"),
        "{}",
        r3.reason
    );
    assert_reads(&r3, &nodded(3));
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (Some(3), None));
    // Later navigators are judged against the confirmed jump.
    let r4 = estimate(&mut c, &id, 4, &nodded(4)).await;
    assert_eq!((r4.status, r4.reason.as_str()), (OK, ""));
    assert_reads(&r4, &nodded(4));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_implausible_estimate_falls_back_to_the_last_confirmed_pose() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    let s = plain(dir.path(), &script).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    assert_eq!(r0.status, OK);
    script.push(Act::WeakAxes);
    let r1 = estimate(&mut c, &id, 1, &head(1)).await;
    assert_eq!(r1.status, FALLBACK, "{}", r1.reason);
    assert!(
        r1.reason
            .starts_with("weak network output (axis agreement ")
            && r1
                .reason
                .ends_with("; keeping the last confirmed pose (navigator 0)"),
        "{}",
        r1.reason
    );
    assert_keeps(&r1, &r0);
    assert!(r1.axis_norms[1].min(r1.axis_norms[2]) < 0.05);
    assert_eq!(confirmed(&s, &id), Some(0));
    let r2 = estimate(&mut c, &id, 2, &head(2)).await;
    assert_eq!((r2.status, r2.reason.as_str()), (OK, ""));
    assert_reads(&r2, &head(2));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_implausible_first_estimate_is_flagged_and_never_the_reference() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    let s = plain(dir.path(), &script).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    script.push(Act::WeakAxes);
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    assert_eq!(r0.status, LOW, "{}", r0.reason);
    assert!(
        r0.reason
            .starts_with("weak network output (axis agreement ")
            && r0
                .reason
                .ends_with("; no confirmed pose yet: sent flagged, not kept as the reference"),
        "{}",
        r0.reason
    );
    // Sent (the estimate itself, flagged), but not the reference: nothing
    // falls back to it, and the next estimate, 90° away, is judged on its own.
    assert_reads(&r0, &head(0));
    assert_eq!(confirmed(&s, &id), None);
    script.push(Act::NoBrain);
    let r1 = estimate(&mut c, &id, 1, &head(1)).await;
    assert_eq!(
        (r1.status, r1.pose.as_ref()),
        (ERROR, None),
        "{}",
        r1.reason
    );
    let other = turned(&head(2), Vector3::x(), 90.0);
    let r2 = estimate(&mut c, &id, 2, &other).await;
    assert_eq!((r2.status, r2.reason.as_str()), (OK, ""));
    assert_reads(&r2, &other);
    assert_eq!(confirmed(&s, &id), Some(2));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_pipeline_falls_back_to_the_last_confirmed_pose() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    let s = plain(dir.path(), &script).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    assert_eq!(r0.status, OK);
    script.push(Act::NoBrain);
    let r1 = estimate(&mut c, &id, 1, &head(1)).await;
    assert_eq!(r1.status, FALLBACK, "{}", r1.reason);
    assert!(
        r1.reason.starts_with("no brain found")
            && r1
                .reason
                .ends_with("; keeping the last confirmed pose (navigator 0)"),
        "{}",
        r1.reason
    );
    assert_keeps(&r1, &r0);
    assert_eq!(confirmed(&s, &id), Some(0));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_pipeline_without_a_confirmed_pose_is_an_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    let s = plain(dir.path(), &script).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    script.push(Act::NoBrain);
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    assert_eq!(r0.status, ERROR);
    assert!(
        r0.reason.starts_with("no brain found") && !r0.reason.contains("keeping"),
        "{}",
        r0.reason
    );
    assert_eq!(
        (r0.pose, r0.next_plane, r0.next_fov_centre),
        (None, None, None)
    );
    assert_eq!(confirmed(&s, &id), None);
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_single_flip_is_not_ok_and_the_reference_stays_on_the_head() {
    let (_dir, s, mut c, id) = default_session().await;
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    let r1 = estimate(&mut c, &id, 1, &head(1)).await;
    // Good, good, the head turned 180° about its e_z (front/back), good.
    let flip = turned(&head(2), Vector3::z(), 180.0);
    let r2 = estimate(&mut c, &id, 2, &flip).await;
    let r3 = estimate(&mut c, &id, 3, &head(3)).await;
    assert_eq!(
        [r0.status, r1.status, r2.status, r3.status],
        [LOW, OK, LOW, OK],
        "{} / {}",
        r2.reason,
        r3.reason
    );
    assert!(r2.reason.starts_with("rotation jump 1"), "{}", r2.reason);
    assert!(
        r2.reason.ends_with(&format!(
            "from the last confirmed pose (navigator 1); {UNCONFIRMED}"
        )),
        "{}",
        r2.reason
    );
    assert_keeps(&r2, &r1);
    // Had the flip become the reference, navigator 3 would be a jump.
    assert_eq!(r3.reason, "");
    assert_reads(&r3, &head(3));
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (Some(3), None));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_flips_in_a_row_are_not_ok_and_the_reference_stays_on_the_head() {
    let (_dir, s, mut c, id) = default_session().await;
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    let r1 = estimate(&mut c, &id, 1, &head(1)).await;
    // Good, good, two front/back flips that agree with each other, good.
    let r2 = estimate(&mut c, &id, 2, &turned(&head(2), Vector3::z(), 180.0)).await;
    let r3 = estimate(&mut c, &id, 3, &turned(&head(3), Vector3::z(), 180.0)).await;
    let r4 = estimate(&mut c, &id, 4, &head(4)).await;
    assert_eq!(
        [r0.status, r1.status, r2.status, r3.status, r4.status],
        [LOW, OK, LOW, LOW, OK],
        "{} / {} / {}",
        r2.reason,
        r3.reason,
        r4.reason
    );
    assert!(
        r3.reason
            .starts_with("agrees with the turn at navigator 2 (rotation jump 1"),
        "{}",
        r3.reason
    );
    assert!(
        r3.reason.ends_with(
            "1 of 2 agreeing navigators a turn over 120° needs; keeping the last confirmed \
             pose (navigator 1)"
        ),
        "{}",
        r3.reason
    );
    assert_keeps(&r2, &r1);
    assert_keeps(&r3, &r1);
    // Had the second flip confirmed the first, navigator 4 would be a jump.
    assert_eq!(r4.reason, "");
    assert_reads(&r4, &head(4));
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (Some(4), None));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_navigator_under_a_180_degree_turned_affine_is_not_followed() {
    let (_dir, s, mut c, id) = default_session().await;
    let mut replies = Vec::new();
    for k in 0..5u32 {
        let mut volume = navigator(&oblique_grid(), &head(k));
        if k == 2 {
            volume = under_turned_affine(&volume);
        }
        let n = navigator_from_volume(&id, k, 3.0 * k as f64, &volume);
        replies.push(c.estimate(n).await.expect("answered").into_inner());
    }
    let statuses: Vec<i32> = replies.iter().map(|p| p.status).collect();
    // The first is the held first estimate, confirmed by the second.
    assert_eq!(statuses, [LOW, OK, LOW, OK, OK], "{}", replies[2].reason);
    assert!(
        replies[2].reason.starts_with("rotation jump 1"),
        "{}",
        replies[2].reason
    );
    assert!(
        replies[2].reason.contains(UNCONFIRMED),
        "{}",
        replies[2].reason
    );
    assert_keeps(&replies[2], &replies[1]);
    // The replies after it follow the original head.
    for (k, p) in replies.iter().enumerate() {
        if k != 2 {
            assert_reads(p, &head(k as u32));
        }
    }
    assert_eq!(confirmed(&s, &id), Some(4));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn superseded_and_overloaded_replies_send_the_last_confirmed_pose() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    // One worker, room for one waiting navigator, no shedding.
    let s = server(dir.path(), &script, 0, 1).await;
    let mut c = client(&s).await;
    let (a, b) = (open(&mut c).await, open(&mut c).await);
    // Each session: a confirmed pose (0) and an unconfirmed jump (1).
    let nodded = turned(&head(1), Vector3::x(), 90.0);
    let mut confirmed_reply = Vec::new();
    for id in [&a, &b] {
        let r0 = estimate(&mut c, id, 0, &head(0)).await;
        let r1 = estimate(&mut c, id, 1, &nodded).await;
        assert_eq!((r0.status, r1.status), (OK, LOW), "{}", r1.reason);
        assert_eq!(pending(&s, id), Some(1));
        confirmed_reply.push(r0);
    }
    // a's navigator 2 holds the only worker; its 3 waits.
    script.push(Act::Hold);
    let mut c2 = client(&s).await;
    let a2 = a.clone();
    let held = tokio::spawn(async move { estimate(&mut c2, &a2, 2, &head(2)).await });
    wait_until("navigator 2 in the worker", || script.holding() == 1).await;
    let mut c3 = client(&s).await;
    let a3 = a.clone();
    let waiting = tokio::spawn(async move { estimate(&mut c3, &a3, 3, &head(3)).await });
    wait_until("navigator 3 queued", || {
        s.state.observers.metrics.queue_depth.get() == 1
    })
    .await;
    // a's navigator 4 supersedes 3, which is answered at once.
    let mut c4 = client(&s).await;
    let a4 = a.clone();
    let newest = tokio::spawn(async move { estimate(&mut c4, &a4, 4, &head(4)).await });
    let r3 = waiting.await.expect("task");
    assert_eq!(r3.status, FALLBACK, "{}", r3.reason);
    assert_eq!(
        r3.reason,
        "superseded by a newer navigator; keeping the last confirmed pose (navigator 0)"
    );
    assert_keeps(&r3, &confirmed_reply[0]);
    // The queue is full (a's 4): b's navigator is refused as overloaded,
    // with b's own confirmed pose, not its pending jump.
    let rb = estimate(&mut c, &b, 2, &head(2)).await;
    assert_eq!(rb.status, FALLBACK, "{}", rb.reason);
    assert_eq!(
        rb.reason,
        "server overloaded; keeping the last confirmed pose (navigator 0)"
    );
    assert_keeps(&rb, &confirmed_reply[1]);
    // Neither said anything about the head: b's jump is still pending.
    assert_eq!((confirmed(&s, &b), pending(&s, &b)), (Some(0), Some(1)));
    script.release();
    let r2 = held.await.expect("task");
    assert_eq!((r2.status, r2.reason.as_str()), (OK, ""));
    assert_reads(&r2, &head(2));
    let r4 = newest.await.expect("task");
    assert_eq!((r4.status, r4.reason.as_str()), (OK, ""));
    assert_reads(&r4, &head(4));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_replies_send_the_last_confirmed_pose() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    // One worker and a 1 s reply budget.
    let s = server(dir.path(), &script, 1000, 32).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    let r0 = estimate(&mut c, &id, 0, &head(0)).await;
    let r1 = estimate(&mut c, &id, 1, &turned(&head(1), Vector3::x(), 90.0)).await;
    assert_eq!(
        (r0.status, r1.status),
        (OK, LOW),
        "{} / {}",
        r0.reason,
        r1.reason
    );
    // Navigator 2 (a jump the other way, not confirming 1) holds the worker
    // while 3 waits past the budget.
    script.push(Act::Hold);
    let mut c2 = client(&s).await;
    let i2 = id.clone();
    let held = tokio::spawn(async move {
        estimate(&mut c2, &i2, 2, &turned(&head(2), Vector3::x(), -90.0)).await
    });
    wait_until("navigator 2 in the worker", || script.holding() == 1).await;
    let mut c3 = client(&s).await;
    let i3 = id.clone();
    let late = tokio::spawn(async move { estimate(&mut c3, &i3, 3, &head(3)).await });
    wait_until("navigator 3 queued", || {
        s.state.observers.metrics.queue_depth.get() == 1
    })
    .await;
    tokio::time::sleep(Duration::from_millis(2500)).await;
    script.release();
    let r2 = held.await.expect("task");
    assert_eq!(r2.status, LOW, "{}", r2.reason);
    assert_keeps(&r2, &r0);
    let r3 = late.await.expect("task");
    assert_eq!(r3.status, FALLBACK, "{}", r3.reason);
    assert!(
        r3.reason.starts_with("deadline: waited ")
            && r3
                .reason
                .ends_with("; keeping the last confirmed pose (navigator 0)"),
        "{}",
        r3.reason
    );
    // The confirmed pose, not either pending jump.
    assert_keeps(&r3, &r0);
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (Some(0), Some(2)));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_confident_miss_falls_back_and_never_becomes_the_reference() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    let s = calibrated(dir.path(), &script).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    for act in [Act::Honest, Act::Honest, Act::Unsure, Act::Honest] {
        script.push(act);
    }
    let mut replies = Vec::new();
    for k in 0..4 {
        replies.push(estimate(&mut c, &id, k, &head(k)).await);
    }
    let statuses: Vec<i32> = replies.iter().map(|p| p.status).collect();
    assert_eq!(statuses, [OK, OK, FALLBACK, OK], "{}", replies[2].reason);
    assert!(
        replies[2]
            .reason
            .starts_with("low confidence: P(error > 30°) = 1.00 > 0.50"),
        "{}",
        replies[2].reason
    );
    assert!(
        replies[2]
            .reason
            .ends_with("keeping the last confirmed pose (navigator 1)"),
        "{}",
        replies[2].reason
    );
    assert_keeps(&replies[2], &replies[1]);
    // Every reply carries the calibrated probabilities.
    assert!(replies[2].p_error_over_30.expect("calibrated") > 0.99);
    assert!(replies[0].p_error_over_30.expect("calibrated") < 0.01);
    assert!(replies[1].p_error_over_15.is_some());
    assert_reads(&replies[3], &head(3));
    assert_eq!(confirmed(&s, &id), Some(3));

    // The session's first estimate a likely miss: flagged, never the reference.
    let fresh = open(&mut c).await;
    script.push(Act::Unsure);
    let p = estimate(&mut c, &fresh, 0, &head(0)).await;
    assert_eq!(p.status, LOW, "{}", p.reason);
    assert!(p.reason.contains("no confirmed pose yet"), "{}", p.reason);
    assert_eq!(confirmed(&s, &fresh), None);
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_held_first_estimate_is_flagged_until_the_next_navigator_agrees() {
    let dir = tempfile::tempdir().expect("tempdir");
    let script = Script::new();
    let s = calibrated_with(dir.path(), &script, true).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    let first = estimate(&mut c, &id, 0, &head(0)).await;
    assert_eq!(first.status, LOW, "{}", first.reason);
    assert!(
        first.reason.starts_with("the session's first estimate"),
        "{}",
        first.reason
    );
    assert_reads(&first, &head(0));
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (None, Some(0)));
    let second = estimate(&mut c, &id, 1, &head(1)).await;
    assert_eq!(second.status, OK, "{}", second.reason);
    assert!(
        second
            .reason
            .starts_with("confirms the jump at navigator 0"),
        "{}",
        second.reason
    );
    assert_eq!(confirmed(&s, &id), Some(1));
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn by_default_a_flip_at_the_first_navigator_is_never_ok_nor_the_reference() {
    let (_dir, s, mut c, id) = default_session().await;
    let flip = turned(&head(0), Vector3::z(), 180.0);
    let r0 = estimate(&mut c, &id, 0, &flip).await;
    assert_eq!(r0.status, LOW, "{}", r0.reason);
    assert_eq!(r0.reason, support::HELD_FIRST_ESTIMATE);
    // Nothing safer to send: the estimate itself goes out, flagged.
    assert_reads(&r0, &flip);
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (None, Some(0)));
    // The true head disagrees with the flip and is held in its place.
    let r1 = estimate(&mut c, &id, 1, &head(1)).await;
    assert_eq!(
        (r1.status, r1.reason.as_str()),
        (LOW, support::HELD_FIRST_ESTIMATE)
    );
    assert_reads(&r1, &head(1));
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (None, Some(1)));
    // The head again: it confirms navigator 1, never the flip.
    let r2 = estimate(&mut c, &id, 2, &head(2)).await;
    assert_eq!(r2.status, OK, "{}", r2.reason);
    assert!(
        r2.reason
            .starts_with("confirms the jump at navigator 1 (the session's first estimate)"),
        "{}",
        r2.reason
    );
    assert_reads(&r2, &head(2));
    let r3 = estimate(&mut c, &id, 3, &head(3)).await;
    assert_eq!((r3.status, r3.reason.as_str()), (OK, ""));
    assert_eq!((confirmed(&s, &id), pending(&s, &id)), (Some(3), None));
    s.shutdown().await.expect("clean shutdown");
}
