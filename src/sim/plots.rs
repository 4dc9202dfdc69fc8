//! The eval's pictures, in the replay plots' style: success against compute (the paper's
//! Fig. 4) and the gating trace of one closed-loop episode with its manipulation phases.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use plotters::prelude::*;

use super::results::{EpisodeResult, RunSummary};
use crate::plots::gating_trace::{
    draw as draw_trace, Band, GatingTrace, Panel, Series, TracePoint,
};
use crate::plots::{
    compute_chart, draw_legend, mode_color, register_font, save_png, Area, DrawResult,
};
use crate::policy::CacheMode;

fn accuracy_compute(root: &Area, summaries: &[RunSummary]) -> DrawResult {
    let x_lo = summaries
        .iter()
        .map(|s| 100.0 * s.ratio_to_full)
        .fold(100.0, f64::min);
    let mut chart = compute_chart(
        root,
        "Closed-loop success against compute (simulated tabletop)",
        ((x_lo - 10.0).max(0.0)..105f64, -4f64..108f64),
        "average success rate, %",
    )?;
    // A legend, not point labels: runs often sit a few per cent apart.
    let mut gated = 0;
    for s in summaries {
        let (x, y) = (100.0 * s.ratio_to_full, 100.0 * s.average_success);
        let color = mode_color(s.spec.mode, &mut gated);
        chart
            .draw_series(std::iter::once(Circle::new((x, y), 6, color.filled())))?
            .label(format!(
                "{}: {:.0}% success, {:.1}% TFLOPs",
                s.spec.name, y, x
            ))
            .legend(move |(lx, ly)| Circle::new((lx + 10, ly), 5, color.filled()));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
    Ok(())
}

/// The gating trace of one episode against full on the same seed, over its phases.
fn episode_trace(shown: &EpisodeResult, reference: Option<&EpisodeResult>) -> GatingTrace {
    let series = |e: &EpisodeResult, label: String| Series {
        label,
        points: e
            .steps
            .iter()
            .enumerate()
            .filter_map(|(i, s)| {
                s.margin.map(|m| TracePoint {
                    step: i as f64,
                    margin: f64::from(m),
                    gate_fired: s.gate_fired,
                    threshold: s.margin_threshold.map(f64::from),
                    recomputed: s.recomputed,
                })
            })
            .collect(),
    };
    let mut bands: Vec<Band> = Vec::new();
    for (i, s) in shown.steps.iter().enumerate() {
        let label = format!("phase: {}", s.phase);
        match bands.iter_mut().find(|b| b.label == label) {
            Some(band) => band.steps.push(i),
            None => bands.push(Band {
                label,
                steps: vec![i],
            }),
        }
    }
    GatingTrace {
        title: format!(
            "Gating trace: {} on {} seed {} ({})",
            shown.run,
            shown.suite.as_str(),
            shown.seed,
            if shown.success { "success" } else { "failure" }
        ),
        panels: vec![Panel {
            caption: format!("\"{}\"", shown.instruction),
            reference: reference.map(|r| series(r, format!("{} (same seed)", r.run))),
            shown: Some(series(shown, shown.run.clone())),
            bands,
        }],
    }
}

/// Writes `accuracy_compute.png` and `gating_trace.png`; the trace shows the first episode
/// of the first gated run (else the first run), against full on the same seed.
pub fn write(
    out: &Path,
    summaries: &[RunSummary],
    episodes: &[EpisodeResult],
) -> Result<Vec<PathBuf>> {
    register_font();
    let accuracy = out.join("accuracy_compute.png");
    save_png(&accuracy, (1000, 620), |root| {
        accuracy_compute(root, summaries)
    })?;
    let traced = summaries
        .iter()
        .find(|s| s.spec.mode == Some(CacheMode::Gated))
        .or(summaries.first())
        .context("no runs to plot")?;
    // A completed episode shows every manipulation phase; a failure often shows one.
    let of_run = || episodes.iter().filter(|e| e.run == traced.spec.name);
    let shown = of_run()
        .find(|e| e.success)
        .or_else(|| of_run().next())
        .context("the traced run has no episodes")?;
    let reference = summaries
        .iter()
        .find(|s| s.spec.mode == Some(CacheMode::Full) && s.spec.name != shown.run)
        .and_then(|full| {
            episodes
                .iter()
                .find(|e| e.run == full.spec.name && e.suite == shown.suite && e.seed == shown.seed)
        });
    let trace = out.join("gating_trace.png");
    save_png(&trace, (1100, 520), |root| {
        draw_trace(root, &episode_trace(shown, reference))
    })?;
    Ok(vec![accuracy, trace])
}
