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
    let mut oblique = (0.0, 0.0);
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
        // The oracle's pose is exact at navigator time; the slice comes 1 s
        // later, so what is left is that second's motion (a few degrees,
        // more when a jump falls inside it).
        assert!(e <= b + 1e-9 || e < 3.5, "{e} vs {b}");
        oblique.0 += e;
        oblique.1 += b;
    }
    // Following the head beats ignoring it, over the stacks.
    assert!(oblique.0 < oblique.1, "{oblique:?}");
    assert_eq!(report.comparisons.len(), 4);
    for c in &report.comparisons {
        assert_eq!(c.n, 3, "{}", c.metric);
        let w = c.wilcoxon.expect("test");
        // Three pairs without ties or zeros: the exact two-sided p of the
        // statistic min(W+, W-) is 2·P(W+ <= w) over the 8 sign patterns of
        // the ranks 1, 2, 3 (W+ = 0, 1, 2, 3 hold 1, 2, 3, 5 of them).
        if w.n_nonzero == 3 && w.method == e3pose_client_sim::stats::WilcoxonMethod::Exact {
            let expected = match w.statistic as u32 {
                0 => 0.25,
                1 => 0.5,
                2 => 0.75,
                _ => 1.0,
            };
            assert_eq!(w.statistic.fract(), 0.0, "{}: {w:?}", c.metric);
            assert!((w.p_value - expected).abs() < 1e-12, "{}: {w:?}", c.metric);
        } else {
            assert!(w.p_value > 0.0 && w.p_value <= 1.0, "{}: {w:?}", c.metric);
        }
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
