//! Charts as PNG, drawn with plotters' bitmap backend in DejaVu Sans: a
//! scan's trajectory panels, a soak run's latency histogram, scatter plots
//! and line charts with error bars. [`crate::study_chart`] draws the
//! coverage maps with the same helpers, [`crate::preview`] its captions.
//!
//! The font bytes come compiled in (the `dejavu` crate) and plotters reads
//! them through `ab_glyph`, so drawing needs no system font library.
//! Every chart is rendered into an [`RgbImage`] (written with
//! [`RgbImage::write_png`]); legends sit outside the plotting area, so they
//! never hide data.

use std::error::Error;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::SimError;
use crate::preview::RgbImage;

pub const BLUE: [u8; 3] = [31, 119, 180];
pub const ORANGE: [u8; 3] = [230, 115, 0];
pub const GREEN: [u8; 3] = [44, 160, 44];
pub const RED: [u8; 3] = [214, 39, 40];
pub const GREY: [u8; 3] = [127, 127, 127];
pub(crate) const INK: [u8; 3] = [25, 25, 25];
const CAPTION_INK: [u8; 3] = [90, 90, 90];
const GRID: [u8; 3] = [225, 225, 225];

/// Width of every chart (pixels).
pub const WIDTH: usize = 1200;

/// Pixel heights of the text.
pub(crate) const TITLE_PX: f64 = 26.0;
pub(crate) const PANEL_TITLE_PX: f64 = 21.0;
pub(crate) const AXIS_PX: f64 = 19.0;
pub(crate) const TICK_PX: f64 = 16.0;
pub(crate) const LEGEND_PX: f64 = 17.0;
pub(crate) const CAPTION_PX: f64 = 15.0;

/// The family name the embedded fonts are registered under.
const FAMILY: &str = "sans-serif";

pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
pub(crate) type Drawn = Result<(), Box<dyn Error>>;

/// Registers DejaVu Sans (regular and bold) with plotters, once.
fn fonts() -> Result<(), SimError> {
    static LOADED: OnceLock<bool> = OnceLock::new();
    let ok = *LOADED.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, dejavu::sans::regular()).is_ok()
            && plotters::style::register_font(FAMILY, FontStyle::Bold, dejavu::sans::bold()).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(SimError::Chart(
            "the embedded DejaVu Sans font did not load".into(),
        ))
    }
}

pub(crate) fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// Text `px` pixels high in `color`, anchored at its top left.
pub(crate) fn text_style(px: f64, color: [u8; 3]) -> TextStyle<'static> {
    TextStyle {
        font: (FAMILY, px).into_font(),
        color: rgb(color).to_backend_color(),
        pos: Pos::new(HPos::Left, VPos::Top),
    }
}

/// Bold text, anchored at its top left.
pub(crate) fn bold_style(px: f64, color: [u8; 3]) -> TextStyle<'static> {
    TextStyle {
        font: (FAMILY, px, FontStyle::Bold).into_font(),
        color: rgb(color).to_backend_color(),
        pos: Pos::new(HPos::Left, VPos::Top),
    }
}

/// Width in pixels of `s` in the regular font at `px`.
pub(crate) fn text_width(s: &str, px: f64) -> Result<usize, SimError> {
    fonts()?;
    let (w, _) = (FAMILY, px)
        .into_font()
        .box_size(s)
        .map_err(|e| SimError::Chart(format!("measuring text: {e}")))?;
    Ok(w as usize)
}

/// Draws on a white `width` × `height` picture.
pub(crate) fn render(
    width: usize,
    height: usize,
    draw: impl FnOnce(&Area<'_>) -> Drawn,
) -> Result<RgbImage, SimError> {
    let mut img = RgbImage::new(width, height);
    img.data.fill(255);
    draw_on(&mut img, draw)?;
    Ok(img)
}

/// Draws over an existing picture (e.g. captions on a montage).
pub(crate) fn draw_on(
    img: &mut RgbImage,
    draw: impl FnOnce(&Area<'_>) -> Drawn,
) -> Result<(), SimError> {
    fonts()?;
    let (w, h) = (img.width as u32, img.height as u32);
    let root = BitMapBackend::with_buffer(&mut img.data, (w, h)).into_drawing_area();
    draw(&root).map_err(|e| SimError::Chart(e.to_string()))?;
    root.present().map_err(|e| SimError::Chart(e.to_string()))?;
    Ok(())
}

/// Height of the band [`titled`] takes.
pub(crate) const TITLE_H: i32 = 54;

/// Draws `title` centred in a band at the top of `area`; returns the rest.
/// (Plotters' ab_glyph text sits about a quarter of its size above a
/// top anchor, so the band leaves room above the glyphs.)
pub(crate) fn titled<'a>(area: &Area<'a>, title: &str) -> Result<Area<'a>, Box<dyn Error>> {
    let w = area.dim_in_pixel().0 as i32;
    area.draw_text(
        title,
        &bold_style(TITLE_PX, INK).pos(Pos::new(HPos::Center, VPos::Top)),
        (w / 2, 16),
    )?;
    Ok(area.split_vertically(TITLE_H).1)
}

/// Tick labels: integers without decimals, others with as few as needed.
pub(crate) fn tick_label(v: f64) -> String {
    let v = v + 0.0; // no "-0"
    if (v - v.round()).abs() < 1e-9 {
        format!("{v:.0}")
    } else if (v * 10.0 - (v * 10.0).round()).abs() < 1e-6 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

/// Plotters' own round tick positions over [lo, hi], at most about `n`.
fn round_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    RangedCoordf64::from(lo..hi).key_points(n)
}

/// An f64 axis with its ticks (and grid lines) at given values (plotters'
/// `WithKeyPoints` gives an f64 axis no label formatter).
#[derive(Debug, Clone)]
pub(crate) struct Ticked {
    range: std::ops::Range<f64>,
    ticks: Vec<f64>,
}

impl Ticked {
    pub(crate) fn new(lo: f64, hi: f64, ticks: Vec<f64>) -> Self {
        Ticked {
            range: lo..hi,
            ticks,
        }
    }
}

impl Ranged for Ticked {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        RangedCoordf64::from(self.range.clone()).map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.range.clone()
    }
}

/// A legend entry's swatch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Swatch {
    /// A line (dashed or not) with a dot in the middle.
    Line { dashed: bool, dot: bool },
    /// A dot only.
    Dot,
    /// A filled square.
    Square,
}

#[derive(Debug, Clone)]
pub(crate) struct LegendEntry {
    pub name: String,
    pub color: [u8; 3],
    pub swatch: Swatch,
}

const SWATCH_W: i32 = 40;
const LEGEND_ROW: i32 = 26;

/// Draws a swatch centred vertically on `y`, from `x` to `x + SWATCH_W`.
fn swatch(area: &Area<'_>, e: &LegendEntry, x: i32, y: i32) -> Drawn {
    let c = rgb(e.color);
    match e.swatch {
        Swatch::Line { dashed, dot } => {
            if dashed {
                for k in 0..3 {
                    let a = x + k * 15;
                    area.draw(&PathElement::new(
                        vec![(a, y), ((a + 9).min(x + SWATCH_W), y)],
                        c.stroke_width(3),
                    ))?;
                }
            } else {
                area.draw(&PathElement::new(
                    vec![(x, y), (x + SWATCH_W, y)],
                    c.stroke_width(3),
                ))?;
            }
            if dot {
                area.draw(&Circle::new((x + SWATCH_W / 2, y), 5, c.filled()))?;
            }
        }
        Swatch::Dot => area.draw(&Circle::new((x + SWATCH_W / 2, y), 6, c.filled()))?,
        Swatch::Square => {
            area.draw(&Rectangle::new(
                [(x + 8, y - 10), (x + 30, y + 10)],
                c.filled(),
            ))?;
            area.draw(&Rectangle::new(
                [(x + 8, y - 10), (x + 30, y + 10)],
                rgb(INK).stroke_width(1),
            ))?;
        }
    }
    Ok(())
}

/// Legend entries laid out in rows across `width` pixels: the entries of
/// each row (as many as fit).
fn legend_rows(entries: &[LegendEntry], width: usize) -> Result<Vec<Vec<usize>>, SimError> {
    let mut rows: Vec<Vec<usize>> = vec![Vec::new()];
    let mut x = 0usize;
    for (i, e) in entries.iter().enumerate() {
        let w = SWATCH_W as usize + 10 + text_width(&e.name, LEGEND_PX)? + 30;
        if x + w > width && rows.last().is_some_and(|r| !r.is_empty()) {
            rows.push(Vec::new());
            x = 0;
        }
        if let Some(r) = rows.last_mut() {
            r.push(i);
        }
        x += w;
    }
    Ok(rows)
}

/// Draws entries in the rows of [`legend_rows`], starting at (`x`, `y`).
fn draw_legend_rows(
    area: &Area<'_>,
    entries: &[LegendEntry],
    rows: &[Vec<usize>],
    (x0, y0): (i32, i32),
) -> Drawn {
    let style = text_style(LEGEND_PX, INK);
    for (r, row) in rows.iter().enumerate() {
        let y = y0 + r as i32 * LEGEND_ROW + LEGEND_ROW / 2;
        let mut x = x0;
        for &i in row {
            let e = &entries[i];
            swatch(area, e, x, y)?;
            area.draw_text(
                &e.name,
                &style.pos(Pos::new(HPos::Left, VPos::Center)),
                (x + SWATCH_W + 10, y),
            )?;
            x += SWATCH_W + 10 + text_width(&e.name, LEGEND_PX)? as i32 + 30;
        }
    }
    Ok(())
}

/// A legend stacked top to bottom from (`x`, `y`).
pub(crate) fn legend_column(area: &Area<'_>, entries: &[LegendEntry], (x, y): (i32, i32)) -> Drawn {
    let rows: Vec<Vec<usize>> = (0..entries.len()).map(|i| vec![i]).collect();
    draw_legend_rows(area, entries, &rows, (x, y))
}

/// `v` padded by `pad` of its span on each side (a unit span when it has none).
fn padded((lo, hi): (f64, f64), pad: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    if hi > lo {
        let p = (hi - lo) * pad;
        (lo - p, hi + p)
    } else {
        (lo - 1.0, hi + 1.0)
    }
}

fn extent(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        })
}

/// A y range over `values` with 5 % headroom, from 0 when all are positive.
fn y_extent(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = extent(values);
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let lo = lo.min(0.0);
    let hi = if hi > lo { hi } else { lo + 1.0 };
    let span = hi - lo;
    (
        if lo < 0.0 { lo - 0.05 * span } else { lo },
        hi + 0.05 * span,
    )
}

/// One line of a panel; `None` leaves a gap.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    pub values: Vec<Option<f64>>,
}

/// One chart of [`panels`]: x is the sample index, y the series' values.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    /// The y axis: quantity and unit, e.g. "angle (°)".
    pub y_label: String,
    pub series: Vec<Series>,
    /// A horizontal reference line (value, legend name), e.g. a budget.
    pub reference: Option<(f64, String)>,
}

const PANEL_H: usize = 290;
const LEGEND_COLUMN_W: i32 = 230;

/// Consecutive runs of finite values of a series, as (index, value).
fn runs(values: &[Option<f64>]) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur = Vec::new();
    for (i, v) in values.iter().enumerate() {
        match v.filter(|v| v.is_finite()) {
            Some(v) => cur.push((i as f64, v)),
            None => {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            }
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

fn draw_panel(area: &Area<'_>, p: &Panel, x_label: &str) -> Drawn {
    let n = p.series.iter().map(|s| s.values.len()).max().unwrap_or(0);
    let (plot, side) = area.split_horizontally(area.dim_in_pixel().0 as i32 - LEGEND_COLUMN_W);
    let (ylo, yhi) = y_extent(
        p.series
            .iter()
            .flat_map(|s| s.values.iter().flatten().copied())
            .chain(p.reference.as_ref().map(|r| r.0)),
    );
    let xhi = (n.max(2) - 1) as f64;
    let mut chart = ChartBuilder::on(&plot)
        .caption(&p.title, bold_style(PANEL_TITLE_PX, INK))
        .margin_top(14)
        .margin_left(16)
        .margin_right(16)
        .x_label_area_size(52)
        .y_label_area_size(86)
        .build_cartesian_2d(-0.5..xhi + 0.5, ylo..yhi)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(TRANSPARENT)
        .bold_line_style(rgb(GRID))
        .x_labels(12)
        .y_labels(6)
        .x_label_formatter(&|v| tick_label(*v))
        .y_label_formatter(&|v| tick_label(*v))
        .label_style(text_style(TICK_PX, INK))
        .axis_desc_style(text_style(AXIS_PX, INK))
        .x_desc(x_label)
        .y_desc(&p.y_label)
        .draw()?;
    let mut legend = Vec::new();
    if let Some((v, name)) = &p.reference {
        chart.draw_series(DashedLineSeries::new(
            [(-0.5, *v), (xhi + 0.5, *v)],
            10,
            6,
            rgb(RED).stroke_width(2),
        ))?;
        legend.push(LegendEntry {
            name: name.clone(),
            color: RED,
            swatch: Swatch::Line {
                dashed: true,
                dot: false,
            },
        });
    }
    for s in &p.series {
        let c = rgb(s.color);
        for run in runs(&s.values) {
            chart.draw_series(LineSeries::new(run.iter().copied(), c.stroke_width(2)))?;
            chart.draw_series(run.iter().map(|&pt| Circle::new(pt, 4, c.filled())))?;
        }
        legend.push(LegendEntry {
            name: s.name.clone(),
            color: s.color,
            swatch: Swatch::Line {
                dashed: false,
                dot: true,
            },
        });
    }
    legend_column(&side, &legend, (6, 40))
}

/// Panels stacked top to bottom (x: the sample index, named `x_label`),
/// with a caption line under them.
pub fn panels(ps: &[Panel], x_label: &str, caption: &str) -> Result<RgbImage, SimError> {
    let caption_h = 34;
    render(WIDTH, PANEL_H * ps.len().max(1) + caption_h, |root| {
        let (body, foot) = root.split_vertically((PANEL_H * ps.len().max(1)) as i32);
        for (area, p) in body.split_evenly((ps.len().max(1), 1)).iter().zip(ps) {
            draw_panel(area, p, x_label)?;
        }
        foot.draw_text(caption, &text_style(CAPTION_PX, CAPTION_INK), (16, 8))?;
        Ok(())
    })
}

/// A histogram of `values` (called `name` in the legend) over
/// [0, max(values, marker) + 5 %] with `bins` bars and a dashed vertical
/// marker (e.g. the latency budget). `x_label` names the values and their
/// unit; the y axis counts per bin.
pub fn histogram(
    values: &[f64],
    name: &str,
    bins: usize,
    marker: Option<(f64, &str)>,
    title: &str,
    x_label: &str,
) -> Result<RgbImage, SimError> {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    let top = finite
        .iter()
        .copied()
        .chain(marker.map(|m| m.0))
        .fold(0.0f64, f64::max)
        * 1.05;
    let top = if top > 0.0 { top } else { 1.0 };
    let bins = bins.max(1);
    let width = top / bins as f64;
    let mut counts = vec![0usize; bins];
    for v in &finite {
        let b = (v.max(0.0) / width) as usize;
        counts[b.min(bins - 1)] += 1;
    }
    let peak = counts.iter().copied().max().unwrap_or(0).max(1);
    render(WIDTH, 700, |root| {
        let root = titled(root, title)?;
        let (plot, side) = root.split_horizontally(WIDTH as i32 - LEGEND_COLUMN_W - 20);
        let mut chart = ChartBuilder::on(&plot)
            .margin(16)
            .x_label_area_size(56)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..top, 0.0..peak as f64 * 1.08)?;
        let y_desc = format!("count per {} bin", with_unit(width, x_label));
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(TRANSPARENT)
            .bold_line_style(rgb(GRID))
            .x_labels(12)
            .y_labels(8)
            .x_label_formatter(&|v| tick_label(*v))
            .y_label_formatter(&|v| tick_label(*v))
            .label_style(text_style(TICK_PX, INK))
            .axis_desc_style(text_style(AXIS_PX, INK))
            .x_desc(x_label)
            .y_desc(y_desc)
            .draw()?;
        let bar = rgb(BLUE);
        chart.draw_series(
            counts
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0)
                .map(|(i, &c)| {
                    let mut r = Rectangle::new(
                        [(i as f64 * width, 0.0), ((i + 1) as f64 * width, c as f64)],
                        bar.filled(),
                    );
                    r.set_margin(0, 0, 0, 1);
                    r
                }),
        )?;
        let mut legend = vec![LegendEntry {
            name: format!("{name} (n = {})", finite.len()),
            color: BLUE,
            swatch: Swatch::Square,
        }];
        if let Some((v, name)) = marker {
            chart.draw_series(DashedLineSeries::new(
                [(v, 0.0), (v, peak as f64 * 1.08)],
                10,
                6,
                rgb(RED).stroke_width(2),
            ))?;
            legend.push(LegendEntry {
                name: name.to_string(),
                color: RED,
                swatch: Swatch::Line {
                    dashed: true,
                    dot: false,
                },
            });
        }
        legend_column(&side, &legend, (6, 30))
    })
}

/// "12.5 ms" from a bin width and an axis label ending in "(unit)".
fn with_unit(width: f64, x_label: &str) -> String {
    let unit = x_label
        .rsplit_once('(')
        .and_then(|(_, u)| u.strip_suffix(')'))
        .unwrap_or("");
    let w = if width >= 10.0 {
        format!("{width:.0}")
    } else {
        format!("{width:.2}")
    };
    if unit.is_empty() {
        w
    } else {
        format!("{w} {unit}")
    }
}

/// One group of points of a scatter plot.
#[derive(Debug, Clone)]
pub struct PointSet {
    pub name: String,
    pub color: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

/// A scatter plot with labelled axes (units in the labels; the y axis
/// starts at 0) and a legend beside it.
pub fn scatter(
    sets: &[PointSet],
    title: &str,
    x_label: &str,
    y_label: &str,
) -> Result<RgbImage, SimError> {
    let (xlo, xhi) = padded(
        extent(sets.iter().flat_map(|s| s.points.iter().map(|p| p.0))),
        0.04,
    );
    let (ylo, yhi) = y_extent(sets.iter().flat_map(|s| s.points.iter().map(|p| p.1)));
    render(WIDTH, 800, |root| {
        let root = titled(root, title)?;
        let (plot, side) = root.split_horizontally(WIDTH as i32 - LEGEND_COLUMN_W);
        let mut chart = ChartBuilder::on(&plot)
            .margin(16)
            .x_label_area_size(56)
            .y_label_area_size(86)
            .build_cartesian_2d(xlo..xhi, ylo..yhi)?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .bold_line_style(rgb(GRID))
            .x_labels(12)
            .y_labels(10)
            .x_label_formatter(&|v| tick_label(*v))
            .y_label_formatter(&|v| tick_label(*v))
            .label_style(text_style(TICK_PX, INK))
            .axis_desc_style(text_style(AXIS_PX, INK))
            .x_desc(x_label)
            .y_desc(y_label)
            .draw()?;
        let mut legend = Vec::new();
        for s in sets {
            let c = rgb(s.color);
            chart.draw_series(
                s.points
                    .iter()
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .map(|&p| Circle::new(p, 6, c.mix(0.85).filled())),
            )?;
            legend.push(LegendEntry {
                name: format!("{} (n = {})", s.name, s.points.len()),
                color: s.color,
                swatch: Swatch::Dot,
            });
        }
        legend_column(&side, &legend, (6, 30))
    })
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
/// legend under the plot, optional named x ticks and a fixed y range.
#[derive(Debug, Clone, Default)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Under the legend; one line per `\n`.
    pub caption: String,
    /// Tick positions and their labels; empty: round numbers over the data.
    pub x_ticks: Vec<(f64, String)>,
    /// y axis range; `None`: from 0 to the data's (and error bars') top.
    pub y_range: Option<(f64, f64)>,
    /// y ticks at the multiples of this step; `None`: round numbers.
    pub y_step: Option<f64>,
    pub lines: Vec<Line>,
}

/// Draws a [`LineChart`]. Lines are nudged apart a little in x so that
/// error bars at the same x stay readable; error bars are clipped to the
/// y range.
pub fn line_chart(c: &LineChart) -> Result<RgbImage, SimError> {
    let entries: Vec<LegendEntry> = c
        .lines
        .iter()
        .map(|l| LegendEntry {
            name: l.name.clone(),
            color: l.color,
            swatch: Swatch::Line {
                dashed: l.dashed,
                dot: true,
            },
        })
        .collect();
    let rows = if entries.is_empty() {
        Vec::new()
    } else {
        legend_rows(&entries, WIDTH - 120)?
    };
    let caption_lines: Vec<&str> = c.caption.lines().collect();
    let legend_h = rows.len() * LEGEND_ROW as usize + 16;
    let caption_h = caption_lines.len() * 22 + 12;
    let plot_h = 640;
    let height = plot_h + legend_h + caption_h;
    let (xlo, xhi) = padded(
        extent(
            c.lines
                .iter()
                .flat_map(|l| l.points.iter().map(|p| p.0))
                .chain(c.x_ticks.iter().map(|t| t.0)),
        ),
        0.04,
    );
    let (ylo, yhi) = match c.y_range {
        Some((a, b)) if a.is_finite() && b.is_finite() && b > a => (a, b),
        _ => y_extent(c.lines.iter().flat_map(|l| {
            l.points
                .iter()
                .filter_map(|p| p.1.map(|y| y + p.2.unwrap_or(0.0).max(0.0)))
        })),
    };
    let y_ticks: Vec<f64> = match c.y_step {
        Some(s) if s > 0.0 && s.is_finite() => {
            let mut t = (ylo / s).ceil() * s;
            let mut v = Vec::new();
            while t <= yhi + 1e-9 * s && v.len() < 100 {
                v.push(t);
                t += s;
            }
            v
        }
        _ => Vec::new(),
    };
    render(WIDTH, height, |root| {
        let (top, bottom) = root.split_vertically(plot_h as i32);
        let top = titled(&top, &c.title)?;
        let named: Vec<(f64, String)> = c.x_ticks.clone();
        let label_x = |v: &f64| {
            named
                .iter()
                .find(|t| (t.0 - v).abs() < 1e-9 * (1.0 + v.abs()))
                .map_or_else(|| tick_label(*v), |t| t.1.clone())
        };
        let x_keys = if named.is_empty() {
            round_ticks(xlo, xhi, 12)
        } else {
            named.iter().map(|t| t.0).collect()
        };
        let y_keys = if y_ticks.is_empty() {
            round_ticks(ylo, yhi, 10)
        } else {
            y_ticks.clone()
        };
        let mut chart = ChartBuilder::on(&top)
            .margin(16)
            .margin_right(30)
            .x_label_area_size(56)
            .y_label_area_size(86)
            .build_cartesian_2d(Ticked::new(xlo, xhi, x_keys), Ticked::new(ylo, yhi, y_keys))?;
        chart
            .configure_mesh()
            .light_line_style(TRANSPARENT)
            .bold_line_style(rgb(GRID))
            .disable_x_mesh()
            .x_label_formatter(&label_x)
            .y_label_formatter(&|v| tick_label(*v))
            .label_style(text_style(TICK_PX, INK))
            .axis_desc_style(text_style(AXIS_PX, INK))
            .x_desc(&c.x_label)
            .y_desc(&c.y_label)
            .draw()?;
        let n = c.lines.len() as f64;
        let nudge_step = (xhi - xlo) * 0.005;
        let clamp = |y: f64| y.clamp(ylo, yhi);
        for (i, l) in c.lines.iter().enumerate() {
            let colour = rgb(l.color);
            let nudge = (i as f64 - (n - 1.0) / 2.0) * nudge_step;
            let mut pts: Vec<&(f64, Option<f64>, Option<f64>)> =
                l.points.iter().filter(|p| p.0.is_finite()).collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let values: Vec<Option<f64>> =
                pts.iter().map(|p| p.1.filter(|y| y.is_finite())).collect();
            // error bars under the lines
            chart.draw_series(pts.iter().filter_map(|p| {
                let y = p.1.filter(|y| y.is_finite())?;
                let e = p.2.filter(|e| e.is_finite() && *e > 0.0)?;
                Some(ErrorBar::new_vertical(
                    p.0 + nudge,
                    clamp(y - e),
                    clamp(y),
                    clamp(y + e),
                    colour.mix(0.7).stroke_width(1),
                    10,
                ))
            }))?;
            for run in runs(&values) {
                let xy: Vec<(f64, f64)> = run
                    .iter()
                    .map(|&(k, y)| (pts[k as usize].0 + nudge, clamp(y)))
                    .collect();
                if l.dashed {
                    chart.draw_series(DashedLineSeries::new(
                        xy.iter().copied(),
                        12,
                        7,
                        colour.stroke_width(3),
                    ))?;
                } else {
                    chart
                        .draw_series(LineSeries::new(xy.iter().copied(), colour.stroke_width(3)))?;
                }
                chart.draw_series(xy.iter().map(|&p| Circle::new(p, 5, colour.filled())))?;
            }
        }
        let (legend, foot) = bottom.split_vertically(legend_h as i32);
        draw_legend_rows(&legend, &entries, &rows, (102, 4))?;
        let style = text_style(CAPTION_PX, CAPTION_INK);
        for (k, line) in caption_lines.iter().enumerate() {
            foot.draw_text(line, &style, (102, 4 + 22 * k as i32))?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(img: &RgbImage, c: [u8; 3]) -> usize {
        img.data.chunks_exact(3).filter(|px| *px == c).count()
    }

    /// Pixels that are not white: ink of any kind.
    fn inked(img: &RgbImage) -> usize {
        img.data
            .chunks_exact(3)
            .filter(|px| *px != [255, 255, 255])
            .count()
    }

    #[test]
    fn tick_labels_drop_needless_decimals() {
        assert_eq!(tick_label(3.0), "3");
        assert_eq!(tick_label(-0.0), "0");
        assert_eq!(tick_label(2.5), "2.5");
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(with_unit(17.5, "round-trip latency (ms)"), "18 ms");
        assert_eq!(with_unit(0.5, "size"), "0.50");
    }

    #[test]
    fn text_is_drawn_with_the_embedded_font() {
        let w = text_width("Rotation error (°)", 20.0).expect("font");
        assert!(w > 100 && w < 300, "{w}");
        let img = render(300, 60, |a| {
            a.draw_text("Axis (mm) ±°", &text_style(20.0, INK), (5, 5))?;
            Ok(())
        })
        .expect("render");
        // antialiased glyphs: some full ink, some grey edges
        assert!(count(&img, INK) > 20);
        assert!(inked(&img) > count(&img, INK));
    }

    #[test]
    fn charts_draw_their_series_and_markers() {
        let p = Panel {
            title: "T".into(),
            y_label: "Y (°)".into(),
            series: vec![Series {
                name: "A".into(),
                color: GREEN,
                values: vec![Some(1.0), None, Some(3.0), Some(2.0)],
            }],
            reference: Some((2.5, "REF".into())),
        };
        let img = panels(&[p], "slice", "CAPTION").expect("panels");
        assert_eq!((img.width, img.height), (WIDTH, PANEL_H + 34));
        assert!(count(&img, GREEN) > 50 && count(&img, RED) > 50);
        let h = histogram(
            &[100.0, 200.0, 250.0, f64::NAN],
            "replies",
            20,
            Some((1000.0, "1 s budget")),
            "L",
            "latency (ms)",
        )
        .expect("histogram");
        assert!(count(&h, BLUE) > 500 && count(&h, RED) > 50);
        let s = scatter(
            &[PointSet {
                name: "P".into(),
                color: ORANGE,
                points: vec![(20.0, 3.0), (30.0, 5.0), (f64::NAN, 1.0)],
            }],
            "S",
            "x (weeks)",
            "y (°)",
        )
        .expect("scatter");
        assert!(count(&s, ORANGE) > 50);
    }

    #[test]
    fn line_chart_draws_lines_legend_and_gaps() {
        let chart = LineChart {
            title: "T".into(),
            x_label: "X (mm)".into(),
            y_label: "Y (°)".into(),
            caption: "C\nD".into(),
            x_ticks: vec![(3.0, "3".into()), (8.0, "8".into())],
            y_range: None,
            y_step: None,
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
        let img = line_chart(&chart).expect("chart");
        assert!(count(&img, GREEN) > 50 && count(&img, ORANGE) > 50);
        // no line for an empty chart, but no panic either
        let empty = line_chart(&LineChart::default()).expect("empty chart");
        assert_eq!(count(&empty, GREEN), 0);
        assert!(inked(&empty) > 0, "axes are drawn");
        // a fixed range with round steps
        let fixed = line_chart(&LineChart {
            y_range: Some((0.0, 180.0)),
            y_step: Some(30.0),
            ..chart
        })
        .expect("fixed range");
        assert!(count(&fixed, GREEN) > 50);
    }
}
