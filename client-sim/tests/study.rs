//! The study end to end over a stand-in server that knows the true head
//! pose: every number is produced, and true-pose prescriptions beat
//! motion-blind on obliqueness.

mod support;

use e3pose_client_sim::link::LinkError;
use e3pose_client_sim::scan::scene;
use e3pose_client_sim::study::{MethodMetrics, StudyConfig, markdown, run_slice_study};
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
        // later, so what is left is that second's motion (a few degrees).
        assert!(e <= b + 1e-9 || e < 3.0, "{e} vs {b}");
        oblique.0 += e;
        oblique.1 += b;
    }
    // Following the head beats ignoring it, over the stacks.
    assert!(oblique.0 < oblique.1, "{oblique:?}");
    assert_eq!(report.comparisons.len(), 4);
    let mut exact = 0;
    for c in &report.comparisons {
        assert_eq!(c.n, 3, "{}", c.metric);
        let w = c.wilcoxon.expect("test");
        // The pairs, read here from the stacks by the metric's name.
        let get = |m: &MethodMetrics| -> f64 {
            match c.metric {
                "coverage gap" => m.coverage_gap,
                "obliqueness" => m.obliqueness_deg.expect("scored"),
                "coverage irregularity KL" => m.irregularity_kl.expect("KL"),
                "slice offset" => m.offset_mm.expect("offset"),
                other => panic!("unknown metric {other}"),
            }
        };
        let (x, y): (Vec<f64>, Vec<f64>) = report
            .stacks
            .iter()
            .map(|s| (get(&s.e3pose), get(&s.motion_blind)))
            .unzip();
        let reference = signed_rank_reference(&x, &y);
        assert_eq!(w.n_pairs, 3, "{}: {w:?}", c.metric);
        assert_eq!(w.n_nonzero, reference.n_nonzero, "{}: {w:?}", c.metric);
        assert_eq!(w.statistic, reference.statistic, "{}: {w:?}", c.metric);
        if w.n_nonzero == 3 && w.method == e3pose_client_sim::stats::WilcoxonMethod::Exact {
            // Three pairs without ties or zeros: the exact two-sided p of the
            // statistic min(W+, W-) is 2·P(W+ <= w) over the 8 sign patterns
            // of the ranks 1, 2, 3 (W+ = 0, 1, 2, 3 hold 1, 2, 3, 5 of them).
            assert!(reference.exact, "{}: exact despite ties or zeros", c.metric);
            let expected = match w.statistic as u32 {
                0 => 0.25,
                1 => 0.5,
                2 => 0.75,
                _ => 1.0,
            };
            assert_eq!(w.statistic.fract(), 0.0, "{}: {w:?}", c.metric);
            assert!((w.p_value - expected).abs() < 1e-12, "{}: {w:?}", c.metric);
            assert!(
                (reference.p_value - expected).abs() < 1e-12,
                "{}: {reference:?}",
                c.metric
            );
            exact += 1;
        } else {
            // Zeros or ties: the tie-corrected normal approximation, here
            // recomputed with the normal tail integrated numerically (the
            // library's erfc fit is good to 1.2e-7).
            assert!(
                !reference.exact,
                "{}: {w:?}: no ties or zeros, so exact",
                c.metric
            );
            assert_eq!(
                w.method,
                e3pose_client_sim::stats::WilcoxonMethod::Normal,
                "{}",
                c.metric
            );
            assert!(
                (w.p_value - reference.p_value).abs() < 1e-6,
                "{}: {w:?} vs {reference:?}",
                c.metric
            );
        }
    }
    // The oracle's stacks give distinct, non-zero differences on at least
    // one metric, so the exact branch (and its known p) ran.
    assert!(exact >= 1, "no metric took the exact branch");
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

/// The two-sided Wilcoxon signed-rank test of `x − y`, computed the long
/// way: zero differences dropped, average ranks for ties, the exact p by
/// enumerating every sign pattern when nothing is zero or tied, otherwise
/// the tie-corrected normal approximation with its tail integrated by
/// Simpson's rule.
#[derive(Debug)]
struct SignedRank {
    n_nonzero: usize,
    statistic: f64,
    p_value: f64,
    exact: bool,
}

fn signed_rank_reference(x: &[f64], y: &[f64]) -> SignedRank {
    let all: Vec<f64> = x.iter().zip(y).map(|(a, b)| a - b).collect();
    let d: Vec<f64> = all.iter().copied().filter(|v| *v != 0.0).collect();
    let n = d.len();
    let rank = |i: usize| {
        let below = d.iter().filter(|v| v.abs() < d[i].abs()).count();
        let equal = d.iter().filter(|v| v.abs() == d[i].abs()).count();
        below as f64 + (equal as f64 + 1.0) / 2.0
    };
    let ranks: Vec<f64> = (0..n).map(rank).collect();
    let w_plus: f64 = (0..n).filter(|&i| d[i] > 0.0).map(|i| ranks[i]).sum();
    let total = (n * (n + 1)) as f64 / 2.0;
    let statistic = w_plus.min(total - w_plus);
    let tie_groups: Vec<usize> = ranks
        .iter()
        .map(|r| ranks.iter().filter(|q| *q == r).count())
        .collect();
    let ties = tie_groups.iter().any(|&t| t > 1);
    let exact = n == all.len() && !ties;
    let p_value = if n == 0 {
        1.0
    } else if exact {
        let at_most = (0u32..1 << n)
            .filter(|signs| {
                let w: f64 = (0..n)
                    .filter(|i| signs & (1 << i) != 0)
                    .map(|i| ranks[i])
                    .sum();
                w <= statistic
            })
            .count();
        (2.0 * at_most as f64 / f64::from(1u32 << n)).min(1.0)
    } else {
        let nf = n as f64;
        // Σ (t³ − t) over the tie groups, each member adding its group's share
        let tie_term: f64 = tie_groups
            .iter()
            .map(|&t| {
                let t = t as f64;
                (t * t * t - t) / t
            })
            .sum();
        let var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - tie_term / 48.0;
        if var <= 0.0 {
            1.0
        } else {
            let z = ((statistic - nf * (nf + 1.0) / 4.0) / var.sqrt()).abs();
            (2.0 * normal_upper_tail(z)).min(1.0)
        }
    };
    SignedRank {
        n_nonzero: n,
        statistic,
        p_value,
        exact,
    }
}

/// P(Z > z) for a standard normal Z, by Simpson's rule on [z, z + 12].
fn normal_upper_tail(z: f64) -> f64 {
    let steps = 20_000;
    let h = 12.0 / steps as f64;
    let phi = |t: f64| (-0.5 * t * t).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let inner: f64 = (1..steps)
        .map(|k| {
            let w = if k % 2 == 1 { 4.0 } else { 2.0 };
            w * phi(z + k as f64 * h)
        })
        .sum();
    h / 3.0 * (phi(z) + inner + phi(z + 12.0))
}

/// The long-way test against scipy 1.17.1 (`scipy.stats.wilcoxon`, the
/// values the library's own tests use): exact on distinct differences, the
/// tie-corrected normal approximation with ties and zeros.
#[test]
fn the_reference_signed_rank_test_matches_scipy() {
    let a = [1.83, 0.50, 1.62, 2.48, 1.68, 1.88, 1.55, 3.06, 1.30, 2.01];
    // 3.14 is a measurement here, not π.
    #[allow(clippy::approx_constant)]
    let b = [0.878, 0.647, 0.598, 2.05, 1.06, 1.29, 1.06, 3.14, 1.29, 1.7];
    // scipy.stats.wilcoxon(a, b) (exact): 5.0, 0.01953125
    let r = signed_rank_reference(&a, &b);
    assert!(r.exact, "{r:?}");
    assert_eq!((r.n_nonzero, r.statistic), (10, 5.0));
    assert!((r.p_value - 0.01953125).abs() < 1e-12, "{r:?}");
    let c = [3.0, 5.0, 2.0, 4.0, 4.0, 6.0, 1.0, 7.0, 2.0, 5.0, 3.0, 8.0];
    let d = [1.0, 5.0, 4.0, 2.0, 2.0, 3.0, 1.0, 4.0, 4.0, 2.0, 1.0, 5.0];
    // scipy.stats.wilcoxon(c, d, method="approx"): 7.0, 0.03128525339234868
    let r = signed_rank_reference(&c, &d);
    assert!(!r.exact, "{r:?}");
    assert_eq!((r.n_nonzero, r.statistic), (10, 7.0));
    assert!((r.p_value - 0.03128525339234868).abs() < 1e-6, "{r:?}");
}
