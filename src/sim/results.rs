//! What a closed-loop evaluation produces: per-step traces, episodes, per-run summaries (the
//! table, the JSON and the plots read these).

use serde::Serialize;

use super::tasks::Suite;
use crate::msgs::CacheDiagnostics;
use crate::policy::{CacheMode, GatedRun, RunSpec};

/// One run of an evaluation: a run of the sweep, or the expert or a node over DDS, which
/// run as they are.
#[derive(Debug, Clone, Serialize)]
pub struct EvalRun {
    pub name: String,
    pub mode: Option<CacheMode>,
    /// The gate of a gated run.
    pub gated: Option<GatedRun>,
}

impl EvalRun {
    pub fn of(run: RunSpec) -> Self {
        Self {
            name: run.label(),
            mode: Some(run.mode),
            gated: run.gated,
        }
    }

    pub fn single(name: &str) -> Self {
        Self {
            name: name.into(),
            mode: None,
            gated: None,
        }
    }

    /// The sweep's run it is (none for the expert or a node).
    pub fn spec(&self) -> Option<RunSpec> {
        self.mode.map(|mode| RunSpec {
            mode,
            gated: self.gated,
        })
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct StepTrace {
    /// None for the expert, which has no confidence.
    pub margin: Option<f32>,
    pub gate_fired: bool,
    /// The θ_m in force, for a run with a margin gate.
    pub margin_threshold: Option<f32>,
    /// Verify mode ran the step again in full.
    pub recomputed: bool,
    pub tflops: f64,
    pub tflops_full: f64,
    /// Expert phase, or for a policy what the scene shows: holding, closed, near target, open.
    pub phase: String,
}

impl StepTrace {
    /// A policy's step, from what the node publishes of it (or would: the engine's step
    /// record makes the same message).
    pub(super) fn of(step: &CacheDiagnostics, phase: String) -> Self {
        Self {
            margin: Some(step.margin),
            gate_fired: step.gate_fired,
            margin_threshold: (step.mode == "gated").then_some(step.margin_threshold),
            recomputed: step.recomputed,
            tflops: step.tflops,
            tflops_full: step.tflops_full,
            phase,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    pub run: String,
    pub suite: Suite,
    pub seed: u64,
    pub instruction: String,
    pub success: bool,
    pub steps: Vec<StepTrace>,
}

#[derive(Debug, Clone, Serialize)]
pub struct SuiteScore {
    pub suite: Suite,
    pub episodes: usize,
    pub success_rate: f64,
    pub mean_steps: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub spec: EvalRun,
    pub suites: Vec<SuiteScore>,
    pub average_success: f64,
    /// Mean TFLOPs per step (VLA-Cache convention: LLM prefill).
    pub tflops: f64,
    /// This run's TFLOPs over what full inference would have spent on the same steps.
    pub ratio_to_full: f64,
    /// Share of steps where the gate dropped the cache.
    pub gate_rate: f64,
}
