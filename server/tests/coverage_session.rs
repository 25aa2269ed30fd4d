//! Coverage and the re-acquisition list over the real gRPC stack: a stack
//! with a slice that never came finds that slice, during the stack
//! (`Reacquisition`) and at its end (`EndSession`), and both are recorded.

mod support;

use e3pose_core::geometry::{Orientation, StackPlan};
use e3pose_core::nalgebra::{Point3, Rotation3, Vector3};
use e3pose_core::{Grid, Pose};
use e3pose_proto::convert::{navigator_from_volume, plane_to_wire};
use e3pose_proto::v1;
use e3pose_proto::v1::pose_feedback_client::PoseFeedbackClient;
use e3pose_server::config::Config;
use e3pose_server::serve::Running;
use tonic::Code;
use tonic::transport::Channel;

const SLICES: u32 = 8;
const THICKNESS_MM: f64 = 3.0;
/// Each slice's PSF reaches 4.7 mm either side: neighbours 6 mm apart
/// overlap, and a missing slice leaves a 2.5 mm hole.
const SPACING_MM: f64 = 6.0;
const MISSING: u32 = 3;

async fn server(record_dir: &std::path::Path, adjust: impl FnOnce(&mut Config)) -> Running {
    support::oracle_server(record_dir, |cfg| {
        cfg.recording.enabled = true;
        adjust(cfg);
    })
    .await
}

async fn client(s: &Running) -> PoseFeedbackClient<Channel> {
    PoseFeedbackClient::connect(format!("http://{}", s.grpc_addr))
        .await
        .expect("connect")
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

fn head() -> Pose {
    Pose::new(
        Rotation3::from_euler_angles(0.3, -0.2, 1.0),
        Vector3::new(10.0, -25.0, 40.0),
    )
}

fn grid() -> Grid {
    let dir = Rotation3::from_euler_angles(0.1, 0.2, -0.3).into_inner();
    Grid::centred([80, 80, 48], &dir, [3.0; 3], Point3::new(12.0, -30.0, 40.0)).expect("grid")
}

async fn open(c: &mut PoseFeedbackClient<Channel>) -> String {
    c.start_session(v1::StartSessionRequest {
        client_name: "coverage test".into(),
        plan: Some(v1::StackPlan {
            kind: Some(v1::stack_plan::Kind::Parallel(v1::ParallelStack {
                orientation: v1::SliceOrientation::Coronal as i32,
                slices: SLICES,
            })),
            thickness_mm: THICKNESS_MM,
            spacing_mm: SPACING_MM,
        }),
        ..Default::default()
    })
    .await
    .expect("session")
    .into_inner()
    .session_id
}

/// Runs the stack on a still head, every slice but [`MISSING`] acquired where
/// it was prescribed (each navigator reports the slice before it, as a
/// scanner does); returns the last slice's plane.
async fn stack_without_one_slice(c: &mut PoseFeedbackClient<Channel>, id: &str) -> v1::Plane {
    let volume = support::navigator(&grid(), &head());
    let mut previous: Option<v1::Plane> = None;
    for k in (0..SLICES).filter(|k| *k != MISSING) {
        let mut nav = navigator_from_volume(id, k, 3.0 * k as f64, &volume);
        nav.previous_slice = previous;
        let p = c.estimate(nav).await.expect("estimate").into_inner();
        support::assert_served(&p, k);
        previous = p.next_plane;
    }
    previous.expect("a prescription")
}

fn check_list(list: &v1::ReacquisitionList, id: &str) {
    assert_eq!(list.session_id, id);
    assert_eq!(list.slices_acquired, SLICES - 1, "{list:?}");
    let gap = list.coverage_gap.expect("a trusted brain");
    assert!(gap > 0.0, "{list:?}");
    assert!(list.brain_voxels > 1000, "{list:?}");
    let first = list.slices.first().expect("a slice to re-acquire");
    assert_eq!(first.slice_index, MISSING, "{list:?}");
    assert_eq!(first.reason, v1::ReacquireReason::CoverageGap as i32);
    assert!(first.restores_fraction > 0.0);
    assert!(list.gap_after.expect("known") < gap);
    // The other slices landed in place: none of them restores anything.
    assert!(
        list.slices[1..]
            .iter()
            .all(|s| s.reason != v1::ReacquireReason::CoverageGap as i32),
        "{list:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_missing_slice_is_listed_during_the_stack_and_at_its_end_and_both_are_recorded() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), |_| {}).await;
    let mut c = client(&s).await;
    let id = open(&mut c).await;
    let last = stack_without_one_slice(&mut c, &id).await;

    let during = c
        .reacquisition(v1::ReacquisitionRequest {
            session_id: id.clone(),
            count: 3,
            last_slice: Some(last),
        })
        .await
        .expect("reacquisition")
        .into_inner();
    check_list(&during, &id);

    let end = c
        .end_session(v1::EndSessionRequest {
            session_id: id.clone(),
            reacquire_count: 3,
            last_slice: Some(last),
        })
        .await
        .expect("end")
        .into_inner();
    let at_end = end.reacquisition.expect("a list at the end");
    check_list(&at_end, &id);
    assert_eq!(at_end.slices, during.slices);

    let bytes = std::fs::read(&end.recording).expect("recording");
    let recorded: Vec<v1::ReacquisitionList> = mcap::MessageStream::new(&bytes)
        .expect("mcap")
        .map(|m| m.expect("message"))
        .filter(|m| m.channel.topic == "/reacquisition")
        .map(|m| prost::Message::decode(&m.data[..]).expect("decodes"))
        .collect();
    assert_eq!(recorded.len(), 2, "one per query and one at the end");
    assert_eq!(recorded[1].slices, at_end.slices);
    s.shutdown().await.expect("clean shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_are_refused_with_a_reason_and_coverage_can_be_switched_off() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = server(dir.path(), |_| {}).await;
    let mut c = client(&s).await;
    let unknown = c
        .reacquisition(v1::ReacquisitionRequest {
            session_id: "no-such-session".into(),
            ..Default::default()
        })
        .await
        .expect_err("unknown session");
    assert_eq!(unknown.code(), Code::NotFound, "{unknown:?}");

    let id = open(&mut c).await;
    let mut skewed = plane_to_wire(
        &StackPlan::parallel(Orientation::Axial, 1, 3.0, 3.0)
            .expect("plan")
            .slices[0],
    );
    skewed.read = Some(v1::Vec3 {
        x: 1.0,
        y: 1.0,
        z: 0.0,
    });
    let bad = c
        .reacquisition(v1::ReacquisitionRequest {
            session_id: id.clone(),
            count: 1,
            last_slice: Some(skewed),
        })
        .await
        .expect_err("a plane that is not orthonormal");
    assert_eq!(bad.code(), Code::InvalidArgument, "{bad:?}");
    assert!(bad.message().contains("last_slice"), "{}", bad.message());

    // Before any trusted navigator the list is empty and says why.
    let early = c
        .reacquisition(v1::ReacquisitionRequest {
            session_id: id.clone(),
            ..Default::default()
        })
        .await
        .expect("an answer")
        .into_inner();
    assert_eq!(early.coverage_gap, None);
    assert!(
        early.note.contains("no trusted brain mask"),
        "{}",
        early.note
    );
    s.shutdown().await.expect("clean shutdown");

    let off = server(dir.path(), |cfg| cfg.coverage.enabled = false).await;
    let mut c = client(&off).await;
    let id = open(&mut c).await;
    let refused = c
        .reacquisition(v1::ReacquisitionRequest {
            session_id: id.clone(),
            ..Default::default()
        })
        .await
        .expect_err("coverage is off");
    assert_eq!(refused.code(), Code::FailedPrecondition, "{refused:?}");
    assert!(
        refused.message().contains("[coverage]"),
        "{}",
        refused.message()
    );
    let end = c
        .end_session(v1::EndSessionRequest {
            session_id: id,
            ..Default::default()
        })
        .await
        .expect("end")
        .into_inner();
    assert_eq!(end.reacquisition, None);
    off.shutdown().await.expect("clean shutdown");
}
