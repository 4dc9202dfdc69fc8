//! What a calibration writes: calibration.json, calibration.md, the params file the node
//! loads (calibrated.yaml) and the plot of the curve over full inference's margins.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use plotters::prelude::*;

use super::{Calibration, CurvePoint, HISTOGRAM_BINS};
use crate::plots::{
    draw_legend, register_font, save_png, FULL_COLOR, GATED_COLOR, GATE_COLOR, SANS,
};

/// The node's parameters for the chosen θ_m, with the patch selection it was chosen under.
/// Floats are written with a decimal point (`1.0`, not `1`): ROS refuses an integer for a
/// double parameter.
fn params_yaml(c: &Calibration, theta: f32) -> String {
    let s = &c.selection;
    format!(
        "# gvla calibrate on {} ({} steps), target {:?}\n/**:\n  ros__parameters:\n    \
         cache_mode: gated\n    margin_threshold: {theta:?}\n    \
         # the patch selection θ_m was calibrated under\n    \
         similarity_threshold: {:?}\n    max_reused_patches: {}\n    \
         task_relevant_patches: {}\n    attention_layer: {}\n    reuse_layers: {:?}\n    \
         growth_smoothing: {:?}\n    static_reference: {}\n    max_reuse_age: {}\n    \
         scene_gate: {}\n    scene_gate_threshold: {:?}\n    \
         # the frames' preparation the margins were measured on\n    \
         image_pipeline: {}\n    center_crop: {}\n",
        c.bag,
        c.steps,
        c.target,
        s.similarity_threshold,
        s.max_reused_patches,
        s.task_relevant_patches,
        s.attention_layer,
        s.reuse_layers,
        s.growth_smoothing,
        s.stale.static_reference.as_str(),
        s.stale.max_reuse_age,
        s.stale.scene_gate.as_str(),
        s.stale.scene_gate_threshold,
        s.image_pipeline.as_str(),
        s.center_crop
    )
}

fn markdown(c: &Calibration) -> String {
    let mut md = format!("# θ_m calibration: {}\n\n", c.bag);
    let _ = writeln!(
        md,
        "Target: {:?}. Chosen θ_m: **{}** (over {} steps).\n",
        c.target,
        c.margin_threshold
            .map_or("none of the grid meets it".into(), |t| t.to_string()),
        c.steps
    );
    if c.variants.len() > 1 {
        variant_table(&mut md, c);
    }
    let _ = writeln!(
        md,
        "| θ_m | token agreement | gate rate | TFLOPs / full (prefill) | TFLOPs / full (complete) |\n|---:|---:|---:|---:|---:|"
    );
    for p in &c.curve {
        let _ = writeln!(
            md,
            "| {} | {:.1}% | {:.1}% | {:.3} | {:.3} |",
            p.margin_threshold,
            100.0 * p.token_agreement,
            100.0 * p.gate_rate,
            p.tflops_ratio,
            p.tflops_complete_ratio
        );
    }
    let s = &c.full_margins.stats;
    let _ = writeln!(
        md,
        "\nFull inference's margins: mean {:.3}, min {:.3}, p10 {:.3}, median {:.3}, max {:.3}.\n\n![calibration](calibration.png)",
        s.mean, s.min, s.p10, s.median, s.max
    );
    md
}

/// Each stale-cache variant at the θ_m its target picks there, and the one chosen.
fn variant_table(md: &mut String, c: &Calibration) {
    let _ = writeln!(
        md,
        "Chosen variant: **{}**.\n\n| stale-cache variant | θ_m | token agreement | gate rate | TFLOPs / full (prefill) |\n|---|---:|---:|---:|---:|",
        c.selection.stale.label()
    );
    for v in &c.variants {
        let row = match v.chosen() {
            Some(p) => format!(
                "{} | {:.1}% | {:.1}% | {:.3}",
                p.margin_threshold,
                100.0 * p.token_agreement,
                100.0 * p.gate_rate,
                p.tflops_ratio
            ),
            None => "none meets it | | |".into(),
        };
        let _ = writeln!(md, "| {} | {row} |", v.variant.label());
    }
    let _ = writeln!(md, "\nThe chosen variant's curve:\n");
}

pub(super) fn write(out: &Path, c: &Calibration) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut files = Vec::new();
    let mut put = |name: &str, text: String| -> Result<()> {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
        files.push(path);
        Ok(())
    };
    put("calibration.json", serde_json::to_string_pretty(c)? + "\n")?;
    put("calibration.md", markdown(c))?;
    if let Some(theta) = c.margin_threshold {
        put("calibrated.yaml", params_yaml(c, theta))?;
    }
    let png = out.join("calibration.png");
    plot(&png, c)?;
    files.push(png);
    Ok(files)
}

/// The curve against θ_m over the histogram of full inference's margins.
fn plot(path: &Path, c: &Calibration) -> Result<()> {
    register_font();
    save_png(path, (1000, 620), |root| draw(root, c))
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    c: &Calibration,
) -> crate::plots::DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(root)
        .caption(
            "θ_m calibration: the gate against full inference",
            (SANS, 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..1f64, 0f64..105f64)?;
    chart
        .configure_mesh()
        .x_desc("θ_m (margin threshold); bars: full inference's margins, % of steps")
        .y_desc("%")
        .light_line_style(TRANSPARENT)
        .label_style((SANS, 14))
        .draw()?;
    let total = c.full_margins.histogram.iter().sum::<usize>().max(1) as f64;
    let width = 1.0 / HISTOGRAM_BINS as f64;
    chart
        .draw_series(c.full_margins.histogram.iter().enumerate().map(|(i, &n)| {
            let x = i as f64 * width;
            let y = 100.0 * n as f64 / total;
            Rectangle::new([(x, 0.0), (x + width, y)], FULL_COLOR.mix(0.5).filled())
        }))?
        .label("full inference's margins")
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], FULL_COLOR.filled()));
    type Figure = fn(&CurvePoint) -> f64;
    let series: [(&str, RGBColor, Figure); 3] = [
        ("token agreement with full", GATED_COLOR, |p| {
            p.token_agreement
        }),
        ("gate rate", GATE_COLOR, |p| p.gate_rate),
        ("TFLOPs / full (prefill)", RGBColor(255, 127, 14), |p| {
            p.tflops_ratio
        }),
    ];
    for (label, color, f) in series {
        let pts: Vec<(f64, f64)> = c
            .curve
            .iter()
            .map(|p| (f64::from(p.margin_threshold), 100.0 * f(p)))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart.draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))?;
    }
    if let Some(t) = c.margin_threshold {
        let t = f64::from(t);
        chart
            .draw_series(DashedLineSeries::new(
                [(t, 0.0), (t, 105.0)],
                8,
                5,
                BLACK.stroke_width(1),
            ))?
            .label(format!("chosen θ_m = {}", t as f32))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(1)));
    }
    draw_legend(&mut chart, SeriesLabelPosition::MiddleRight)
}
