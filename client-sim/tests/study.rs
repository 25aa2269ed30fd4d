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
    let img = coverage_map_png(&report.maps[0], &report.stacks[0]).expect("coverage map");
    assert!(img.width > 200 && img.height > 200);
    let dir = tempfile::tempdir().expect("tempdir");
    let map_png = dir.path().join("map.png");
    img.write_png(&map_png).expect("png");
    let scatter = obliqueness_scatter_png(&report.stacks).expect("scatter");
    let scatter_png = dir.path().join("scatter.png");
    scatter.write_png(&scatter_png).expect("png");
    for (path, drawn) in [(&map_png, &img), (&scatter_png, &scatter)] {
        let (w, h, pixels) = decode_rgb(path);
        assert_eq!((w as usize, h as usize), (drawn.width, drawn.height));
        assert_eq!(pixels, drawn.data, "{} is what was drawn", path.display());
        // not blank: white paper, dark text and axes, and colour
        let inked = pixels
            .chunks_exact(3)
            .filter(|p| *p != [255, 255, 255])
            .count();
        assert!(
            inked > pixels.len() / 3 / 50,
            "{}: {inked} inked",
            path.display()
        );
        assert!(pixels.chunks_exact(3).any(|p| p.iter().all(|&c| c < 60)));
    }
    // the map shows colours of the summed PSF, the scatter both methods
    let colourful = |d: &[u8]| {
        d.chunks_exact(3)
            .filter(|p| p.iter().max().unwrap_or(&0) - p.iter().min().unwrap_or(&0) > 80)
            .count()
    };
    assert!(colourful(&img.data) > 1000);
    for c in [
        e3pose_client_sim::chart::BLUE,
        e3pose_client_sim::chart::ORANGE,
    ] {
        assert!(scatter.data.chunks_exact(3).any(|p| p == c), "{c:?}");
    }
}

/// An 8-bit RGB PNG's width, height and pixels.
fn decode_rgb(path: &std::path::Path) -> (u32, u32, Vec<u8>) {
    let file = std::fs::File::open(path).expect("open png");
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .expect("png header");
    let mut buf = vec![0; reader.output_buffer_size().expect("size")];
    let info = reader.next_frame(&mut buf).expect("png frame");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}
