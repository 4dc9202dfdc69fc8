//! What one control step did and cost: the engine's report, which the runtime's step record
//! carries to every front end.

use serde::{Deserialize, Serialize};

use super::cache_config::CacheMode;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CacheState {
    /// First step of an episode: nothing to reuse.
    Cold,
    /// The previous step's K/V were consulted (`reused_patches` may be 0).
    Reused,
    /// The gate fired: the cache was dropped and this step ran in full.
    Invalidated,
    /// Full mode: no cache is kept.
    #[default]
    Disabled,
}

impl CacheState {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Cold => "cold",
            Self::Reused => "reused",
            Self::Invalidated => "invalidated",
            Self::Disabled => "disabled",
        }
    }
}

/// Bins of [`StepReport::reused_age_histogram`].
pub const REUSE_AGE_BINS: usize = 8;

/// The histogram of reuse ages (each >= 1); empty for none.
pub fn reuse_age_histogram(ages: &[u32]) -> Vec<u32> {
    if ages.is_empty() {
        return Vec::new();
    }
    let mut bins = vec![0; REUSE_AGE_BINS];
    for &age in ages {
        bins[(age.max(1) as usize - 1).min(REUSE_AGE_BINS - 1)] += 1;
    }
    bins
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Latency {
    /// Waiting for the engine behind other robots' batch (the node's scheduler); not in
    /// `total`, which is the step's own.
    pub queue: f64,
    pub preprocess: f64,
    pub vision: f64,
    pub selection: f64,
    pub prefill: f64,
    pub decode: f64,
    pub total: f64,
}

/// What one step did and cost; the runtime's step record carries it to every front end.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StepReport {
    pub episode: u64,
    pub step: u64,
    pub token_ids: Vec<u32>,
    /// The action to execute now (the first of the chunk for OpenVLA-OFT).
    pub action: Vec<f64>,
    /// OpenVLA-OFT's whole action chunk (one row per control tick); OpenVLA's single action.
    pub action_chunk: Vec<Vec<f64>>,
    pub margin: f32,
    pub token_margins: Vec<f32>,
    /// The θ_m in force at this step (quantile mode: the running quantile).
    pub margin_threshold: f32,
    pub mode: CacheMode,
    pub gate_fired: bool,
    /// The scene gate's signal over the patches this step would reuse, when it is on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene_signal: Option<f32>,
    /// Verify mode: the cached pass's own margin fell below θ_m, so the step ran again in
    /// full and this report is the full pass's (its FLOPs and latency include both).
    pub recomputed: bool,
    pub cache_state: CacheState,
    pub static_patches: usize,
    pub task_relevant_patches: usize,
    pub reused_patches: usize,
    /// Row-major indices of the reused patches (those dropped at the last reuse layer).
    pub reused_patch_ids: Vec<usize>,
    /// How long the reused patches have been reused in a row, this step included: bin i
    /// counts those reused i + 1 steps, the last bin [`REUSE_AGE_BINS`] steps or more; empty
    /// when the step reused nothing.
    pub reused_age_histogram: Vec<u32>,
    /// How many steps in a row each of `reused_patch_ids` has been reused, this one
    /// included (the histogram's data, for the overlay); not in replay's files.
    #[serde(skip)]
    pub reused_patch_ages: Vec<u32>,
    /// Row-major indices (as `reused_patch_ids`) of the task-relevant patches stage 2 kept
    /// out of the reusable set; empty on a step that planned no reuse. For the overlay; not
    /// in replay's files.
    #[serde(skip)]
    pub task_relevant_patch_ids: Vec<usize>,
    /// Share of the image patches not computed at each LLM layer.
    pub layer_reuse: Vec<f32>,
    /// VLA-Cache convention (LLM prefill), this step and a full step.
    pub tflops: f64,
    pub tflops_full: f64,
    /// Everything the step runs, this step and a full step.
    pub tflops_complete: f64,
    pub tflops_complete_full: f64,
    /// Milliseconds; serialized by the step record, which keeps it out of replay's files.
    #[serde(skip)]
    pub latency_ms: Latency,
    /// The robots whose steps ran in this step's forward (1: alone).
    #[serde(skip)]
    pub batch_size: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reuse_ages_fall_in_their_bins_and_the_old_ones_in_the_last() {
        assert!(reuse_age_histogram(&[]).is_empty());
        assert_eq!(
            reuse_age_histogram(&[1, 1, 2, 8, 30]),
            vec![2, 1, 0, 0, 0, 0, 0, 2]
        );
    }
}
