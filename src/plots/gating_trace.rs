//! The gating trace: the margin per step of the run shown against full inference on the
//! same frames, the θ_m in force at each step (fixed: a flat line; quantile: the running
//! threshold), the steps where the gate fired and the margin that fired it, and optional
//! bands under the curves (the simulator's manipulation phases). Replay draws one panel per
//! episode, the simulator one per traced episode; both build it from their step records.
//!
//! Which margin gates which step: the paper's gate (`gate_mode: previous`) decides step t
//! from step t-1's margin against step t's θ_m, so a margin under the line fires the gate
//! on the step after it; verify mode also runs a cached step again when its own margin is
//! under θ_m.

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::{draw_legend, DrawResult, FULL_COLOR, GATED_COLOR, GATE_COLOR, SANS};
use crate::policy::StepReport;

/// Gate events that the margin did not cause.
const SCENE_COLOR: RGBColor = RGBColor(255, 127, 14);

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
const Y_MAX: f64 = 1.7;
/// Where the bands sit, below margin 0.
const BAND: (f64, f64) = (-0.11, -0.02);

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoint {
    pub step: f64,
    pub margin: f64,
    pub gate_fired: bool,
    /// The θ_m in force at this step, for a gated run.
    pub threshold: Option<f64>,
    /// Verify mode ran the step again in full: its own cached margin was under θ_m.
    pub recomputed: bool,
}

impl TracePoint {
    /// A step of a run; `gated`: the run has a margin gate, whose θ_m is drawn.
    pub fn of(report: &StepReport, gated: bool) -> Self {
        Self {
            step: report.step as f64,
            margin: f64::from(report.margin),
            gate_fired: report.gate_fired,
            threshold: gated.then_some(f64::from(report.margin_threshold)),
            recomputed: report.recomputed,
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
    pub panels: Vec<Panel>,
}

fn line(color: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    line_of(color, 2)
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
        draw_panel(on, panel, i == 0)?;
    }
    Ok(())
}

fn draw_panel<DB: DrawingBackend>(
    on: &DrawingArea<DB, Shift>,
    panel: &Panel,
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
    let top = panel
        .shown
        .iter()
        .flat_map(|s| s.points.iter().filter_map(|p| p.threshold))
        .fold(0.0, f64::max);
    let y_lo = if panel.bands.is_empty() { 0.0 } else { -0.12 };
    let y_hi = Y_MAX.max(top + 0.1);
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
    draw_bands(&mut chart, &panel.bands)?;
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
        draw_threshold(&mut chart, &shown.points)?;
        draw_gate_events(&mut chart, &shown.points)?;
    }
    if legend {
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    Ok(())
}

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn draw_bands<DB: DrawingBackend>(chart: &mut Chart<DB>, bands: &[Band]) -> DrawResult
where
    DB::ErrorType: 'static,
{
    for (k, band) in bands.iter().enumerate() {
        let color = BAND_COLORS[k % BAND_COLORS.len()];
        chart
            .draw_series(band.steps.iter().map(|&s| {
                let x = s as f64;
                Rectangle::new([(x - 0.5, BAND.0), (x + 0.5, BAND.1)], color.filled())
            }))?
            .label(band.label.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], color.filled()));
    }
    Ok(())
}

/// θ_m as the steps had it: one flat dashed line when it never moved, else a step line
/// (each step's θ_m across its own width).
fn draw_threshold<DB: DrawingBackend>(chart: &mut Chart<DB>, points: &[TracePoint]) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let held: Vec<(f64, f64)> = points
        .iter()
        .filter_map(|p| p.threshold.map(|t| (p.step, t)))
        .collect();
    let Some(&(first, t0)) = held.first() else {
        return Ok(());
    };
    let last = held.last().map_or(first, |p| p.0);
    if held.iter().all(|&(_, t)| t == t0) {
        chart
            .draw_series(DashedLineSeries::new(
                [(first - 0.5, t0), (last + 0.5, t0)],
                8,
                5,
                GATE_COLOR.stroke_width(1),
            ))?
            .label(format!("θ_m = {} (fixed)", t0 as f32))
            .legend(line_of(GATE_COLOR, 1));
        return Ok(());
    }
    let stairs: Vec<(f64, f64)> = held
        .iter()
        .flat_map(|&(s, t)| [(s - 0.5, t), (s + 0.5, t)])
        .collect();
    chart
        .draw_series(LineSeries::new(stairs, GATE_COLOR.stroke_width(1)))?
        .label("θ_m in force (running quantile of the margins)")
        .legend(line_of(GATE_COLOR, 1));
    Ok(())
}

/// The gate's events: each margin under the next step's θ_m (it fires that step's gate),
/// the steps that ran in full for it, those the scene gate ran in full, and verify mode's
/// recomputed steps.
fn draw_gate_events<DB: DrawingBackend>(chart: &mut Chart<DB>, points: &[TracePoint]) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let by_margin = |i: usize| fired_by_margin(points, i);
    let triggers: Vec<&TracePoint> = (1..points.len())
        .filter(|&i| by_margin(i))
        .map(|i| &points[i - 1])
        .collect();
    chart
        .draw_series(
            triggers
                .iter()
                .map(|p| Circle::new((p.step, p.margin), 7, GATE_COLOR.stroke_width(2))),
        )?
        .label("margin < the next step's θ_m: fires its gate (gate_mode previous)")
        .legend(|(x, y)| Circle::new((x + 10, y), 6, GATE_COLOR.stroke_width(2)));
    let at = |pick: &dyn Fn(usize) -> bool| -> Vec<(f64, f64)> {
        (0..points.len())
            .filter(|&i| pick(i))
            .map(|i| (points[i].step, points[i].margin))
            .collect()
    };
    let fired = at(&|i| by_margin(i));
    chart
        .draw_series(
            fired
                .iter()
                .map(|&p| TriangleMarker::new(p, 8, GATE_COLOR.filled())),
        )?
        .label("gate fired: the step ran in full")
        .legend(|(x, y)| TriangleMarker::new((x + 10, y), 6, GATE_COLOR.filled()));
    let scene = at(&|i| points[i].gate_fired && !by_margin(i));
    if !scene.is_empty() {
        chart
            .draw_series(
                scene
                    .iter()
                    .map(|&p| TriangleMarker::new(p, 8, SCENE_COLOR.filled())),
            )?
            .label("gate fired by the scene gate: the step ran in full")
            .legend(|(x, y)| TriangleMarker::new((x + 10, y), 6, SCENE_COLOR.filled()));
    }
    let recomputed = at(&|i| points[i].recomputed);
    if !recomputed.is_empty() {
        chart
            .draw_series(
                recomputed
                    .iter()
                    .map(|&p| Cross::new(p, 6, GATE_COLOR.stroke_width(2))),
            )?
            .label("verify: own margin < θ_m, run again in full")
            .legend(|(x, y)| Cross::new((x + 10, y), 5, GATE_COLOR.stroke_width(2)));
    }
    Ok(())
}

/// Whether point `i`'s gate fired on the margin of the step before it (the paper's gate:
/// step t-1's margin under step t's θ_m), rather than on the scene.
fn fired_by_margin(points: &[TracePoint], i: usize) -> bool {
    let (Some(p), Some(before)) = (points.get(i), i.checked_sub(1).and_then(|j| points.get(j)))
    else {
        return false;
    };
    let next = before.step + 1.0 == p.step;
    p.gate_fired && next && p.threshold.is_some_and(|t| before.margin < t)
}

fn line_of(color: RGBColor, width: u32) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(width))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(step: usize, margin: f64, gate_fired: bool, threshold: f64) -> TracePoint {
        TracePoint {
            step: step as f64,
            margin,
            gate_fired,
            threshold: Some(threshold),
            recomputed: false,
        }
    }

    /// A quantile run's θ_m moves: it is drawn where each step had it, and the margin
    /// that fired a gate (the step before) is ringed.
    #[test]
    fn a_running_threshold_and_the_gating_margins_are_drawn() {
        let margins = [0.9, 0.7, 0.85, 0.95, 0.6, 0.9];
        let thresholds = [0.8, 0.8, 0.82, 0.84, 0.86, 0.86];
        let points: Vec<TracePoint> = (0..6)
            .map(|i| {
                let fired = i > 0 && margins[i - 1] < thresholds[i];
                point(i, margins[i], fired, thresholds[i])
            })
            .collect();
        let trace = GatingTrace {
            title: "test".into(),
            panels: vec![Panel {
                caption: "quantile".into(),
                reference: None,
                shown: Some(Series {
                    label: "quantile".into(),
                    points,
                }),
                bands: Vec::new(),
            }],
        };
        super::super::register_font();
        let (w, h) = (800, 400);
        let mut buf = vec![0u8; w * h * 3];
        {
            let root =
                BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
            draw(&root, &trace).unwrap();
            root.present().unwrap();
        }
        let fired: Vec<usize> = (0..6)
            .filter(|&i| fired_by_margin(&trace.panels[0].shown.as_ref().unwrap().points, i))
            .collect();
        // Step 2's gate read step 1's 0.7 under 0.82; step 5's read step 4's 0.6.
        assert_eq!(fired, vec![2, 5]);
        let red = buf
            .chunks(3)
            .filter(|p| *p == [GATE_COLOR.0, GATE_COLOR.1, GATE_COLOR.2])
            .count();
        assert!(red > 200, "{red} pixels of the gate's colour");
    }
}
