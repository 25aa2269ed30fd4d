//! Pictures of the slice-prescription study: coverage maps (E(3)-Pose beside
//! motion-blind) and obliqueness against gestational age.

use crate::chart::{
    BLUE, INK, ORANGE, PAPER, PointSet, fill, label, nice_step, scatter, text, x_tick,
};
use crate::font::text_width;
use crate::preview::RgbImage;
use crate::study::{BRAIN_GRID_MM, CoverageMap, StackResult};

/// Brain voxels with no coverage at all.
const ZERO_COVERAGE: [u8; 3] = [220, 30, 30];
/// Grid voxels outside the brain.
const OUTSIDE_BRAIN: [u8; 3] = [200, 200, 200];
/// Screen pixels per mm.
const ZOOM: usize = 3;

/// Viridis-like ramp, 0..=1.
fn ramp(t: f64) -> [u8; 3] {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f64;
    [0, 1, 2].map(|c| (STOPS[i][c] + f * (STOPS[i + 1][c] - STOPS[i][c])).round() as u8)
}

const AXIS_NAMES: [&str; 3] = [
    "X HEAD (MM, L TO R)",
    "Y HEAD (MM, P TO A)",
    "Z HEAD (MM, I TO S)",
];

/// The cut shown for a stack: the head-frame mid-plane that contains the
/// stack normal (so slices and the gaps between them show as bands), as
/// (fixed axis, horizontal axis, vertical axis).
fn view_axes(map: &CoverageMap) -> (usize, usize, usize) {
    use e3pose_core::geometry::Orientation::*;
    match map.orientation {
        Sagittal | Coronal => (2, 0, 1),
        Axial => (0, 1, 2),
    }
}

/// E(3)-Pose and motion-blind coverage on one mid-plane of the brain, with
/// mm axes, a colour bar of the summed PSF and the two special colours.
pub fn coverage_map_png(map: &CoverageMap, result: &StackResult) -> RgbImage {
    let (f, ha, va) = view_axes(map);
    let g = &map.grid;
    let fixed = g.dims[f] / 2;
    let (nw, nh) = (g.dims[ha], g.dims[va]);
    let (pw, ph) = (nw * ZOOM, nh * ZOOM);
    let (left, top, gap) = (70usize, 48usize, 70usize);
    let legend_h = 90;
    // Wide enough for the title and the legend even for a small brain.
    let width = (left + 2 * pw + gap + 30).max(780);
    let height = top + ph + 50 + legend_h;
    let mut img = RgbImage::new(width, height);
    fill(&mut img, PAPER);
    let at = |u: usize, v: usize| {
        let mut idx = [0usize; 3];
        idx[f] = fixed;
        idx[ha] = u;
        idx[va] = v;
        (idx[0] * g.dims[1] + idx[1]) * g.dims[2] + idx[2]
    };
    let peak = (0..nw)
        .flat_map(|u| (0..nh).map(move |v| (u, v)))
        .map(|(u, v)| map.e3pose[at(u, v)].max(map.blind[at(u, v)]))
        .fold(0.0f64, f64::max);
    let peak = if peak > 0.0 { peak } else { 1.0 };
    let fixed_mm = g.origin[f] + fixed as f64 * BRAIN_GRID_MM;
    let fixed_name = ["X", "Y", "Z"][f];
    text(
        &mut img,
        &format!(
            "STACK {} ({}, GA {:.1} WEEKS, SEED {}), HEAD-FRAME CUT AT {} = {:.0} MM",
            result.index,
            result.orientation.to_uppercase(),
            result.ga_weeks,
            result.seed,
            fixed_name,
            fixed_mm
        ),
        left,
        8,
        INK,
    );
    for (panel, (name, values, gap_frac)) in [
        ("E3POSE", &map.e3pose, result.e3pose.coverage_gap),
        ("MOTION-BLIND", &map.blind, result.motion_blind.coverage_gap),
    ]
    .into_iter()
    .enumerate()
    {
        let x0 = left + panel * (pw + gap);
        text(
            &mut img,
            &format!("{name}: GAP {:.1} PCT OF BRAIN", 100.0 * gap_frac),
            x0,
            top - 16,
            INK,
        );
        for u in 0..nw {
            for v in 0..nh {
                let i = at(u, v);
                let c = if !g.inside[i] {
                    OUTSIDE_BRAIN
                } else if values[i] <= 0.0 {
                    ZERO_COVERAGE
                } else {
                    ramp(values[i] / peak)
                };
                // Vertical axis increases upwards.
                let y0 = top + (nh - 1 - v) * ZOOM;
                for dy in 0..ZOOM {
                    for dx in 0..ZOOM {
                        img.put(x0 + u * ZOOM + dx, y0 + dy, c);
                    }
                }
            }
        }
        // Axes with mm ticks.
        let (xb, yb) = (x0, top + ph);
        for x in xb..xb + pw {
            img.put(x, yb, INK);
        }
        for y in top..=yb {
            img.put(xb.saturating_sub(1), y, INK);
        }
        let ticks = |origin: f64, n: usize| {
            let (lo, hi) = (origin, origin + (n - 1) as f64 * BRAIN_GRID_MM);
            let step = nice_step(hi - lo, 4.0);
            let mut t = (lo / step).ceil() * step;
            let mut out = Vec::new();
            while t <= hi + 1e-9 {
                out.push((t, ((t - lo) / BRAIN_GRID_MM).round() as usize, step));
                t += step;
            }
            out
        };
        for (mm, u, step) in ticks(g.origin[ha], nw) {
            x_tick(&mut img, xb + u * ZOOM + ZOOM / 2, yb, &label(mm, step), 7);
        }
        for (mm, v, step) in ticks(g.origin[va], nh) {
            let y = top + (nh - 1 - v) * ZOOM + ZOOM / 2;
            for x in xb.saturating_sub(5)..xb {
                img.put(x, y, INK);
            }
            let s = label(mm, step);
            text(
                &mut img,
                &s,
                xb.saturating_sub(8 + text_width(&s, 1)),
                y.saturating_sub(3),
                INK,
            );
        }
        let xl = AXIS_NAMES[ha];
        text(
            &mut img,
            xl,
            xb + pw / 2 - text_width(xl, 1).min(pw) / 2,
            yb + 20,
            INK,
        );
        let yl = format!("UP: {}", AXIS_NAMES[va]);
        text(&mut img, &yl, x0, yb + 32, INK);
    }
    // Colour bar.
    let (bx, by, bw, bh) = (left, top + ph + 56, 300usize, 14usize);
    for x in 0..bw {
        let c = ramp(x as f64 / (bw - 1) as f64);
        for y in 0..bh {
            img.put(bx + x, by + y, c);
        }
    }
    let step = nice_step(peak, 4.0);
    let mut t = 0.0;
    while t <= peak + 1e-9 {
        let x = bx + ((t / peak) * (bw - 1) as f64).round() as usize;
        x_tick(&mut img, x, by + bh, &label(t, step), 6);
        t += step;
    }
    text(
        &mut img,
        "SUMMED SLICE PSF (ONE SLICE PEAKS AT 1)",
        bx,
        by - 12,
        INK,
    );
    let sx = bx + bw + 30;
    for (k, (c, name)) in [
        (ZERO_COVERAGE, "ZERO COVERAGE (BRAIN)"),
        (OUTSIDE_BRAIN, "OUTSIDE BRAIN"),
    ]
    .into_iter()
    .enumerate()
    {
        let y = by - 6 + k * 20;
        for dy in 0..12 {
            for dx in 0..12 {
                img.put(sx + dx, y + dy, c);
            }
        }
        text(&mut img, name, sx + 18, y + 3, INK);
    }
    img
}

/// Mean obliqueness per stack against gestational age, both ways.
pub fn obliqueness_scatter_png(stacks: &[StackResult]) -> RgbImage {
    let set = |name: &str, color, get: fn(&StackResult) -> Option<f64>| PointSet {
        name: name.into(),
        color,
        points: stacks
            .iter()
            .filter_map(|s| get(s).map(|v| (s.ga_weeks, v)))
            .collect(),
    };
    scatter(
        &[
            set("E3POSE", BLUE, |s| s.e3pose.obliqueness_deg),
            set("MOTION-BLIND", ORANGE, |s| s.motion_blind.obliqueness_deg),
        ],
        "MEAN SLICE OBLIQUENESS PER STACK",
        "GESTATIONAL AGE (WEEKS)",
        "OBLIQUENESS (DEG)",
    )
}
