//! The gating trace: the margin per step of the run shown against full inference on the
//! same frames, θ_m, the steps where the gate fired, and optional bands under the curves
//! (the simulator's manipulation phases). Replay draws one panel per episode, the
//! simulator one per traced episode; both build it from their step records.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{draw_legend, DrawResult, FULL_COLOR, GATED_COLOR, GATE_COLOR, SANS};
use crate::policy::StepReport;

const BAND_COLORS: [RGBColor; 9] = [
    RGBColor(255, 187, 120),
    RGBColor(152, 223, 138),
    RGBColor(174, 199, 232),
    RGBColor(255, 152, 150),
    RGBColor(197, 176, 213),
    RGBColor(196, 156, 148),
    RGBColor(247, 182, 210),
    RGBColor(219, 219, 141),
    RGBColor(158, 218, 229),
];

/// Headroom above the highest possible margin (1) for the legend.
const Y_MAX: f64 = 1.4;
/// Where the bands sit, below margin 0.
const BAND: (f64, f64) = (-0.11, -0.02);

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoint {
    pub step: f64,
    pub margin: f64,
    pub gate_fired: bool,
}

impl TracePoint {
    pub fn of(report: &StepReport) -> Self {
        Self {
            step: report.step as f64,
            margin: f64::from(report.margin),
            gate_fired: report.gate_fired,
        }
    }
}

pub struct Series {
    pub label: String,
    pub points: Vec<TracePoint>,
}

/// Steps (x positions) that share a label, drawn as a coloured band.
pub struct Band {
    pub label: String,
    pub steps: Vec<usize>,
}

pub struct Panel {
    pub caption: String,
    /// Full inference on the same frames.
    pub reference: Option<Series>,
    /// The run whose gate is traced.
    pub shown: Option<Series>,
    pub bands: Vec<Band>,
}

pub struct GatingTrace {
    pub title: String,
    pub theta: Option<f32>,
    pub panels: Vec<Panel>,
}

fn line(color: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
}

/// Draws every panel of `trace`, stacked, with the legend on the first.
pub fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, trace: &GatingTrace) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let area = root.titled(&trace.title, (SANS, 22))?;
    let areas = area.split_evenly((trace.panels.len().max(1), 1));
    for (i, (panel, on)) in trace.panels.iter().zip(&areas).enumerate() {
        draw_panel(on, panel, trace.theta, i == 0)?;
    }
    Ok(())
}

fn draw_panel<DB: DrawingBackend>(
    on: &DrawingArea<DB, Shift>,
    panel: &Panel,
    theta: Option<f32>,
    legend: bool,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let series = [&panel.reference, &panel.shown];
    let steps = series
        .iter()
        .filter_map(|s| s.as_ref())
        .flat_map(|s| s.points.iter().map(|p| p.step))
        .chain(
            panel
                .bands
                .iter()
                .flat_map(|b| b.steps.iter().map(|&s| s as f64)),
        )
        .fold(1.0, f64::max);
    let y_lo = if panel.bands.is_empty() { 0.0 } else { -0.12 };
    let y_hi = Y_MAX.max(theta.map_or(0.0, |t| f64::from(t) + 0.1));
    let mut chart = ChartBuilder::on(on)
        .caption(&panel.caption, (SANS, 16))
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(52)
        .build_cartesian_2d(-0.5f64..steps + 0.5, y_lo..y_hi)?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc("margin")
        .x_labels((steps as usize + 1).clamp(2, 20))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.1}"))
        .light_line_style(TRANSPARENT)
        .label_style((SANS, 13))
        .draw()?;
    for (k, band) in panel.bands.iter().enumerate() {
        let color = BAND_COLORS[k % BAND_COLORS.len()];
        chart
            .draw_series(band.steps.iter().map(|&s| {
                let x = s as f64;
                Rectangle::new([(x - 0.5, BAND.0), (x + 0.5, BAND.1)], color.filled())
            }))?
            .label(band.label.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], color.filled()));
    }
    let xy =
        |s: &Series| -> Vec<(f64, f64)> { s.points.iter().map(|p| (p.step, p.margin)).collect() };
    if let Some(full) = &panel.reference {
        chart
            .draw_series(LineSeries::new(xy(full), FULL_COLOR.stroke_width(2)))?
            .label(full.label.clone())
            .legend(line(FULL_COLOR));
    }
    if let Some(shown) = &panel.shown {
        chart
            .draw_series(LineSeries::new(xy(shown), GATED_COLOR.stroke_width(2)))?
            .label(shown.label.clone())
            .legend(line(GATED_COLOR));
        chart.draw_series(
            xy(shown)
                .into_iter()
                .map(|p| Circle::new(p, 3, GATED_COLOR.filled())),
        )?;
    }
    if let Some(t) = theta {
        let t64 = f64::from(t);
        chart
            .draw_series(DashedLineSeries::new(
                [(-0.5, t64), (steps + 0.5, t64)],
                8,
                5,
                GATE_COLOR.stroke_width(1),
            ))?
            .label(format!("θ_m = {t}"))
            .legend(|(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], GATE_COLOR.stroke_width(1))
            });
    }
    if let Some(shown) = &panel.shown {
        chart
            .draw_series(
                shown
                    .points
                    .iter()
                    .filter(|p| p.gate_fired)
                    .map(|p| TriangleMarker::new((p.step, p.margin), 8, GATE_COLOR.filled())),
            )?
            .label("gate fired: previous margin < θ_m, the step ran in full")
            .legend(|(x, y)| TriangleMarker::new((x + 10, y), 6, GATE_COLOR.filled()));
    }
    if legend {
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    Ok(())
}
