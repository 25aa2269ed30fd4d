//! Tracking over the real tonic stack: a server configured to track (and
//! predict), a session that asks for raw, a session that asks for tracking, where each reply's pose comes
//! from, and a track that a flip or a half-turned navigator cannot move.
//! The estimates come from the test oracle (`support`), which reads the
//! pose off the synthetic head each navigator shows.

mod support;

use e3pose_core::Pose;
use e3pose_core::metrics::rotation_error;
use e3pose_core::nalgebra::{Rotation3, Vector3};
use e3pose_proto::convert::{navigator_from_volume, pose_from_wire};
use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
use e3pose_server::config::Config;
use e3pose_server::serve::Running;
use support::{Script, config, navigator, oblique_grid, scripted_server, under_turned_affine};
use tonic::transport::Channel;

const OK: i32 = v1::Status::Ok as i32;
const LOW: i32 = v1::Status::LowConfidence as i32;
const TR_S: f64 = 3.0;

async fn server(dir: &std::path::Path, tracking_by_default: bool) -> Running {
    let mut cfg = Config::default();
    cfg.tracking.enabled = tracking_by_default;
    cfg.workers.reply_budget_ms = 0;
    scripted_server(dir, &Script::new(), cfg, config()).await
}

async fn client(s: &Running) -> PoseFeedbackClient<Channel> {
    PoseFeedbackClient::connect(format!("http://{}", s.grpc_addr))
        .await
        .expect("connect")
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

async fn open(c: &mut PoseFeedbackClient<Channel>, tracking: Option<v1::Tracking>) -> String {
    c.start_session(v1::StartSessionRequest {
        client_name: "tracking".into(),
        plan: Some(v1::StackPlan {
            kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
                orientation: v1::SliceOrientation::Axial as i32,
                slices: 10,
            })),
            thickness_mm: 3.0,
            spacing_mm: 3.5,
        }),
        options: Some(v1::SessionOptions {
            record: Some(false),
            label: String::new(),
            tracking: tracking.map(|t| t as i32),
        }),
        ..Default::default()
    })
    .await
    .expect("session")
    .into_inner()
    .session_id
}

/// The head at time `t`: turning at 1°/s about a fixed world axis.
fn head(t: f64) -> Pose {
    Pose::new(
        Rotation3::from_axis_angle(&Vector3::z_axis(), t.to_radians())
            * Rotation3::from_euler_angles(0.3, -0.2, 1.0),
        Vector3::new(10.0, -25.0, 40.0),
    )
}

fn sent(p: &v1::Prescription) -> Pose {
    pose_from_wire(p.pose.as_ref().expect("a pose"), "pose").expect("rigid pose")
}

fn degrees(a: &Pose, b: &Pose) -> f64 {
    rotation_error(&a.rotation, &b.rotation).to_degrees()
}

async fn scan(
    c: &mut PoseFeedbackClient<Channel>,
    id: &str,
    n: u32,
    turned_at: Option<u32>,
) -> Vec<v1::Prescription> {
    let mut out = Vec::new();
    for k in 0..n {
        let t = TR_S * k as f64;
        let mut volume = navigator(&oblique_grid(), &head(t));
        if turned_at == Some(k) {
            volume = under_turned_affine(&volume);
        }
        let nav = navigator_from_volume(id, k, t, &volume);
        out.push(c.estimate(nav).await.expect("answered").into_inner());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_tracking_configured_a_session_is_tracked_and_predicted_to_the_slice() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), true).await;
    let mut c = client(&s).await;
    let id = open(&mut c, None).await;
    let replies = scan(&mut c, &id, 8, None).await;
    for p in &replies {
        support::assert_served(p, p.index);
    }
    // The held first estimate goes out as it is: the track begins when the
    // next navigator confirms it. The second reply has nothing to
    // extrapolate from yet (zero velocity); from there every reply is the
    // track predicted 1 s ahead.
    assert_eq!(replies[0].pose_source, v1::PoseSource::Estimate as i32);
    assert_eq!(replies[0].predicted_ahead_s, 0.0);
    for p in &replies {
        if p.index > 0 {
            assert_eq!(p.pose_source, v1::PoseSource::Predicted as i32);
            assert_eq!(p.predicted_ahead_s, 1.0);
        }
        let own =
            pose_from_wire(p.estimated_pose.as_ref().expect("estimate"), "pose").expect("rigid");
        let t = TR_S * p.index as f64;
        assert!(degrees(&own, &head(t)) < 4.0, "the oracle reads the head");
    }
    // Once the track has its velocity, the pose sent is nearer the head at
    // the slice's time than the navigator's own estimate is.
    let last = replies.last().expect("replies");
    let at_slice = head(TR_S * last.index as f64 + 1.0);
    let own =
        pose_from_wire(last.estimated_pose.as_ref().expect("estimate"), "pose").expect("rigid");
    assert!(
        degrees(&sent(last), &at_slice) < degrees(&own, &at_slice),
        "predicted {:.2}°, raw {:.2}° from the head at slice time",
        degrees(&sent(last), &at_slice),
        degrees(&own, &at_slice)
    );
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_that_asks_for_raw_gets_each_estimate() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), true).await;
    let mut c = client(&s).await;
    let id = open(&mut c, Some(v1::Tracking::Raw)).await;
    for p in scan(&mut c, &id, 4, None).await {
        support::assert_served(&p, p.index);
        assert_eq!(p.pose_source, v1::PoseSource::Estimate as i32);
        assert_eq!(p.predicted_ahead_s, 0.0);
        assert_eq!(p.pose, p.estimated_pose, "raw sends the estimate itself");
    }
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_half_turned_navigator_moves_neither_the_reply_nor_the_track() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Tracking off by default; the session asks for it.
    let s = server(dir.path(), false).await;
    let mut c = client(&s).await;
    let id = open(&mut c, Some(v1::Tracking::Tracked)).await;
    let replies = scan(&mut c, &id, 7, Some(3)).await;
    let statuses: Vec<i32> = replies.iter().map(|p| p.status).collect();
    assert_eq!(
        statuses,
        [LOW, OK, OK, LOW, OK, OK, OK],
        "{}",
        replies[3].reason
    );
    let own = pose_from_wire(
        replies[3].estimated_pose.as_ref().expect("estimate"),
        "pose",
    )
    .expect("rigid");
    assert!(
        degrees(&own, &head(9.0)) > 150.0,
        "the navigator looks turned"
    );
    // Every reply, the turned one's included, follows the real head: the
    // held first estimate as it is, then the track.
    for p in &replies {
        let source = if p.index == 0 {
            v1::PoseSource::Estimate
        } else {
            v1::PoseSource::Tracked
        };
        assert_eq!(p.pose_source, source as i32);
        let t = TR_S * p.index as f64;
        let off = degrees(&sent(p), &head(t));
        assert!(off < 4.0, "navigator {}: {off:.1}° off the head", p.index);
    }
    let session = s.state.sessions.get(&id).expect("open");
    assert_eq!(session.reference().confirmed.map(|c| c.index), Some(6));
    s.shutdown().await.expect("clean shutdown");
}
