//! Plain line charts and histograms as PNG (the simulator's own font), for
//! a scan's trajectory and a soak run's latency distribution.

use crate::font::{draw_text, text_width};
use crate::preview::RgbImage;

pub const BLUE: [u8; 3] = [40, 110, 220];
pub const ORANGE: [u8; 3] = [235, 130, 30];
pub const GREEN: [u8; 3] = [40, 160, 70];
pub const RED: [u8; 3] = [210, 40, 40];
pub const GREY: [u8; 3] = [150, 150, 150];
pub(crate) const INK: [u8; 3] = [20, 20, 20];
pub(crate) const PAPER: [u8; 3] = [255, 255, 255];
pub(crate) const GRID: [u8; 3] = [225, 225, 225];

/// One line of a panel; `None` leaves a gap.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    pub values: Vec<Option<f64>>,
}

/// One chart: x is the sample index, y the series' values.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub series: Vec<Series>,
    /// A horizontal reference line (value, label), e.g. a budget.
    pub reference: Option<(f64, String)>,
}

const W: usize = 900;
const H: usize = 210;
const LEFT: usize = 70;
const RIGHT: usize = 20;
const TOP: usize = 30;
const BOTTOM: usize = 28;

pub(crate) fn fill(img: &mut RgbImage, c: [u8; 3]) {
    for px in img.data.chunks_exact_mut(3) {
        px.copy_from_slice(&c);
    }
}

pub(crate) fn text(img: &mut RgbImage, s: &str, x: usize, y: usize, c: [u8; 3]) {
    draw_text(s, x, y, 1, |px, py| img.put(px, py, c));
}

/// Bresenham with a 2-pixel pen.
fn line(img: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let (mut x, mut y, mut err) = (x0, y0, dx + dy);
    loop {
        for (ox, oy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            if x + ox >= 0 && y + oy >= 0 {
                img.put((x + ox) as usize, (y + oy) as usize, c);
            }
        }
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

fn hline_dashed(img: &mut RgbImage, x0: usize, x1: usize, y: usize, c: [u8; 3]) {
    for x in (x0..x1).filter(|x| (x / 6) % 2 == 0) {
        img.put(x, y, c);
        img.put(x, y + 1, c);
    }
}

fn vline_dashed(img: &mut RgbImage, x: usize, y0: usize, y1: usize, c: [u8; 3]) {
    for y in (y0..y1).filter(|y| (y / 6) % 2 == 0) {
        img.put(x, y, c);
        img.put(x + 1, y, c);
    }
}

/// A round step (1, 2 or 5 × 10ⁿ) giving about `ticks` intervals over `span`.
pub(crate) fn nice_step(span: f64, ticks: f64) -> f64 {
    let raw = (span / ticks).max(1e-12);
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    mag * if f <= 1.0 {
        1.0
    } else if f <= 2.0 {
        2.0
    } else if f <= 5.0 {
        5.0
    } else {
        10.0
    }
}

pub(crate) fn label(v: f64, step: f64) -> String {
    if step >= 1.0 {
        format!("{v:.0}")
    } else if step >= 0.1 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// The left and bottom axes of a plot area.
fn frame(img: &mut RgbImage, (x0, x1, y0, y1): (usize, usize, usize, usize)) {
    for y in y0..=y1 {
        img.put(x0, y, INK);
    }
    for x in x0..=x1 {
        img.put(x, y1, INK);
    }
}

/// A 4-pixel tick down from row `y` at column `x`, its label centred
/// `label_gap` pixels below the row.
pub(crate) fn x_tick(img: &mut RgbImage, x: usize, y: usize, s: &str, label_gap: usize) {
    for yy in y..y + 4 {
        img.put(x, yy, INK);
    }
    text(
        img,
        s,
        x.saturating_sub(text_width(s, 1) / 2),
        y + label_gap,
        INK,
    );
}

fn draw_panel(img: &mut RgbImage, p: &Panel, y_off: usize) {
    let n = p.series.iter().map(|s| s.values.len()).max().unwrap_or(0);
    let values = p
        .series
        .iter()
        .flat_map(|s| s.values.iter().flatten())
        .copied()
        .chain(p.reference.as_ref().map(|r| r.0))
        .filter(|v| v.is_finite());
    let (lo, hi) = values.fold((0.0f64, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let hi = if hi.is_finite() && hi > lo {
        hi
    } else {
        lo + 1.0
    };
    let step = nice_step(hi - lo, 4.0);
    let (lo, hi) = ((lo / step).floor() * step, (hi / step).ceil() * step);
    let (x0, x1) = (LEFT, W - RIGHT);
    let (y0, y1) = (y_off + TOP, y_off + H - BOTTOM);
    let px = |i: usize| -> i64 {
        if n <= 1 {
            x0 as i64
        } else {
            (x0 as f64 + i as f64 / (n - 1) as f64 * (x1 - x0) as f64).round() as i64
        }
    };
    let py =
        |v: f64| -> i64 { (y1 as f64 - (v - lo) / (hi - lo) * (y1 - y0) as f64).round() as i64 };
    y_grid(img, (x0, x1), (lo, hi, step), py);
    frame(img, (x0, x1, y0, y1));
    let xstep = nice_step(n.max(2) as f64 - 1.0, 8.0).max(1.0) as usize;
    for i in (0..n).step_by(xstep) {
        let s = i.to_string();
        text(
            img,
            &s,
            (px(i) as usize).saturating_sub(text_width(&s, 1) / 2),
            y1 + 6,
            INK,
        );
    }
    text(img, &p.title, x0, y_off + 8, INK);
    let mut lx = x0 + text_width(&p.title, 1) + 24;
    for s in &p.series {
        for x in lx..lx + 16 {
            img.put(x, y_off + 10, s.color);
            img.put(x, y_off + 11, s.color);
        }
        text(img, &s.name, lx + 20, y_off + 8, s.color);
        lx += 20 + text_width(&s.name, 1) + 24;
    }
    if let Some((v, name)) = &p.reference {
        let y = py(*v).max(0) as usize;
        hline_dashed(img, x0, x1, y, RED);
        text(
            img,
            name,
            x1.saturating_sub(text_width(name, 1)),
            y.saturating_sub(10),
            RED,
        );
    }
    for s in &p.series {
        let mut last: Option<(i64, i64)> = None;
        for (i, v) in s.values.iter().enumerate() {
            match v.filter(|v| v.is_finite()) {
                Some(v) => {
                    let pt = (px(i), py(v));
                    match last {
                        Some(l) => line(img, l, pt, s.color),
                        None => line(img, pt, pt, s.color),
                    }
                    // a dot marks each sample
                    for d in [(-1, -1), (2, -1), (-1, 2), (2, 2)] {
                        line(img, pt, (pt.0 + d.0, pt.1 + d.1), s.color);
                    }
                    last = Some(pt);
                }
                None => last = None,
            }
        }
    }
}

/// Panels stacked top to bottom, with a caption line under them.
pub fn panels(ps: &[Panel], caption: &str) -> RgbImage {
    let mut img = RgbImage::new(W, H * ps.len() + 24);
    fill(&mut img, PAPER);
    for (i, p) in ps.iter().enumerate() {
        draw_panel(&mut img, p, i * H);
    }
    text(&mut img, caption, LEFT, H * ps.len() + 6, GREY);
    img
}

/// A histogram of `values` over [0, max(values, marker)] with `bins` bars,
/// a dashed vertical marker (e.g. the latency budget), title and caption.
pub fn histogram(
    values: &[f64],
    bins: usize,
    marker: Option<(f64, &str)>,
    title: &str,
    x_label: &str,
) -> RgbImage {
    let (w, h) = (W, 360);
    let mut img = RgbImage::new(w, h);
    fill(&mut img, PAPER);
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let top = finite
        .iter()
        .copied()
        .chain(marker.map(|m| m.0))
        .fold(0.0f64, f64::max)
        * 1.05;
    let top = if top > 0.0 { top } else { 1.0 };
    let bins = bins.max(1);
    let mut counts = vec![0usize; bins];
    for v in &finite {
        let b = ((v.max(0.0) / top) * bins as f64) as usize;
        counts[b.min(bins - 1)] += 1;
    }
    let peak = counts.iter().copied().max().unwrap_or(0).max(1);
    let (x0, x1, y0, y1) = (LEFT, w - RIGHT, TOP + 10, h - BOTTOM - 10);
    let bar = (x1 - x0) as f64 / bins as f64;
    for (i, &c) in counts.iter().enumerate() {
        let bh = (c as f64 / peak as f64 * (y1 - y0) as f64).round() as usize;
        let xa = x0 + (i as f64 * bar).round() as usize;
        let xb = (x0 + ((i + 1) as f64 * bar).round() as usize).saturating_sub(1);
        for x in xa..xb.max(xa + 1) {
            for y in (y1 - bh)..y1 {
                img.put(x, y, BLUE);
            }
        }
    }
    frame(&mut img, (x0, x1, y0, y1));
    let step = nice_step(top, 8.0);
    let mut t = 0.0;
    while t <= top {
        let x = x0 + (t / top * (x1 - x0) as f64).round() as usize;
        x_tick(&mut img, x, y1, &label(t, step), 6);
        t += step;
    }
    let peak_s = peak.to_string();
    text(
        &mut img,
        &peak_s,
        LEFT.saturating_sub(6 + text_width(&peak_s, 1)),
        y0,
        INK,
    );
    text(&mut img, "0", LEFT - 12, y1 - 3, INK);
    text(&mut img, "COUNT", 4, y0 + 14, INK);
    if let Some((v, name)) = marker {
        let x = x0 + (v / top * (x1 - x0) as f64).round() as usize;
        vline_dashed(&mut img, x, y0, y1, RED);
        let tw = text_width(name, 1);
        let tx = if x + 6 + tw < w {
            x + 6
        } else {
            x.saturating_sub(6 + tw)
        };
        text(&mut img, name, tx, y0, RED);
    }
    draw_text(title, x0, 10, 2, |px, py| img.put(px, py, INK));
    text(
        &mut img,
        x_label,
        x1.saturating_sub(text_width(x_label, 1)),
        h - 14,
        INK,
    );
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_are_round() {
        assert_eq!(nice_step(10.0, 4.0), 5.0);
        assert_eq!(nice_step(1000.0, 8.0), 200.0);
        assert_eq!(nice_step(0.3, 4.0), 0.1);
    }

    #[test]
    fn charts_draw_their_series_and_markers() {
        let p = Panel {
            title: "T".into(),
            series: vec![Series {
                name: "A".into(),
                color: GREEN,
                values: vec![Some(1.0), None, Some(3.0), Some(2.0)],
            }],
            reference: Some((2.5, "REF".into())),
        };
        let img = panels(&[p], "CAPTION");
        let has = |c: [u8; 3]| img.data.chunks_exact(3).any(|px| px == c);
        assert!(has(GREEN) && has(RED));
        let h = histogram(
            &[100.0, 200.0, 250.0, f64::NAN],
            20,
            Some((1000.0, "1 S")),
            "L",
            "MS",
        );
        let has = |c: [u8; 3]| h.data.chunks_exact(3).any(|px| px == c);
        assert!(has(BLUE) && has(RED));
    }
}

/// One group of points of a scatter plot.
#[derive(Debug, Clone)]
pub struct PointSet {
    pub name: String,
    pub color: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

fn axis_range(values: impl Iterator<Item = f64>, from_zero: bool) -> (f64, f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    let (lo, hi) = if lo.is_finite() {
        (if from_zero { lo.min(0.0) } else { lo }, hi)
    } else {
        (0.0, 1.0)
    };
    let hi = if hi > lo { hi } else { lo + 1.0 };
    let step = nice_step(hi - lo, 6.0);
    ((lo / step).floor() * step, (hi / step).ceil() * step, step)
}

/// Horizontal grid lines with their value labels left of the plot, at every
/// `step` from `lo` to `hi`; `py` maps a value to its pixel row.
fn y_grid(
    img: &mut RgbImage,
    (x0, x1): (usize, usize),
    (lo, hi, step): (f64, f64, f64),
    py: impl Fn(f64) -> i64,
) {
    let mut t = lo;
    while t <= hi + step * 1e-6 {
        let y = py(t).max(0) as usize;
        for x in x0..x1 {
            img.put(x, y, GRID);
        }
        let s = label(t, step);
        text(
            img,
            &s,
            x0.saturating_sub(6 + text_width(&s, 1)),
            y.saturating_sub(3),
            INK,
        );
        t += step;
    }
}

/// A scatter plot with labelled axes (the y axis starts at 0) and a legend.
pub fn scatter(sets: &[PointSet], title: &str, x_label: &str, y_label: &str) -> RgbImage {
    let (w, h) = (W, 420);
    let mut img = RgbImage::new(w, h);
    fill(&mut img, PAPER);
    let (x0, x1, y0, y1) = (LEFT + 14, w - RIGHT, TOP + 10, h - BOTTOM - 22);
    let (xlo, xhi, xstep) = axis_range(
        sets.iter().flat_map(|s| s.points.iter().map(|p| p.0)),
        false,
    );
    let (ylo, yhi, ystep) =
        axis_range(sets.iter().flat_map(|s| s.points.iter().map(|p| p.1)), true);
    let px = |x: f64| (x0 as f64 + (x - xlo) / (xhi - xlo) * (x1 - x0) as f64).round() as i64;
    let py = |y: f64| (y1 as f64 - (y - ylo) / (yhi - ylo) * (y1 - y0) as f64).round() as i64;
    y_grid(&mut img, (x0, x1), (ylo, yhi, ystep), py);
    let mut t = xlo;
    while t <= xhi + xstep * 1e-6 {
        x_tick(&mut img, px(t).max(0) as usize, y1, &label(t, xstep), 7);
        t += xstep;
    }
    frame(&mut img, (x0, x1, y0, y1));
    text(
        &mut img,
        x_label,
        (x0 + x1) / 2 - text_width(x_label, 1) / 2,
        y1 + 20,
        INK,
    );
    // The y label stands above the axis (the font has no rotated glyphs).
    text(&mut img, y_label, 8, y0.saturating_sub(14), INK);
    text(&mut img, title, x0, 6, INK);
    let mut lx = x0 + text_width(title, 1) + 30;
    for s in sets {
        for (dx, dy) in disc() {
            img.put((lx as i64 + 4 + dx) as usize, (10 + dy) as usize, s.color);
        }
        text(&mut img, &s.name, lx + 12, 6, s.color);
        lx += 12 + text_width(&s.name, 1) + 24;
        for &(x, y) in &s.points {
            if x.is_finite() && y.is_finite() {
                for (dx, dy) in disc() {
                    let (a, b) = (px(x) + dx, py(y) + dy);
                    if a >= 0 && b >= 0 {
                        img.put(a as usize, b as usize, s.color);
                    }
                }
            }
        }
    }
    img
}

fn disc() -> impl Iterator<Item = (i64, i64)> {
    (-3i64..=3)
        .flat_map(|dx| (-3i64..=3).map(move |dy| (dx, dy)))
        .filter(|(dx, dy)| dx * dx + dy * dy <= 9)
}

/// One line of a [`line_chart`]: points joined in order of x. A point is
/// (x, y, error-bar half length); a `None` y leaves a gap (e.g. every
/// navigator of that point failed).
#[derive(Debug, Clone)]
pub struct Line {
    pub name: String,
    pub color: [u8; 3],
    pub dashed: bool,
    pub points: Vec<(f64, Option<f64>, Option<f64>)>,
}

/// A line chart with numeric x: labelled axes (units in the labels), a
/// legend over the plot, optional named x ticks and a fixed y range.
#[derive(Debug, Clone, Default)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub caption: String,
    /// Tick positions and their labels; empty: round numbers over the data.
    pub x_ticks: Vec<(f64, String)>,
    /// y axis range; `None`: from 0 to the data's (and error bars') top.
    pub y_range: Option<(f64, f64)>,
    pub lines: Vec<Line>,
}

/// Bresenham with a 2-pixel pen, drawn only on alternate 6-pixel runs when dashed.
fn segment(img: &mut RgbImage, a: (i64, i64), b: (i64, i64), c: [u8; 3], dashed: bool) {
    let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
    let (sx, sy) = (
        if a.0 < b.0 { 1 } else { -1 },
        if a.1 < b.1 { 1 } else { -1 },
    );
    let (mut x, mut y, mut err) = (a.0, a.1, dx + dy);
    let mut step = 0usize;
    loop {
        if !dashed || (step / 6).is_multiple_of(2) {
            for (ox, oy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                if x + ox >= 0 && y + oy >= 0 {
                    img.put((x + ox) as usize, (y + oy) as usize, c);
                }
            }
        }
        if x == b.0 && y == b.1 {
            break;
        }
        step += 1;
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

/// Draws a [`LineChart`]. Lines are nudged apart by a few pixels in x so
/// that error bars at the same x stay readable.
pub fn line_chart(chart: &LineChart) -> RgbImage {
    let w = W;
    // legend rows: as many entries per row as fit
    let (x0, x1) = (LEFT + 14, w - RIGHT);
    let mut rows: Vec<Vec<usize>> = vec![Vec::new()];
    let mut lx = x0;
    for (i, l) in chart.lines.iter().enumerate() {
        let wd = 26 + text_width(&l.name, 1) + 18;
        if lx + wd > x1 && !rows.last().is_some_and(|r| r.is_empty()) {
            rows.push(Vec::new());
            lx = x0;
        }
        if let Some(r) = rows.last_mut() {
            r.push(i);
        }
        lx += wd;
    }
    let legend_h = rows.len() * 14;
    let top = 26 + legend_h + 8;
    let h = top + 330 + 60;
    let mut img = RgbImage::new(w, h);
    fill(&mut img, PAPER);
    let (y0, y1) = (top, h - 60);
    let xs = chart
        .lines
        .iter()
        .flat_map(|l| l.points.iter().map(|p| p.0))
        .chain(chart.x_ticks.iter().map(|t| t.0));
    let (xlo, xhi) = xs
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    let (xlo, xhi) = if xlo.is_finite() && xhi > xlo {
        (xlo, xhi)
    } else if xlo.is_finite() {
        (xlo - 1.0, xlo + 1.0)
    } else {
        (0.0, 1.0)
    };
    let pad = (xhi - xlo) * 0.04;
    let (xlo, xhi) = (xlo - pad, xhi + pad);
    let (ylo, yhi, ystep) = match chart.y_range {
        Some((a, b)) if a.is_finite() && b.is_finite() && b > a => (a, b, nice_step(b - a, 6.0)),
        _ => axis_range(
            chart.lines.iter().flat_map(|l| {
                l.points
                    .iter()
                    .filter_map(|p| p.1.map(|y| y + p.2.unwrap_or(0.0).max(0.0)))
            }),
            true,
        ),
    };
    let px = |x: f64| (x0 as f64 + (x - xlo) / (xhi - xlo) * (x1 - x0) as f64).round() as i64;
    let py = |y: f64| {
        let y = y.clamp(ylo, yhi);
        (y1 as f64 - (y - ylo) / (yhi - ylo) * (y1 - y0) as f64).round() as i64
    };
    y_grid(&mut img, (x0, x1), (ylo, yhi, ystep), py);
    let ticks: Vec<(f64, String)> = if chart.x_ticks.is_empty() {
        let step = nice_step(xhi - xlo, 8.0);
        let mut v = Vec::new();
        let mut t = (xlo / step).ceil() * step;
        while t <= xhi {
            // + 0.0 turns a -0 (from ceil of a small negative) into 0
            v.push((t, label(t + 0.0, step)));
            t += step;
        }
        v
    } else {
        chart.x_ticks.clone()
    };
    for (t, s) in &ticks {
        x_tick(&mut img, px(*t).max(0) as usize, y1, s, 7);
    }
    frame(&mut img, (x0, x1, y0, y1));
    text(
        &mut img,
        &chart.x_label,
        (x0 + x1) / 2 - text_width(&chart.x_label, 1) / 2,
        y1 + 22,
        INK,
    );
    text(&mut img, &chart.y_label, 8, y0.saturating_sub(12), INK);
    draw_text(&chart.title, x0, 6, 1, |a, b| img.put(a, b, INK));
    for (r, row) in rows.iter().enumerate() {
        let mut lx = x0;
        let ly = 24 + r * 14;
        for &i in row {
            let l = &chart.lines[i];
            segment(
                &mut img,
                (lx as i64, ly as i64 + 3),
                (lx as i64 + 20, ly as i64 + 3),
                l.color,
                false,
            );
            if l.dashed {
                // a gap in the middle of the legend swatch marks a dashed line
                for x in lx + 8..lx + 13 {
                    for y in ly + 2..ly + 6 {
                        img.put(x, y, PAPER);
                    }
                }
            }
            text(&mut img, &l.name, lx + 26, ly, l.color);
            lx += 26 + text_width(&l.name, 1) + 18;
        }
    }
    let n = chart.lines.len() as f64;
    for (i, l) in chart.lines.iter().enumerate() {
        let nudge = ((i as f64 - (n - 1.0) / 2.0) * 3.0).round() as i64;
        let mut pts: Vec<&(f64, Option<f64>, Option<f64>)> =
            l.points.iter().filter(|p| p.0.is_finite()).collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut last: Option<(i64, i64)> = None;
        for p in pts {
            let Some(y) = p.1.filter(|y| y.is_finite()) else {
                last = None;
                continue;
            };
            let pt = (px(p.0) + nudge, py(y));
            if let Some(e) = p.2.filter(|e| e.is_finite() && *e > 0.0) {
                let (a, b) = (py(y - e), py(y + e));
                for yy in b.min(a)..=b.max(a) {
                    if yy >= 0 && pt.0 >= 0 {
                        img.put(pt.0 as usize, yy as usize, l.color);
                    }
                }
                for cap in [a, b] {
                    for xx in pt.0 - 3..=pt.0 + 3 {
                        if xx >= 0 && cap >= 0 {
                            img.put(xx as usize, cap as usize, l.color);
                        }
                    }
                }
            }
            if let Some(prev) = last {
                segment(&mut img, prev, pt, l.color, l.dashed);
            }
            for (dx, dy) in disc() {
                let (a, b) = (pt.0 + dx, pt.1 + dy);
                if a >= 0 && b >= 0 {
                    img.put(a as usize, b as usize, l.color);
                }
            }
            last = Some(pt);
        }
    }
    text(&mut img, &chart.caption, x0, h - 14, GREY);
    img
}

#[cfg(test)]
mod line_chart_tests {
    use super::*;

    #[test]
    fn line_chart_draws_lines_legend_and_gaps() {
        let chart = LineChart {
            title: "T".into(),
            x_label: "X (MM)".into(),
            y_label: "Y (°)".into(),
            caption: "C".into(),
            x_ticks: vec![(3.0, "3".into()), (8.0, "8".into())],
            y_range: None,
            lines: vec![
                Line {
                    name: "A".into(),
                    color: GREEN,
                    dashed: false,
                    points: vec![
                        (3.0, Some(10.0), Some(2.0)),
                        (5.0, None, None),
                        (8.0, Some(30.0), None),
                    ],
                },
                Line {
                    name: "B".into(),
                    color: ORANGE,
                    dashed: true,
                    points: vec![(3.0, Some(5.0), None), (8.0, Some(6.0), None)],
                },
            ],
        };
        let img = line_chart(&chart);
        let count = |c: [u8; 3]| img.data.chunks_exact(3).filter(|px| *px == c).count();
        assert!(count(GREEN) > 50 && count(ORANGE) > 50);
        // no line for an empty chart, but no panic either
        let empty = line_chart(&LineChart::default());
        assert!(!empty.data.chunks_exact(3).any(|px| px == GREEN));
    }
}
