//! Pictures of the slice-prescription study: coverage maps (E(3)-Pose beside
//! motion-blind) and obliqueness against gestational age, drawn with
//! plotters ([`crate::chart`]).

use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::SimError;
use crate::chart::{
    AXIS_PX, Area, BLUE, Drawn, GREY, INK, LegendEntry, ORANGE, PANEL_TITLE_PX, PointSet, Swatch,
    TICK_PX, TITLE_PX, WIDTH, bold_style, legend_column, render, rgb, scatter, text_style,
    tick_label,
};
use crate::preview::RgbImage;
use crate::study::{BRAIN_GRID_MM, CoverageMap, ReacquisitionScore, StackResult};

/// Brain voxels with no coverage at all.
const ZERO_COVERAGE: [u8; 3] = [220, 30, 30];
/// Grid voxels outside the brain.
const OUTSIDE_BRAIN: [u8; 3] = [200, 200, 200];

const AXIS_NAMES: [&str; 3] = [
    "x head (mm, left → right)",
    "y head (mm, posterior → anterior)",
    "z head (mm, inferior → superior)",
];

/// Layout of a coverage map (pixels).
const TITLE_H: usize = 48;
const HEADING_H: usize = 34;
const Y_AREA: usize = 96;
const X_AREA: usize = 62;
const PANEL_GAP: usize = 40;
const KEY_H: usize = 160;
/// Most pixels one map panel's plot may take.
const MAX_PLOT_W: usize = 470;
const MAX_PLOT_H: usize = 520;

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

/// One map panel: the voxels of `values` on the cut, mm axes.
#[allow(clippy::too_many_arguments)]
fn map_panel(
    area: &Area<'_>,
    heading: &str,
    (ha, va): (usize, usize),
    origin: (f64, f64),
    (nw, nh): (usize, usize),
    cell: &dyn Fn(usize, usize) -> [u8; 3],
) -> Drawn {
    let plot_w = area.dim_in_pixel().0 as i32 - Y_AREA as i32;
    area.draw_text(
        heading,
        &bold_style(PANEL_TITLE_PX, INK).pos(Pos::new(HPos::Center, VPos::Top)),
        (Y_AREA as i32 + plot_w / 2, 10),
    )?;
    let (_, body) = area.split_vertically(HEADING_H as i32);
    let half = BRAIN_GRID_MM / 2.0;
    let x = (origin.0 - half)..(origin.0 + (nw as f64 - 1.0) * BRAIN_GRID_MM + half);
    let y = (origin.1 - half)..(origin.1 + (nh as f64 - 1.0) * BRAIN_GRID_MM + half);
    let mut chart = ChartBuilder::on(&body)
        .x_label_area_size(X_AREA as u32)
        .y_label_area_size(Y_AREA as u32)
        .build_cartesian_2d(x, y)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|v| tick_label(*v))
        .y_label_formatter(&|v| tick_label(*v))
        .label_style(text_style(TICK_PX, INK))
        .axis_desc_style(text_style(AXIS_PX, INK))
        .x_desc(AXIS_NAMES[ha])
        .y_desc(AXIS_NAMES[va])
        .draw()?;
    chart.draw_series(
        (0..nw)
            .flat_map(|u| (0..nh).map(move |v| (u, v)))
            .map(|(u, v)| {
                let (cx, cy) = (
                    origin.0 + u as f64 * BRAIN_GRID_MM,
                    origin.1 + v as f64 * BRAIN_GRID_MM,
                );
                Rectangle::new(
                    [(cx - half, cy - half), (cx + half, cy + half)],
                    rgb(cell(u, v)).filled(),
                )
            }),
    )?;
    Ok(())
}

/// The colour bar of the summed PSF over [0, peak] and the two special colours.
fn key(area: &Area<'_>, peak: f64) -> Drawn {
    let (bar, rest) = area.split_horizontally(Y_AREA as i32 + 420);
    let mut chart = ChartBuilder::on(&bar)
        .margin_top(52)
        .margin_right(20)
        .x_label_area_size(56)
        .y_label_area_size(Y_AREA as u32)
        .build_cartesian_2d(0.0..peak, 0.0..1.0)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .disable_y_axis()
        .x_labels(6)
        .x_label_formatter(&|v| tick_label(*v))
        .label_style(text_style(TICK_PX, INK))
        .axis_desc_style(text_style(AXIS_PX, INK))
        .x_desc("summed slice PSF (one slice peaks at 1)")
        .draw()?;
    let steps = 200;
    chart.draw_series((0..steps).map(|i| {
        let (a, b) = (
            peak * i as f64 / steps as f64,
            peak * (i + 1) as f64 / steps as f64,
        );
        Rectangle::new(
            [(a, 0.0), (b, 1.0)],
            ViridisRGB::get_color_normalized(0.5 * (a + b), 0.0, peak).filled(),
        )
    }))?;
    bar.draw_text(
        "Colour: coverage of a brain voxel",
        &bold_style(AXIS_PX, INK),
        (Y_AREA as i32, 26),
    )?;
    legend_column(
        &rest,
        &[
            LegendEntry {
                name: "no coverage (brain voxel)".into(),
                color: ZERO_COVERAGE,
                swatch: Swatch::Square,
            },
            LegendEntry {
                name: "outside the brain".into(),
                color: OUTSIDE_BRAIN,
                swatch: Swatch::Square,
            },
        ],
        (10, 44),
    )
}

/// E(3)-Pose and motion-blind coverage on one mid-plane of the brain, with
/// mm axes, a colour bar of the summed PSF and the two special colours.
pub fn coverage_map_png(map: &CoverageMap, result: &StackResult) -> Result<RgbImage, SimError> {
    let (f, ha, va) = view_axes(map);
    let g = &map.grid;
    let fixed = g.dims[f] / 2;
    let (nw, nh) = (g.dims[ha].max(1), g.dims[va].max(1));
    // Square voxels, whole pixels each.
    let zoom = (MAX_PLOT_W / nw).min(MAX_PLOT_H / nh).max(1);
    let (pw, ph) = (nw * zoom, nh * zoom);
    let panel_w = Y_AREA + pw;
    let panel_h = HEADING_H + ph + X_AREA;
    let width = (2 * panel_w + PANEL_GAP + 40).max(WIDTH);
    let height = TITLE_H + panel_h + KEY_H;
    let at = |u: usize, v: usize| {
        let mut idx = [0usize; 3];
        idx[f] = fixed;
        idx[ha] = u;
        idx[va] = v;
        (idx[0] * g.dims[1] + idx[1]) * g.dims[2] + idx[2]
    };
    let cells = g.dims[ha] * g.dims[va];
    let peak = (0..g.dims[ha])
        .flat_map(|u| (0..g.dims[va]).map(move |v| (u, v)))
        .map(|(u, v)| map.e3pose[at(u, v)].max(map.blind[at(u, v)]))
        .fold(0.0f64, f64::max);
    let peak = if peak > 0.0 { peak } else { 1.0 };
    let fixed_mm = g.origin[f] + fixed as f64 * BRAIN_GRID_MM;
    let title = format!(
        "Stack {} ({}, GA {:.1} weeks, seed {}): head-frame cut at {} = {} mm",
        result.index,
        result.orientation,
        result.ga_weeks,
        result.seed,
        ["x", "y", "z"][f],
        tick_label(fixed_mm)
    );
    render(width, height, |root| {
        root.draw_text(&title, &bold_style(TITLE_PX, INK), (20, 12))?;
        let (_, body) = root.split_vertically(TITLE_H as i32);
        let (maps, key_area) = body.split_vertically(panel_h as i32);
        let left_pad = (width - (2 * panel_w + PANEL_GAP)) / 2;
        for (panel, (name, values, gap_frac)) in [
            ("E(3)-Pose", &map.e3pose, result.e3pose.coverage_gap),
            ("Motion-blind", &map.blind, result.motion_blind.coverage_gap),
        ]
        .into_iter()
        .enumerate()
        {
            let x0 = (left_pad + panel * (panel_w + PANEL_GAP)) as i32;
            let (_, right) = maps.split_horizontally(x0);
            let (area, _) = right.split_horizontally(panel_w as i32);
            let cell = |u: usize, v: usize| {
                let i = at(u, v);
                if cells == 0 || !g.inside[i] {
                    OUTSIDE_BRAIN
                } else if values[i] <= 0.0 {
                    ZERO_COVERAGE
                } else {
                    let c = ViridisRGB::get_color_normalized(values[i], 0.0, peak);
                    [c.0, c.1, c.2]
                }
            };
            map_panel(
                &area,
                &format!("{name}: gap {:.1} % of the brain", 100.0 * gap_frac),
                (ha, va),
                (g.origin[ha], g.origin[va]),
                (g.dims[ha], g.dims[va]),
                &cell,
            )?;
        }
        let (_, key_area) = key_area.split_horizontally(left_pad as i32);
        key(&key_area, peak)
    })
}

/// Mean obliqueness per stack against gestational age, both ways.
pub fn obliqueness_scatter_png(stacks: &[StackResult]) -> Result<RgbImage, SimError> {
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
            set("E(3)-Pose", BLUE, |s| s.e3pose.obliqueness_deg),
            set("Motion-blind", ORANGE, |s| s.motion_blind.obliqueness_deg),
        ],
        "Mean slice obliqueness per stack against gestational age",
        "gestational age (weeks)",
        "mean slice obliqueness (°)",
    )
}

/// Per stack: the coverage gap each re-acquisition rule closed (percentage
/// points) against the gap the stack left; None without re-acquisition.
pub fn reacquisition_png(stacks: &[StackResult]) -> Result<Option<RgbImage>, SimError> {
    let scores: Vec<&ReacquisitionScore> = stacks
        .iter()
        .filter_map(|s| s.arms.first()?.reacquisition.as_ref())
        .collect();
    if scores.is_empty() {
        return Ok(None);
    }
    let set = |name: &str, color, after: fn(&ReacquisitionScore) -> f64| PointSet {
        name: name.into(),
        color,
        points: scores
            .iter()
            .map(|r| (100.0 * r.gap_none, 100.0 * (r.gap_none - after(r))))
            .collect(),
    };
    scatter(
        &[
            set("server list", BLUE, |r| r.gap_listed),
            set("worst motion", ORANGE, |r| r.gap_worst_motion),
            set("random", GREY, |r| r.gap_random),
        ],
        &format!(
            "Coverage gap closed by re-acquiring {} slices per stack",
            scores[0].count
        ),
        "coverage gap after the stack (% of the brain)",
        "gap closed by the re-acquired slices (percentage points)",
    )
    .map(Some)
}
