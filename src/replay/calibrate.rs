//! Calibration of θ_m from data: the frames of a bag (or of the simulator's expert episodes,
//! written as one) through full inference and the gate at every θ_m of a grid, with replay's
//! machinery; the θ_m that meets the target is written with the curve it came from, the margin
//! distribution of full inference, a plot and a params file the node loads. The paper tunes
//! θ_m per model family by grid search; this is that search, on the user's own frames.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

mod outputs;

use super::report::{MarginStats, RunSummary};
use super::{replay, Outcome, ReplayOptions};
use crate::policy::cache_config::SceneGate;
use crate::policy::{CacheConfig, CacheMode, Engine, GatedRun, StaticReference, Sweep};
use crate::preprocess::ImagePipeline;

/// What the chosen θ_m must achieve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    /// The lowest θ_m (the least recompute) whose token agreement with full is at least this.
    Agreement(f64),
    /// The highest θ_m whose gate rate is at most this.
    GateRate(f64),
    /// The highest θ_m (the most recompute) whose TFLOPs, as a share of full's, are at most this.
    MaxTflopsRatio(f64),
}

/// One θ_m of the grid.
#[derive(Debug, Clone, Serialize)]
pub struct CurvePoint {
    pub margin_threshold: f32,
    pub token_agreement: f64,
    pub gate_rate: f64,
    /// VLA-Cache convention (LLM prefill).
    pub tflops_ratio: f64,
    /// Everything a step runs.
    pub tflops_complete_ratio: f64,
}

/// Full inference's margins: what makes a θ_m right for one model and not another.
#[derive(Debug, Clone, Serialize)]
pub struct MarginDistribution {
    pub stats: MarginStats,
    /// Steps per bin of width 0.05 over [0, 1].
    pub histogram: Vec<usize>,
}

/// The patch selection a θ_m was calibrated under: it holds only with the same settings, so
/// the params file carries them (layers resolved for the model's depth).
#[derive(Debug, Clone, Serialize)]
pub struct SelectionSettings {
    pub similarity_threshold: f32,
    pub max_reused_patches: usize,
    pub task_relevant_patches: usize,
    pub attention_layer: usize,
    pub reuse_layers: Vec<usize>,
    pub growth_smoothing: f32,
    /// The stale-cache knobs (the scene gate beside θ_m fires on steps of its own).
    #[serde(flatten)]
    pub stale: StaleCacheVariant,
    /// The frames' preparation: the margins, and so θ_m, depend on the pixels.
    pub image_pipeline: ImagePipeline,
    pub center_crop: bool,
}

impl SelectionSettings {
    fn of(engine: &Engine) -> Self {
        let cache = engine.cache_config();
        Self {
            similarity_threshold: cache.similarity_threshold,
            max_reused_patches: cache.max_reused_patches,
            task_relevant_patches: cache.task_relevant_patches,
            attention_layer: engine.attention_layer(),
            reuse_layers: engine.reuse_layers().to_vec(),
            growth_smoothing: cache.growth_smoothing,
            stale: StaleCacheVariant::of(cache),
            image_pipeline: engine.preprocessing().pipeline,
            center_crop: engine.preprocessing().center_crop,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    pub bag: String,
    pub target: Target,
    pub selection: SelectionSettings,
    /// `None`: no θ_m of the grid meets the target.
    pub margin_threshold: Option<f32>,
    pub steps: usize,
    /// The chosen variant's curve.
    pub curve: Vec<CurvePoint>,
    pub full_margins: MarginDistribution,
    /// Every variant of the stale-cache grid, the chosen one among them.
    pub variants: Vec<VariantCurve>,
}

const HISTOGRAM_BINS: usize = 20;

/// The θ_m of `curve` (ascending) that meets `target`, by its rule.
pub fn choose(curve: &[CurvePoint], target: Target) -> Option<f32> {
    let mut meeting = curve.iter().filter(|p| match target {
        Target::Agreement(a) => p.token_agreement >= a,
        Target::GateRate(r) => p.gate_rate <= r,
        Target::MaxTflopsRatio(x) => p.tflops_ratio <= x,
    });
    let point = match target {
        Target::Agreement(_) => meeting.next(),
        Target::GateRate(_) | Target::MaxTflopsRatio(_) => meeting.next_back(),
    };
    point.map(|p| p.margin_threshold)
}

fn curve(runs: &[RunSummary]) -> Vec<CurvePoint> {
    let mut points: Vec<CurvePoint> = runs
        .iter()
        .filter_map(|r| match r.gate {
            Some(GatedRun::Previous { margin_threshold }) => Some(CurvePoint {
                margin_threshold,
                token_agreement: r.token_agreement,
                gate_rate: r.gate_rate,
                tflops_ratio: r.tflops.ratio_to_full,
                tflops_complete_ratio: r.tflops_complete.ratio_to_full,
            }),
            _ => None,
        })
        .collect();
    points.sort_by(|a, b| a.margin_threshold.total_cmp(&b.margin_threshold));
    points
}

fn distribution(outcome: &Outcome, full: &RunSummary) -> MarginDistribution {
    let mut histogram = vec![0; HISTOGRAM_BINS];
    let steps = outcome.runs.first().map_or(&[][..], |r| r.steps.as_slice());
    for s in steps {
        let m = s.record.report.margin;
        let bin = ((m * HISTOGRAM_BINS as f32) as usize).min(HISTOGRAM_BINS - 1);
        histogram[bin] += 1;
    }
    MarginDistribution {
        stats: full.margin.clone(),
        histogram,
    }
}

/// The stale-cache knobs of one point of the grid beside θ_m (`policy::cache_config`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StaleCacheVariant {
    pub static_reference: StaticReference,
    pub max_reuse_age: usize,
    pub scene_gate: SceneGate,
    pub scene_gate_threshold: f32,
}

impl StaleCacheVariant {
    pub fn of(cache: &CacheConfig) -> Self {
        Self {
            static_reference: cache.static_reference,
            max_reuse_age: cache.max_reuse_age,
            scene_gate: cache.scene_gate,
            scene_gate_threshold: cache.scene_gate_threshold,
        }
    }

    fn apply(&self, cache: &CacheConfig) -> CacheConfig {
        CacheConfig {
            static_reference: self.static_reference,
            max_reuse_age: self.max_reuse_age,
            scene_gate: self.scene_gate,
            scene_gate_threshold: self.scene_gate_threshold,
            ..cache.clone()
        }
    }

    /// `anchor, age 5, max_drift 0.005`; the parts at their defaults are left out.
    pub fn label(&self) -> String {
        let mut parts = vec![self.static_reference.as_str().to_string()];
        if self.max_reuse_age > 0 {
            parts.push(format!("age {}", self.max_reuse_age));
        }
        if self.scene_gate != SceneGate::Off {
            parts.push(format!(
                "{} {}",
                self.scene_gate.as_str(),
                self.scene_gate_threshold
            ));
        }
        parts.join(", ")
    }

    /// A directory name: `anchor_age5_max_drift0.005`.
    fn dir_name(&self) -> String {
        self.label().replace(", ", "_").replace(' ', "")
    }
}

/// The grid over the stale-cache knobs: every combination, the scene gate's threshold only
/// where a scene gate is on. An empty list keeps the shared setting's value.
#[derive(Debug, Clone, Default)]
pub struct VariantGrid {
    pub static_references: Vec<StaticReference>,
    pub max_reuse_ages: Vec<usize>,
    pub scene_gates: Vec<SceneGate>,
    pub scene_gate_thresholds: Vec<f32>,
}

impl VariantGrid {
    pub fn variants(&self, shared: &CacheConfig) -> Vec<StaleCacheVariant> {
        fn or<T: Copy>(list: &[T], shared: T) -> Vec<T> {
            if list.is_empty() {
                vec![shared]
            } else {
                list.to_vec()
            }
        }
        let thresholds = or(&self.scene_gate_thresholds, shared.scene_gate_threshold);
        let mut variants = Vec::new();
        for &static_reference in &or(&self.static_references, shared.static_reference) {
            for &max_reuse_age in &or(&self.max_reuse_ages, shared.max_reuse_age) {
                for &scene_gate in &or(&self.scene_gates, shared.scene_gate) {
                    let thresholds = match scene_gate {
                        SceneGate::Off => &[shared.scene_gate_threshold][..],
                        _ => &thresholds,
                    };
                    variants.extend(thresholds.iter().map(|&scene_gate_threshold| {
                        StaleCacheVariant {
                            static_reference,
                            max_reuse_age,
                            scene_gate,
                            scene_gate_threshold,
                        }
                    }));
                }
            }
        }
        variants
    }
}

/// One variant's θ_m curve and the θ_m its target picks there.
#[derive(Debug, Clone, Serialize)]
pub struct VariantCurve {
    pub variant: StaleCacheVariant,
    pub margin_threshold: Option<f32>,
    pub curve: Vec<CurvePoint>,
}

impl VariantCurve {
    fn chosen(&self) -> Option<&CurvePoint> {
        let t = self.margin_threshold?;
        self.curve.iter().find(|p| p.margin_threshold == t)
    }
}

/// The variant whose chosen point serves the target best: for an agreement target the
/// cheapest, for a budget (gate rate, TFLOPs) the most faithful to full. Ties keep the
/// earlier variant of the grid.
pub fn best_variant(variants: &[VariantCurve], target: Target) -> Option<usize> {
    let score = |p: &CurvePoint| match target {
        Target::Agreement(_) => (-p.tflops_ratio, p.token_agreement),
        Target::GateRate(_) | Target::MaxTflopsRatio(_) => (p.token_agreement, -p.tflops_ratio),
    };
    let mut best: Option<(usize, (f64, f64))> = None;
    for (i, v) in variants.iter().enumerate() {
        let Some(p) = v.chosen() else { continue };
        let s = score(p);
        if best.is_none_or(|(_, b)| s > b) {
            best = Some((i, s));
        }
    }
    best.map(|(i, _)| i)
}

/// Runs the grid over the bag in `opts`, at each stale-cache variant of `grid`, and writes
/// calibration.json, calibration.md, calibration.png and calibrated.yaml into `out`
/// (replay's own outputs go to `out/replay`, one directory per variant when there are several).
pub fn calibrate(
    engine: &mut Engine,
    opts: &ReplayOptions,
    grid: &VariantGrid,
    target: Target,
    out: &Path,
) -> Result<(Calibration, Vec<PathBuf>)> {
    let variants = grid.variants(&opts.cache);
    let mut curves = Vec::new();
    let mut full_margins = None;
    for variant in &variants {
        let replay_out = match variants.len() {
            1 => out.join("replay"),
            _ => out.join("replay").join(variant.dir_name()),
        };
        tracing::info!(variant = %variant.label(), "calibrating");
        let (curve, full) = replay_curve(engine, opts, &variant.apply(&opts.cache), &replay_out)?;
        full_margins.get_or_insert(full);
        curves.push(VariantCurve {
            variant: *variant,
            margin_threshold: choose(&curve, target),
            curve,
        });
    }
    let (full_margins, steps) = full_margins.context("no variant to calibrate")?;
    let chosen = best_variant(&curves, target).unwrap_or(0);
    let winner = curves[chosen].clone();
    let calibration = Calibration {
        bag: opts.bag.display().to_string(),
        target,
        selection: SelectionSettings {
            stale: winner.variant,
            ..SelectionSettings::of(engine)
        },
        margin_threshold: winner.margin_threshold,
        steps,
        full_margins,
        curve: winner.curve,
        variants: curves,
    };
    let files = outputs::write(out, &calibration)?;
    Ok((calibration, files))
}

/// The paper's gate at each θ_m of the grid, beside full, under `cache`: the curve, full
/// inference's margins and the steps they cover.
fn replay_curve(
    engine: &mut Engine,
    opts: &ReplayOptions,
    cache: &CacheConfig,
    out: &Path,
) -> Result<(Vec<CurvePoint>, (MarginDistribution, usize))> {
    let replay_opts = ReplayOptions {
        out: out.to_path_buf(),
        sweep: Sweep {
            modes: vec![CacheMode::Gated],
            thresholds: opts.sweep.thresholds.clone(),
            ..Sweep::default()
        },
        cache: cache.clone(),
        ..opts.clone()
    };
    let outcome = replay(engine, &replay_opts)?;
    if let Some(fault) = &outcome.fault {
        bail!(
            "the bag could not be replayed to its end ({fault}); calibrating on part of it would \
             mislead: see {}",
            replay_opts.out.display()
        );
    }
    let runs = &outcome.report.runs;
    let full = runs.first().context("no full run")?;
    Ok((curve(runs), (distribution(&outcome, full), full.steps)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(t: f32, agreement: f64, gate_rate: f64, tflops_ratio: f64) -> CurvePoint {
        CurvePoint {
            margin_threshold: t,
            token_agreement: agreement,
            gate_rate,
            tflops_ratio,
            tflops_complete_ratio: tflops_ratio,
        }
    }

    #[test]
    fn each_target_picks_by_its_rule() {
        let curve = [
            point(0.1, 0.70, 0.05, 0.60),
            point(0.3, 0.85, 0.20, 0.70),
            point(0.5, 0.95, 0.45, 0.85),
            point(0.7, 1.00, 0.80, 0.97),
        ];
        assert_eq!(choose(&curve, Target::Agreement(0.9)), Some(0.5));
        assert_eq!(choose(&curve, Target::Agreement(0.5)), Some(0.1));
        assert_eq!(choose(&curve, Target::Agreement(1.01)), None);
        assert_eq!(choose(&curve, Target::GateRate(0.25)), Some(0.3));
        assert_eq!(choose(&curve, Target::GateRate(0.01)), None);
        assert_eq!(choose(&curve, Target::MaxTflopsRatio(0.9)), Some(0.5));
    }

    fn variant(
        static_reference: StaticReference,
        curve: Vec<CurvePoint>,
        target: Target,
    ) -> VariantCurve {
        VariantCurve {
            variant: StaleCacheVariant {
                static_reference,
                ..StaleCacheVariant::of(&CacheConfig::default())
            },
            margin_threshold: choose(&curve, target),
            curve,
        }
    }

    #[test]
    fn the_best_variant_is_the_cheapest_that_agrees_or_the_most_faithful_within_budget() {
        let agreement = Target::Agreement(0.9);
        let budget = Target::MaxTflopsRatio(0.8);
        let previous = vec![point(0.5, 0.92, 0.4, 0.85), point(0.9, 0.99, 0.7, 0.95)];
        let anchor = vec![point(0.0, 0.93, 0.0, 0.76), point(0.5, 0.97, 0.3, 0.82)];
        let variants = |target| {
            vec![
                variant(StaticReference::Previous, previous.clone(), target),
                variant(StaticReference::Anchor, anchor.clone(), target),
            ]
        };
        // Both agree at 0.9; the anchor does so at θ_m 0 and 0.76 of full's TFLOPs.
        assert_eq!(best_variant(&variants(agreement), agreement), Some(1));
        // Under 0.8 of full's TFLOPs only the anchor has a point.
        assert_eq!(best_variant(&variants(budget), budget), Some(1));
        let strict = Target::Agreement(0.995);
        assert_eq!(best_variant(&variants(strict), strict), None);
    }

    #[test]
    fn the_grid_crosses_the_knobs_and_keeps_the_shared_values_it_is_not_given() {
        let shared = CacheConfig::default();
        let only_shared = VariantGrid::default().variants(&shared);
        assert_eq!(only_shared, [StaleCacheVariant::of(&shared)]);
        let grid = VariantGrid {
            static_references: vec![StaticReference::Previous, StaticReference::Anchor],
            max_reuse_ages: vec![0, 5],
            scene_gates: vec![SceneGate::Off, SceneGate::MaxDrift],
            scene_gate_thresholds: vec![0.005, 0.01],
        };
        let variants = grid.variants(&shared);
        // The threshold doubles only the runs whose scene gate is on.
        assert_eq!(variants.len(), 2 * 2 * (1 + 2));
        assert!(variants
            .iter()
            .filter(|v| v.scene_gate == SceneGate::Off)
            .all(|v| v.scene_gate_threshold == shared.scene_gate_threshold));
        assert_eq!(variants[4].label(), "previous, age 5, max_drift 0.005");
        assert_eq!(variants[4].dir_name(), "previous_age5_max_drift0.005");
    }
}
