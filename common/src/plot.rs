//! Line charts as PNG or SVG (by file extension), for learning curves and other results
//! people would rather look at. Text is drawn with a system TrueType font (DejaVu Sans, or
//! `$VLNGPT_FONT`), registered once.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};

/// One chart: named series of (x, y) points.
#[derive(Debug, Clone, Default)]
pub struct LineChart {
    /// Title above the chart.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// Series: name and points. A series of few points also gets a marker at each, so a
    /// single point shows.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
    /// Shaded intervals (e.g. 95 % CIs): the index of the series they belong to (drawn in
    /// its colour) and `(x, low, high)` points.
    pub bands: Vec<Band>,
}

/// A shaded interval: the index of its series and `(x, low, high)` points.
pub type Band = (usize, Vec<(f64, f64, f64)>);

/// Series with at most this many points get point markers.
const MARKED_POINTS: usize = 60;

const FONT_CANDIDATES: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

pub(crate) fn register_font() -> std::result::Result<(), String> {
    static FONT: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let mut paths: Vec<String> = std::env::var("VLNGPT_FONT").ok().into_iter().collect();
        paths.extend(FONT_CANDIDATES.iter().map(|s| s.to_string()));
        for path in &paths {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                    .map_err(|_| format!("{path}: not a usable TrueType font"));
            }
        }
        Err(format!("no TrueType font found (tried {}; set VLNGPT_FONT)", paths.join(", ")))
    })
    .clone()
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn draw_one<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, chart: &LineChart) -> std::result::Result<(), String> {
    let band_points: Vec<(f64, f64)> =
        chart.bands.iter().flat_map(|(_, b)| b.iter().flat_map(|&(x, lo, hi)| [(x, lo), (x, hi)])).collect();
    let points = chart
        .series
        .iter()
        .flat_map(|(_, p)| p.iter())
        .chain(band_points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in points {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    let mut ctx = ChartBuilder::on(area)
        .caption(&chart.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
        .map_err(|e| e.to_string())?;
    ctx.configure_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|e| e.to_string())?;
    for (i, band) in &chart.bands {
        let color = COLORS[i % COLORS.len()];
        let finite: Vec<(f64, f64, f64)> =
            band.iter().copied().filter(|(x, lo, hi)| x.is_finite() && lo.is_finite() && hi.is_finite()).collect();
        if finite.len() == 1 {
            let (x, lo, hi) = finite[0];
            ctx.draw_series(std::iter::once(PathElement::new(vec![(x, lo), (x, hi)], color.mix(0.5).stroke_width(6))))
                .map_err(|e| e.to_string())?;
        } else if finite.len() > 1 {
            let outline: Vec<(f64, f64)> = finite
                .iter()
                .map(|&(x, lo, _)| (x, lo))
                .chain(finite.iter().rev().map(|&(x, _, hi)| (x, hi)))
                .collect();
            ctx.draw_series(std::iter::once(Polygon::new(outline, color.mix(0.2).filled())))
                .map_err(|e| e.to_string())?;
        }
    }
    for (i, (name, pts)) in chart.series.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        if pts.len() <= MARKED_POINTS {
            ctx.draw_series(
                pts.iter()
                    .copied()
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .map(|p| Circle::new(p, 3, color.filled())),
            )
            .map_err(|e| e.to_string())?;
        }
        // A dense noisy series is drawn 1 px wide: the bitmap backend joins wide segments
        // with unbounded miters, which at its sharp turns shoot spikes across the chart.
        let width = if pts.len() <= MARKED_POINTS { 2 } else { 1 };
        ctx.draw_series(LineSeries::new(
            pts.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()),
            color.stroke_width(width),
        ))
        .map_err(|e| e.to_string())?
        .label(name.as_str())
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
    }
    if chart.series.len() > 1 {
        ctx.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn render<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, charts: &[LineChart]) -> std::result::Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let areas = root.split_evenly((1, charts.len().max(1)));
    for (area, chart) in areas.iter().zip(charts) {
        draw_one(area, chart)?;
    }
    root.present().map_err(|e| e.to_string())
}

/// Draws charts side by side into `path` (`.svg` or `.png`).
pub fn draw_charts(path: &Path, charts: &[LineChart]) -> Result<()> {
    let fail = |m: String| Error::invalid(path, format!("cannot draw chart: {m}"));
    register_font().map_err(fail)?;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    let size = (560 * charts.len().max(1) as u32, 420);
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => render(SVGBackend::new(path, size).into_drawing_area(), charts).map_err(fail),
        _ => render(BitMapBackend::new(path, size).into_drawing_area(), charts).map_err(fail),
    }
}

/// One histogram: bins with lower edges `edges[i]`, upper edges `edges[i + 1]`.
#[derive(Debug, Clone, Default)]
pub struct BarChart {
    /// Title above the chart.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Bin edges (one more than the counts).
    pub edges: Vec<f64>,
    /// Count per bin.
    pub counts: Vec<u64>,
}

fn draw_bars<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, chart: &BarChart) -> std::result::Result<(), String> {
    let n = chart.counts.len().min(chart.edges.len().saturating_sub(1));
    let (x0, x1) = if n == 0 { (0.0, 1.0) } else { (chart.edges[0], chart.edges[n]) };
    let x1 = if x1 - x0 < 1e-12 { x0 + 1.0 } else { x1 };
    let top = chart.counts.iter().copied().max().unwrap_or(0).max(1) as f64 * 1.08;
    let mut ctx = ChartBuilder::on(area)
        .caption(&chart.title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, 0.0..top)
        .map_err(|e| e.to_string())?;
    ctx.configure_mesh()
        .x_desc(chart.x_label.as_str())
        .y_desc("trajectories")
        .y_label_formatter(&|v| format!("{v:.0}"))
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|e| e.to_string())?;
    let color = COLORS[0];
    ctx.draw_series((0..n).map(|i| {
        Rectangle::new([(chart.edges[i], 0.0), (chart.edges[i + 1], chart.counts[i] as f64)], color.mix(0.8).filled())
    }))
    .map_err(|e| e.to_string())?;
    Ok(())
}

/// Draws histograms in a grid of two columns into `path` (`.svg` or `.png`).
pub fn draw_bar_charts(path: &Path, charts: &[BarChart]) -> Result<()> {
    let fail = |m: String| Error::invalid(path, format!("cannot draw chart: {m}"));
    register_font().map_err(fail)?;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    let rows = charts.len().div_ceil(2).max(1);
    let size = (1000, 360 * rows as u32);
    fn go<DB: DrawingBackend>(
        root: DrawingArea<DB, Shift>,
        rows: usize,
        charts: &[BarChart],
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        for (area, chart) in root.split_evenly((rows, 2)).iter().zip(charts) {
            draw_bars(area, chart)?;
        }
        root.present().map_err(|e| e.to_string())
    }
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => go(SVGBackend::new(path, size).into_drawing_area(), rows, charts).map_err(fail),
        _ => go(BitMapBackend::new(path, size).into_drawing_area(), rows, charts).map_err(fail),
    }
}
