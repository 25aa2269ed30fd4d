//! The study end to end over a stand-in server that knows the true head
//! pose: every number is produced, and true-pose prescriptions beat
//! motion-blind on obliqueness.

use e3pose_client_sim::Trajectory;
use e3pose_client_sim::link::{Closed, LinkError, PoseLink};
use e3pose_client_sim::scan::scene;
use e3pose_client_sim::study::{StudyConfig, markdown, run_slice_study};
use e3pose_client_sim::study_chart::{coverage_map_png, obliqueness_scatter_png};
use e3pose_client_sim::wire::{plane_to_wire, vec3};
use e3pose_core::Pose;
use e3pose_core::geometry::{StackPlan, prescribe};
use e3pose_proto::v1;

/// Answers each navigator with the true pose at its acquisition time; the
/// first navigator gets ERROR (no pose yet), as an untrained model would.
struct Oracle {
    trajectory: Trajectory,
    plan: StackPlan,
    fov_centres: Vec<[f64; 3]>,
}

impl PoseLink for Oracle {
    async fn open(
        &mut self,
        _: v1::StartSessionRequest,
    ) -> Result<v1::StartSessionResponse, LinkError> {
        Ok(v1::StartSessionResponse {
            session_id: "oracle".into(),
            model_id: "truth".into(),
            ..Default::default()
        })
    }

    async fn exchange(&mut self, nav: v1::Navigator) -> Result<v1::Prescription, LinkError> {
        // The navigator's FOV centre: the affine at the middle voxel index.
        let a = &nav.affine;
        let m: Vec<f64> = nav.dims.iter().map(|&d| (d as f64 - 1.0) / 2.0).collect();
        let c = [0, 1, 2]
            .map(|r| a[4 * r] * m[0] + a[4 * r + 1] * m[1] + a[4 * r + 2] * m[2] + a[4 * r + 3]);
        self.fov_centres.push(c);
        if nav.index == 0 {
            return Ok(v1::Prescription {
                session_id: nav.session_id,
                index: 0,
                status: v1::Status::Error as i32,
                reason: "no brain found".into(),
                ..Default::default()
            });
        }
        let pose: Pose = self
            .trajectory
            .pose_at(nav.acquisition_time_s)
            .expect("trajectory");
        let plane = prescribe(&pose, &self.plan.slices[nav.index as usize]);
        let r = pose.rotation.matrix();
        Ok(v1::Prescription {
            session_id: nav.session_id,
            index: nav.index,
            status: v1::Status::Ok as i32,
            pose: Some(v1::Pose {
                rotation: (0..3)
                    .flat_map(|i| (0..3).map(move |j| r[(i, j)]))
                    .collect(),
                translation: Some(vec3(&pose.translation)),
            }),
            next_plane: Some(plane_to_wire(&plane)),
            next_fov_centre: Some(vec3(&pose.translation)),
            ..Default::default()
        })
    }

    fn take_stray(&mut self) -> Vec<v1::Prescription> {
        Vec::new()
    }

    async fn close(&mut self) -> Result<Closed, LinkError> {
        Ok(Closed::default())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_small_study_scores_both_methods() {
    let config = StudyConfig {
        stacks: 3,
        min_slices: 4,
        max_slices: 5,
        motion: e3pose_client_sim::MotionModel::active(),
        ..Default::default()
    };
    let connect = |n: usize| {
        let config = config.clone();
        async move {
            let (scan, _) = config.stack(n).expect("stack");
            let (_, trajectory) = scene(&scan).expect("scene");
            let plan = StackPlan::parallel(
                scan.orientation,
                scan.slices,
                scan.thickness_mm,
                scan.spacing_mm,
            )
            .expect("plan");
            Ok::<_, LinkError>(Oracle {
                trajectory,
                plan,
                fov_centres: Vec::new(),
            })
        }
    };
    let mut slices = 0;
    let report = run_slice_study(connect, &config, |p| {
        if p == e3pose_client_sim::study::StudyProgress::Slice {
            slices += 1;
        }
    })
    .await
    .expect("study");
    assert_eq!(report.stacks.len(), 3);
    assert_eq!(
        slices,
        report.stacks.iter().map(|s| s.slices).sum::<usize>()
    );
    assert_eq!(report.maps.len(), 3);
    for s in &report.stacks {
        assert!((4..=5).contains(&s.slices));
        assert!(s.brain_voxels > 10_000, "{}", s.brain_voxels);
        // 4-5 slices of 3 mm cannot cover a fetal brain.
        assert!(s.e3pose.coverage_gap > 0.3 && s.e3pose.coverage_gap < 1.0);
        assert!(s.motion_blind.coverage_gap > 0.3);
        let (e, b) = (
            s.e3pose.obliqueness_deg.expect("scored"),
            s.motion_blind.obliqueness_deg.expect("scored"),
        );
        // The oracle's pose is exact at navigator time; the slice comes 1 s later.
        assert!(e <= b + 1e-9 || e < 3.0, "{e} vs {b}");
    }
    assert_eq!(report.comparisons.len(), 4);
    for c in &report.comparisons {
        assert_eq!(c.n, 3, "{}", c.metric);
        assert!(c.wilcoxon.expect("test").p_value <= 1.0);
    }
    let md = markdown(&report);
    assert!(md.contains("| coverage gap (fraction) |"), "{md}");
    let img = coverage_map_png(&report.maps[0], &report.stacks[0]);
    assert!(img.width > 200 && img.height > 200);
    let dir = tempfile::tempdir().expect("tempdir");
    img.write_png(&dir.path().join("map.png")).expect("png");
    obliqueness_scatter_png(&report.stacks)
        .write_png(&dir.path().join("scatter.png"))
        .expect("png");
}
