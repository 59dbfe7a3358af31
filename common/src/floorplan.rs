//! Episodes drawn on the floor plan of their scan, as in the seed paper's qualitative
//! figure: an overhead view of the navigation graph (the floor of the start viewpoint),
//! the agent's path in green, a second path (the expert's, or another run's) in blue, the
//! start as a blue point and the agent's end as an orange point, a ✓ or ✗ for success,
//! and the instruction as the title. PNG or SVG by file extension.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::graph::NodeId;
use crate::scene::Scene;

/// Viewpoints within this height of the start are drawn as its floor.
pub const FLOOR_HEIGHT: f64 = 1.8;

const AGENT: RGBColor = RGBColor(44, 160, 44);
const OTHER: RGBColor = RGBColor(31, 119, 180);
const END: RGBColor = RGBColor(255, 127, 14);
const GRAPH: RGBColor = RGBColor(190, 190, 190);

/// One picture.
#[derive(Debug, Clone)]
pub struct EpisodePicture<'a> {
    /// The scan.
    pub scene: &'a Scene,
    /// The instruction (wrapped into the title).
    pub instruction: String,
    /// A short caption under the title (instr_id, scan, metrics).
    pub caption: String,
    /// The agent's path, start first (green).
    pub agent: Vec<NodeId>,
    /// The second path and its legend label (blue).
    pub other: Option<(String, Vec<NodeId>)>,
    /// Whether the agent succeeded, when known.
    pub success: Option<bool>,
}

/// Greedy word wrap.
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && line.len() + 1 + word.len() > width {
            lines.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

fn render<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    pic: &EpisodePicture<'_>,
) -> std::result::Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let (width, _) = root.dim_in_pixel();
    let title = wrap(&pic.instruction, 95);
    let header = 16 + 22 * title.len() as u32 + 26;
    for (i, line) in title.iter().enumerate() {
        root.draw(&Text::new(line.clone(), (16, 12 + 22 * i as i32), ("sans-serif", 18).into_font().color(&BLACK)))
            .map_err(e)?;
    }
    root.draw(&Text::new(
        pic.caption.clone(),
        (16, 14 + 22 * title.len() as i32),
        ("sans-serif", 14).into_font().color(&RGBColor(90, 90, 90)),
    ))
    .map_err(e)?;
    if let Some(s) = pic.success {
        let (mark, color) = if s { ("✓", AGENT) } else { ("✗", RGBColor(214, 39, 40)) };
        root.draw(&Text::new(mark, (width as i32 - 60, 6), ("sans-serif", 48).into_font().color(&color))).map_err(e)?;
    }
    let plan = root.margin(header, 16, 16, 16);
    let graph = &pic.scene.graph;
    let floor_z = pic.agent.first().map_or(0.0, |&n| graph.position(n)[2]);
    let on_floor: Vec<NodeId> = (0..graph.len() as NodeId)
        .filter(|&n| (graph.position(n)[2] - floor_z).abs() < FLOOR_HEIGHT)
        .chain(pic.agent.iter().copied())
        .chain(pic.other.iter().flat_map(|(_, p)| p.iter().copied()))
        .collect();
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &n in &on_floor {
        let [x, y, _] = graph.position(n);
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    // equal scale on both axes, centred
    let (pw, ph) = plan.dim_in_pixel();
    let span = ((x1 - x0) / pw.max(1) as f64).max((y1 - y0) / ph.max(1) as f64).max(1e-3) * 1.08;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (hw, hh) = (span * pw as f64 / 2.0, span * ph as f64 / 2.0);
    let mut chart =
        ChartBuilder::on(&plan).build_cartesian_2d((cx - hw)..(cx + hw), (cy - hh)..(cy + hh)).map_err(e)?;
    chart.configure_mesh().disable_mesh().disable_axes().draw().map_err(e)?;
    let xy = |n: NodeId| {
        let [x, y, _] = graph.position(n);
        (x, y)
    };
    let floor: std::collections::HashSet<NodeId> = on_floor.iter().copied().collect();
    for &a in &floor {
        for &b in graph.neighbours(a) {
            if a < b && floor.contains(&b) {
                chart.draw_series(LineSeries::new([xy(a), xy(b)], GRAPH.stroke_width(1))).map_err(e)?;
            }
        }
    }
    chart.draw_series(floor.iter().map(|&n| Circle::new(xy(n), 3, GRAPH.filled()))).map_err(e)?;
    if let Some((label, path)) = &pic.other {
        chart
            // wider than the agent's, so it shows around it where the two coincide
            .draw_series(LineSeries::new(path.iter().map(|&n| xy(n)), OTHER.mix(0.75).stroke_width(9)))
            .map_err(e)?
            .label(label.as_str())
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], OTHER.stroke_width(6)));
    }
    chart
        .draw_series(LineSeries::new(pic.agent.iter().map(|&n| xy(n)), AGENT.stroke_width(3)))
        .map_err(e)?
        .label("agent")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], AGENT.stroke_width(3)));
    chart.draw_series(pic.agent.iter().map(|&n| Circle::new(xy(n), 4, AGENT.filled()))).map_err(e)?;
    if let (Some(&start), Some(&end)) = (pic.agent.first(), pic.agent.last()) {
        chart
            .draw_series([Circle::new(xy(start), 9, OTHER.filled())])
            .map_err(e)?
            .label("start")
            .legend(|(x, y)| Circle::new((x + 10, y), 6, OTHER.filled()));
        chart
            .draw_series([Circle::new(xy(end), 9, END.filled())])
            .map_err(e)?
            .label("agent's end")
            .legend(|(x, y)| Circle::new((x + 10, y), 6, END.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.9))
        .border_style(RGBColor(160, 160, 160))
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(e)?;
    root.present().map_err(e)
}

/// Draws `pic` into `path` (`.svg` or `.png`).
pub fn draw_episode(path: &Path, pic: &EpisodePicture<'_>) -> Result<()> {
    let fail = |m: String| Error::invalid(path, format!("cannot draw the episode: {m}"));
    crate::plot::register_font().map_err(fail)?;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    let size = (900, 820);
    match path.extension().and_then(|e| e.to_str()) {
        Some("svg") => render(SVGBackend::new(path, size).into_drawing_area(), pic).map_err(fail),
        _ => render(BitMapBackend::new(path, size).into_drawing_area(), pic).map_err(fail),
    }
}

#[cfg(test)]
mod tests {
    use super::wrap;

    #[test]
    fn wrap_keeps_every_word_within_width() {
        let text = "walk past the kitchen table and stop at the second door on the left of the hallway";
        let lines = wrap(text, 20);
        assert!(lines.iter().all(|l| l.len() <= 20), "{lines:?}");
        assert_eq!(lines.join(" "), text);
    }
}
