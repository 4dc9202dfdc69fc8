//! The three pictures of a replay, each as PNG and SVG: the gating trace per episode
//! (margin over steps, θ_m, gate events), threshold sensitivity (agreement and compute
//! against θ_m) and the accuracy-compute scatter of the runs.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::report::{EpisodeInfo, RunResult, RunSummary};
use crate::plots::gating_trace::{draw as draw_trace, GatingTrace, Panel, Series, TracePoint};
use crate::plots::{
    compute_chart, draw_legend, register_font, DrawResult, CACHE_COLOR, FULL_COLOR, GATED_COLOR,
    SANS,
};
use crate::policy::{CacheMode, GatedRun};

/// Most episodes drawn in the gating trace; the caption says when some are left out.
pub const MAX_TRACE_EPISODES: usize = 8;

const COMPUTE_COLOR: RGBColor = RGBColor(255, 127, 14);
const COMPLETE_COLOR: RGBColor = RGBColor(44, 160, 44);

/// One figure of a run, as a share.
type Figure = fn(&RunSummary) -> f64;

/// Draws with `draw` into `<stem>.svg` and `<stem>.png`; returns both paths.
macro_rules! render {
    ($out:expr, $stem:expr, $size:expr, $draw:ident, $($arg:expr),*) => {{
        let (w, h): (u32, u32) = $size;
        let svg = $out.join(format!("{}.svg", $stem));
        {
            let root = SVGBackend::new(&svg, (w, h)).into_drawing_area();
            $draw(&root, $($arg),*).map_err(|e| anyhow!("{}: {e}", svg.display()))?;
            root.present().map_err(|e| anyhow!("{}: {e}", svg.display()))?;
        }
        let png = $out.join(format!("{}.png", $stem));
        let mut buf = vec![0u8; w as usize * h as usize * 3];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            $draw(&root, $($arg),*).map_err(|e| anyhow!("{}: {e}", png.display()))?;
            root.present().map_err(|e| anyhow!("{}: {e}", png.display()))?;
        }
        image::RgbImage::from_raw(w, h, buf)
            .context("plot buffer size")?
            .save(&png)
            .with_context(|| format!("cannot write {}", png.display()))?;
        Ok::<[PathBuf; 2], anyhow::Error>([png, svg])
    }};
}

/// The paper-gated run whose θ_m is nearest to `trace_threshold`; without one, the first
/// other gated run (verify, quantile).
pub fn trace_run(runs: &[RunResult], trace_threshold: f32) -> Option<&RunResult> {
    runs.iter()
        .filter(|r| r.spec.paper_threshold().is_some())
        .min_by(|a, b| {
            let d =
                |r: &RunResult| (r.spec.paper_threshold().unwrap_or(0.0) - trace_threshold).abs();
            d(a).total_cmp(&d(b))
        })
        .or_else(|| runs.iter().find(|r| r.spec.gated.is_some()))
}

/// The gating trace of the gated run against full, one panel per episode.
fn trace(episodes: &[EpisodeInfo], full: &RunResult, gated: Option<&RunResult>) -> GatingTrace {
    let title = match gated.and_then(|g| g.spec.gated) {
        Some(g) => format!(
            "Gating trace: margin per step, {}; step t's gate reads step t-1's margin",
            g.label()
        ),
        None => "Margin per step (no gated run)".to_string(),
    };
    let more = episodes.len().saturating_sub(MAX_TRACE_EPISODES);
    let title = if more > 0 {
        format!("{title} (first {MAX_TRACE_EPISODES} episodes; {more} more in steps.jsonl)")
    } else {
        title
    };
    let series = |run: &RunResult, label: &str, episode: u64| Series {
        label: label.to_string(),
        points: run
            .steps
            .iter()
            .map(|s| &s.record.report)
            .filter(|r| r.episode == episode)
            .map(|r| TracePoint::of(r, run.spec.gated.is_some()))
            .collect(),
    };
    let panels = episodes
        .iter()
        .take(MAX_TRACE_EPISODES)
        .map(|ep| Panel {
            caption: format!("episode {}: \"{}\"", ep.index, ep.instruction),
            reference: Some(series(full, "full (reference)", ep.index)),
            shown: gated.map(|g| series(g, "gated", ep.index)),
            bands: Vec::new(),
        })
        .collect();
    GatingTrace { title, panels }
}

/// Each quantile run's θ_m over its steps: (summary, lowest, highest).
fn quantile_thetas<'a>(
    summaries: &'a [RunSummary],
    runs: &[RunResult],
) -> Vec<(&'a RunSummary, f64, f64)> {
    summaries
        .iter()
        .filter(|s| matches!(s.gate, Some(GatedRun::Quantile { .. })))
        .filter_map(|s| {
            let run = runs.iter().find(|r| r.spec.name() == s.name)?;
            let thetas = run
                .steps
                .iter()
                .map(|st| f64::from(st.record.report.margin_threshold));
            let lo = thetas.clone().fold(f64::INFINITY, f64::min);
            lo.is_finite()
                .then(|| (s, lo, thetas.fold(f64::NEG_INFINITY, f64::max)))
        })
        .collect()
}

/// The quantile runs, whose θ_m moves: agreement and TFLOPs at their mean θ_m, a bar over
/// the θ_m their steps had.
fn draw_quantile_runs<DB: DrawingBackend>(
    chart: &mut ChartContext<DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    quantiles: &[(&RunSummary, f64, f64)],
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    for &(s, lo, hi) in quantiles {
        let x = s.mean_margin_threshold;
        let label = s.gate.map_or_else(|| s.name.clone(), |g| g.label());
        for (y, color, what) in [
            (100.0 * s.token_agreement, GATED_COLOR, "agreement"),
            (
                100.0 * s.tflops.ratio_to_full,
                COMPUTE_COLOR,
                "TFLOPs prefill",
            ),
        ] {
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(lo, y), (hi, y)],
                color.mix(0.5).stroke_width(3),
            )))?;
            chart
                .draw_series(std::iter::once(Cross::new(
                    (x, y),
                    7,
                    color.stroke_width(2),
                )))?
                .label(format!(
                    "{label}: {what} at its mean θ_m (bar: its θ_m's range)"
                ))
                .legend(move |(lx, ly)| Cross::new((lx + 10, ly), 5, color.stroke_width(2)));
        }
    }
    Ok(())
}

fn threshold_sensitivity<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    summaries: &[RunSummary],
    runs: &[RunResult],
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    // The paper's gate only: verify and the quantile are other curves.
    let gated: Vec<&RunSummary> = summaries
        .iter()
        .filter(|s| matches!(s.gate, Some(GatedRun::Previous { .. })))
        .collect();
    let quantiles = quantile_thetas(summaries, runs);
    let xs: Vec<f64> = gated
        .iter()
        .filter_map(|s| s.margin_threshold)
        .map(f64::from)
        .chain(quantiles.iter().flat_map(|&(_, lo, hi)| [lo, hi]))
        .collect();
    let lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() {
        (lo - 0.05, hi + 0.05)
    } else {
        (0.0, 1.0)
    };
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Threshold sensitivity: gated runs against θ_m (fixed; quantile runs at their mean)",
            (SANS, 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(lo..hi, 0f64..105f64)?;
    chart
        .configure_mesh()
        .x_desc("θ_m (margin threshold)")
        .y_desc("% (agreement with full; TFLOPs of full)")
        .y_label_formatter(&|y| format!("{y:.0}"))
        .light_line_style(TRANSPARENT)
        .label_style((SANS, 14))
        .draw()?;
    let pct = |f: fn(&RunSummary) -> f64| -> Vec<(f64, f64)> {
        gated
            .iter()
            .filter_map(|s| s.margin_threshold.map(|t| (t as f64, 100.0 * f(s))))
            .collect()
    };
    let series: [(&str, RGBColor, Figure); 3] = [
        ("token agreement with full", GATED_COLOR, |s| {
            s.token_agreement
        }),
        (
            "TFLOPs, prefill (VLA-Cache convention)",
            COMPUTE_COLOR,
            |s| s.tflops.ratio_to_full,
        ),
        ("TFLOPs, complete step", COMPLETE_COLOR, |s| {
            s.tflops_complete.ratio_to_full
        }),
    ];
    for (label, color, f) in series {
        let pts = pct(f);
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))?;
    }
    if let Some(vc) = summaries.iter().find(|s| s.mode == CacheMode::VlaCache) {
        for (label, value, color) in [
            (
                "vla_cache (no gate): agreement",
                vc.token_agreement,
                GATED_COLOR,
            ),
            (
                "vla_cache (no gate): TFLOPs prefill",
                vc.tflops.ratio_to_full,
                COMPUTE_COLOR,
            ),
        ] {
            chart
                .draw_series(DashedLineSeries::new(
                    [(lo, 100.0 * value), (hi, 100.0 * value)],
                    6,
                    6,
                    color.mix(0.6).stroke_width(1),
                ))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.mix(0.6).stroke_width(1))
                });
        }
    }
    draw_quantile_runs(&mut chart, &quantiles)?;
    draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    Ok(())
}

fn accuracy_compute<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    summaries: &[RunSummary],
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let pts: Vec<(f64, f64, &RunSummary)> = summaries
        .iter()
        .map(|s| (100.0 * s.tflops.ratio_to_full, 100.0 * s.token_agreement, s))
        .collect();
    let x_lo = pts.iter().map(|p| p.0).fold(100.0, f64::min);
    let y_lo = pts.iter().map(|p| p.1).fold(100.0, f64::min);
    let x_lo = (x_lo - 10.0).max(0.0);
    let y_lo = (y_lo - 10.0).max(0.0);
    let mut chart = compute_chart(
        root,
        "Accuracy against compute: each run against full inference",
        (x_lo..103f64, y_lo..104f64),
        "token agreement with full, %",
    )?;
    // Runs at the same spot (e.g. full and gated runs whose gate always fires) share one
    // point and one label.
    let mut spots: Vec<(f64, f64, CacheMode, Vec<String>)> = Vec::new();
    for &(x, y, s) in &pts {
        let label = s.gate.map_or_else(|| s.name.clone(), |g| g.label());
        match spots
            .iter_mut()
            .find(|p| (p.0 - x).abs() < 0.05 && (p.1 - y).abs() < 0.05)
        {
            Some(spot) => spot.3.push(label),
            None => spots.push((x, y, s.mode, vec![label])),
        }
    }
    for (x, y, mode, labels) in spots {
        let color = match mode {
            CacheMode::Full => FULL_COLOR,
            CacheMode::VlaCache => CACHE_COLOR,
            CacheMode::Gated => GATED_COLOR,
        };
        // Labels to the left near the right edge, so they stay inside the plot.
        let dx = if x > 90.0 {
            -8 - 7 * labels.join(", ").chars().count() as i32
        } else {
            10
        };
        chart.draw_series(std::iter::once(
            EmptyElement::at((x, y))
                + Circle::new((0, 0), 6, color.filled())
                + Text::new(labels.join(", "), (dx, -18), (SANS, 13)),
        ))?;
    }
    Ok(())
}

/// Writes the three plots (PNG and SVG) into `out`; returns the paths written.
pub fn write(
    out: &Path,
    episodes: &[EpisodeInfo],
    runs: &[RunResult],
    summaries: &[RunSummary],
    trace_threshold: f32,
) -> Result<Vec<PathBuf>> {
    register_font();
    let full = runs
        .iter()
        .find(|r| r.spec.mode == CacheMode::Full)
        .context("no full run to plot against")?;
    let gated = trace_run(runs, trace_threshold);
    let shown = episodes.len().clamp(1, MAX_TRACE_EPISODES) as u32;
    let trace = trace(episodes, full, gated);
    let mut paths = Vec::new();
    paths.extend(render!(
        out,
        "gating_trace",
        (1100, 60 + 260 * shown),
        draw_trace,
        &trace
    )?);
    paths.extend(render!(
        out,
        "threshold_sensitivity",
        (1000, 620),
        threshold_sensitivity,
        summaries,
        runs
    )?);
    paths.extend(render!(
        out,
        "accuracy_compute",
        (1000, 620),
        accuracy_compute,
        summaries
    )?);
    Ok(paths)
}
