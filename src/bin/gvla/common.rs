//! What several commands take: the model to load and the cache knobs over its defaults.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::DType;
use image::RgbImage;

use gated_vla::action::ACTION_DIM;
use gated_vla::model::{LlmQuant, LoadOptions};
use gated_vla::policy::cache_config as knob;
use gated_vla::policy::{CacheMode, CacheOverrides, Engine, GateMode, Sweep, ThresholdMode};
use gated_vla::preprocess::{ImagePipeline, Preprocessing};
use gated_vla::runtime::device::parse_dtype;
use gated_vla::runtime::{ComputeDevice, EngineSpec, GuardConfig, Violation};

#[derive(clap::Args)]
pub struct ModelArgs {
    /// Checkpoint directory (Hugging Face layout). Default: the embedded demo checkpoint.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Key of norm_stats used to un-normalize actions (default: the only key).
    #[arg(long)]
    pub unnorm_key: Option<String>,
    #[command(flatten)]
    pub load: LoadArgs,
    /// How frames become the 224x224 input: hf_processor (PrismaticProcessor's PIL bicubic,
    /// as predict_action) or tf_eval (the LIBERO evaluation scripts' JPEG round trip and
    /// TensorFlow lanczos3 for frames of another size).
    #[arg(long, default_value = "hf_processor")]
    pub image_pipeline: ImagePipeline,
    /// Crop the centred 0.9 of the image area with TensorFlow's crop_and_resize (LIBERO
    /// checkpoints trained with random crops are evaluated so).
    #[arg(long)]
    pub center_crop: bool,
}

impl ModelArgs {
    pub fn preprocessing(&self) -> Preprocessing {
        Preprocessing {
            pipeline: self.image_pipeline,
            center_crop: self.center_crop,
        }
    }
}

/// Where and how the weights are held.
#[derive(clap::Args)]
pub struct LoadArgs {
    /// cpu, cuda or cuda:N (a GPU needs a binary built by launch_scripts/build_cuda.sh).
    #[arg(long, default_value = "cpu")]
    pub device: ComputeDevice,
    /// Compute dtype: f32, f16 or bf16; weights are converted at load. Default: f32 on the
    /// CPU, bf16 on a GPU (f32 with --quantize).
    #[arg(long, value_parser = dtype_arg)]
    pub dtype: Option<DType>,
    /// Quantize the LLM's linear layers and lm_head as they load: q8_0 or q4k (f32 only;
    /// towers and projector stay in float). A `gvla quantize` checkpoint needs none.
    #[arg(long)]
    pub quantize: Option<LlmQuant>,
}

impl LoadArgs {
    pub fn options(&self) -> LoadOptions {
        LoadOptions {
            dtype: self
                .dtype
                .unwrap_or(self.device.default_dtype(self.quantize.is_some())),
            quantize: self.quantize,
        }
    }
}

/// The cache knobs; their descriptions, ranges and defaults are the policy's
/// (`policy::cache_config`), the same the node's parameters show.
#[derive(clap::Args)]
pub struct CacheKnobs {
    #[arg(long, help = knob::MARGIN_THRESHOLD.description)]
    pub margin_threshold: Option<f32>,
    #[arg(long, help = knob::SIMILARITY_THRESHOLD.description)]
    pub similarity_threshold: Option<f32>,
    #[arg(long, help = knob::MAX_REUSED_PATCHES.description)]
    pub max_reused_patches: Option<usize>,
    #[arg(long, help = knob::TASK_RELEVANT_PATCHES.description)]
    pub task_relevant_patches: Option<usize>,
    #[arg(long, help = knob::ATTENTION_LAYER.description)]
    pub attention_layer: Option<usize>,
    /// Comma-separated.
    #[arg(long, value_delimiter = ',', help = knob::REUSE_LAYERS.description)]
    pub reuse_layers: Option<Vec<usize>>,
    #[arg(long, help = knob::GROWTH_SMOOTHING.description)]
    pub growth_smoothing: Option<f32>,
    #[arg(long, help = knob::MARGIN_THRESHOLD_MODE.description)]
    pub margin_threshold_mode: Option<ThresholdMode>,
    #[arg(long, help = knob::GATE_MODE.description)]
    pub gate_mode: Option<GateMode>,
    #[arg(long, help = knob::TARGET_GATE_RATE.description)]
    pub target_gate_rate: Option<f32>,
    #[arg(long, help = knob::MARGIN_WINDOW.description)]
    pub margin_window: Option<usize>,
    #[arg(long, help = knob::MARGIN_THRESHOLD_FLOOR.description)]
    pub margin_threshold_floor: Option<f32>,
    #[arg(long, help = knob::MARGIN_THRESHOLD_CEILING.description)]
    pub margin_threshold_ceiling: Option<f32>,
    #[arg(long, help = knob::MARGIN_WINDOW_PER_EPISODE.description)]
    pub margin_window_per_episode: Option<bool>,
}

impl CacheKnobs {
    /// The knobs given; the rest take the checkpoint family's defaults.
    pub fn overrides(&self, mode: Option<CacheMode>) -> CacheOverrides {
        CacheOverrides {
            mode,
            margin_threshold: self.margin_threshold,
            similarity_threshold: self.similarity_threshold,
            max_reused_patches: self.max_reused_patches,
            task_relevant_patches: self.task_relevant_patches,
            attention_layer: self.attention_layer,
            reuse_layers: self.reuse_layers.clone(),
            growth_smoothing: self.growth_smoothing,
            margin_threshold_mode: self.margin_threshold_mode,
            gate_mode: self.gate_mode,
            target_gate_rate: self.target_gate_rate,
            margin_window: self.margin_window,
            margin_threshold_floor: self.margin_threshold_floor,
            margin_threshold_ceiling: self.margin_threshold_ceiling,
            margin_window_per_episode: self.margin_window_per_episode,
        }
    }
}

/// Gated runs beyond the paper's gate, for the commands that compare runs (replay, sim eval).
#[derive(clap::Args)]
pub struct GateRunArgs {
    /// θ_m values for runs with same-step verification (gate_mode verify).
    #[arg(long, value_delimiter = ',')]
    pub verify_thresholds: Vec<f32>,
    /// Target gate rates for runs with the quantile θ_m (margin_threshold_mode quantile).
    #[arg(long, value_delimiter = ',')]
    pub target_gate_rates: Vec<f32>,
}

/// A named dtype (the CLI's default is the flag left out, not `auto`).
pub fn dtype_arg(s: &str) -> Result<DType, String> {
    match parse_dtype(s) {
        Ok(Some(dtype)) => Ok(dtype),
        Ok(None) => Err("leave --dtype out for the device's default".into()),
        Err(e) => Err(e.to_string()),
    }
}

impl GateRunArgs {
    /// The runs of a comparison: `modes`, the paper's gate at each of `thresholds`, and
    /// these gates.
    pub fn sweep(&self, modes: Vec<CacheMode>, thresholds: Vec<f32>) -> Sweep {
        Sweep {
            modes,
            thresholds,
            verify_thresholds: self.verify_thresholds.clone(),
            target_gate_rates: self.target_gate_rates.clone(),
        }
    }
}

pub fn engine_spec(model: &ModelArgs, knobs: &CacheKnobs, mode: Option<CacheMode>) -> EngineSpec {
    EngineSpec {
        checkpoint: model.checkpoint.clone(),
        load: model.load.options(),
        device: model.load.device,
        cache: knobs.overrides(mode),
        preprocessing: model.preprocessing(),
        unnorm_key: model.unnorm_key.clone(),
    }
}

pub fn load_engine(model: &ModelArgs, knobs: &CacheKnobs, mode: CacheMode) -> Result<Engine> {
    engine_spec(model, knobs, Some(mode)).build()
}

pub fn read_image(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(img.to_rgb8())
}

/// The node's action guard, as replay and the simulator apply it: what the node would
/// publish.
#[derive(clap::Args)]
pub struct GuardArgs {
    /// Factor on the end-effector deltas before the limits, as the node's action_scale.
    #[arg(long, default_value_t = 1.0)]
    action_scale: f64,
    /// clip | refuse: what an action past its step limits gets, as the node's
    /// limit_violation.
    #[arg(long, default_value = "clip")]
    limit_violation: Violation,
    /// Comma-separated per-axis step limits (lower bounds), as the node's action_low.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    action_low: Option<Vec<f64>>,
    /// Comma-separated upper bounds, as the node's action_high.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    action_high: Option<Vec<f64>>,
    /// Seconds from a frame's stamp to its action (its log time plus the step's latency)
    /// past which the node would not publish it; 0: no limit (bags replayed out of their
    /// time keep every step).
    #[arg(long, default_value_t = 0.0)]
    stale_image_timeout: f64,
}

impl GuardArgs {
    pub fn config(&self) -> Result<GuardConfig> {
        for (name, bounds) in [("low", &self.action_low), ("high", &self.action_high)] {
            if let Some(b) = bounds.as_ref().filter(|b| b.len() != ACTION_DIM) {
                bail!("--action-{name} takes {ACTION_DIM} values, got {}", b.len());
            }
        }
        if self.stale_image_timeout.is_nan() || self.stale_image_timeout < 0.0 {
            bail!("--stale-image-timeout must be >= 0");
        }
        if !(0.0..=1.0).contains(&self.action_scale) {
            bail!("--action-scale must be in [0, 1]");
        }
        Ok(GuardConfig {
            action_dim: ACTION_DIM,
            action_scale: self.action_scale,
            low: self.action_low.clone(),
            high: self.action_high.clone(),
            on_violation: self.limit_violation,
            stale_timeout: self.stale_image_timeout,
            workspace: None,
        })
    }
}
