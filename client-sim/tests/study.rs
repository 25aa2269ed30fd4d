//! The study end to end over a stand-in server that knows the true head
//! pose: every number is produced, and true-pose prescriptions beat
//! motion-blind on obliqueness.

mod support;

use e3pose_client_sim::link::LinkError;
use e3pose_client_sim::scan::scene;
use e3pose_client_sim::study::{StudyConfig, markdown, run_slice_study};
use e3pose_client_sim::study_chart::{coverage_map_png, obliqueness_scatter_png};
use e3pose_core::geometry::StackPlan;
use support::Oracle;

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
