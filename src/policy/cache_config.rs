//! The knobs of VLA-Cache and the gate, in one place: each knob's name, description and
//! range ([`KNOBS`]), the model families' defaults, the user's overrides over them, and the
//! one validation that the engine, the node's parameters, the CLI and replay all go through.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use super::layer_schedule::{default_attention_layer, default_reuse_layers};

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CacheMode {
    /// Every step computes every token.
    #[default]
    Full,
    /// VLA-Cache: reuse whenever the previous step left a cache.
    VlaCache,
    /// VLA-Cache, but the margin gate drops the cache when confidence falls below θ_m.
    Gated,
}

snake_case_from_str!(
    CacheMode,
    "cache mode",
    "full" => CacheMode::Full,
    "vla_cache" => CacheMode::VlaCache,
    "gated" => CacheMode::Gated
);

/// How θ_m is set.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ThresholdMode {
    /// The configured θ_m, as in the paper.
    #[default]
    Fixed,
    /// A running quantile of the recent margins, so that `target_gate_rate` of the steps
    /// recompute.
    Quantile,
}

/// Which margin decides a step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateMode {
    /// The previous step's margin decides whether this step may reuse (the paper; a one-step
    /// lag).
    #[default]
    Previous,
    /// As `previous`, and a cached step whose own margin falls below θ_m is recomputed in
    /// full before its action is published.
    Verify,
}

snake_case_from_str!(
    ThresholdMode,
    "margin threshold mode",
    "fixed" => ThresholdMode::Fixed,
    "quantile" => ThresholdMode::Quantile
);
snake_case_from_str!(
    GateMode,
    "gate mode",
    "previous" => GateMode::Previous,
    "verify" => GateMode::Verify
);

/// The values a knob takes; `ros2 param describe` shows the numeric ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Range {
    None,
    Float(f64, f64),
    Int(i64, i64),
}

impl Range {
    /// Refuses a value outside the range, naming the knob.
    pub fn check(&self, name: &str, value: f64) -> Result<()> {
        let (lo, hi) = match *self {
            Range::None => return Ok(()),
            Range::Float(lo, hi) => (lo, hi),
            Range::Int(lo, hi) => (lo as f64, hi as f64),
        };
        if !value.is_finite() || !(lo..=hi).contains(&value) {
            bail!("{name} {value} is outside [{lo}, {hi}]");
        }
        Ok(())
    }
}

pub struct Knob {
    pub name: &'static str,
    pub description: &'static str,
    pub range: Range,
}

/// Patch counts are per image; a 4096-patch grid is far past any published tower.
const MAX_PATCHES: i64 = 4096;

pub const MODE: Knob = Knob {
    name: "cache_mode",
    description: "full | vla_cache | gated",
    range: Range::None,
};
pub const MARGIN_THRESHOLD: Knob = Knob {
    name: "margin_threshold",
    description: "θ_m in [0, 1]: the gate drops the cache when the previous step's margin is \
                  below it (default 0.65; 0.50 for OpenVLA-OFT checkpoints)",
    range: Range::Float(0.0, 1.0),
};
pub const SIMILARITY_THRESHOLD: Knob = Knob {
    name: "similarity_threshold",
    description: "in [0, 1]: patch cosine similarity above which a patch counts as static \
                  (default 0.996)",
    range: Range::Float(0.0, 1.0),
};
pub const MAX_REUSED_PATCHES: Knob = Knob {
    name: "max_reused_patches",
    description: "in [0, 4096]: static patches reused at most, per image (default 120; 150 \
                  for OpenVLA-OFT; both of 256 patches, scaled to the model's patch grid)",
    range: Range::Int(0, MAX_PATCHES),
};
pub const TASK_RELEVANT_PATCHES: Knob = Knob {
    name: "task_relevant_patches",
    description: "in [0, 4096]: the most attended patches, never reused, per image (default \
                  120; 100 for OpenVLA-OFT; scaled likewise)",
    range: Range::Int(0, MAX_PATCHES),
};
pub const ATTENTION_LAYER: Knob = Knob {
    name: "attention_layer",
    description: "LLM layer whose attention ranks task relevance; -1 (or unset): 15/32 of the \
                  depth",
    range: Range::Int(-1, 1 << 16),
};
pub const REUSE_LAYERS: Knob = Knob {
    name: "reuse_layers",
    description: "LLM layers (1..depth) where reuse applies; empty (or unset): [2,6,9,11]/32 \
                  of the depth",
    range: Range::None,
};
pub const GROWTH_SMOOTHING: Knob = Knob {
    name: "growth_smoothing",
    description: "in [0, 1]: damping of upward steps of the per-layer reuse proportions \
                  (default 0.55)",
    range: Range::Float(0.0, 1.0),
};

pub const MARGIN_THRESHOLD_MODE: Knob = Knob {
    name: "margin_threshold_mode",
    description: "fixed | quantile: θ_m as set, or a running quantile of the recent margins \
                  so that target_gate_rate of the steps recompute (default fixed)",
    range: Range::None,
};
pub const GATE_MODE: Knob = Knob {
    name: "gate_mode",
    description: "previous | verify: the previous step's margin gates this one (the paper), \
                  or also recompute in full a cached step whose own margin is below θ_m \
                  before publishing it (default previous)",
    range: Range::None,
};
pub const TARGET_GATE_RATE: Knob = Knob {
    name: "target_gate_rate",
    description: "in [0, 1]: quantile mode's share of steps that recompute (default 0.2)",
    range: Range::Float(0.0, 1.0),
};
pub const MARGIN_WINDOW: Knob = Knob {
    name: "margin_window",
    description: "in [1, 100000]: quantile mode's window, in steps (default 100)",
    range: Range::Int(1, 100_000),
};
pub const MARGIN_THRESHOLD_FLOOR: Knob = Knob {
    name: "margin_threshold_floor",
    description: "in [0, 1]: quantile mode's lowest θ_m (default 0.05)",
    range: Range::Float(0.0, 1.0),
};
pub const MARGIN_THRESHOLD_CEILING: Knob = Knob {
    name: "margin_threshold_ceiling",
    description: "in [0, 1]: quantile mode's highest θ_m (default 0.95)",
    range: Range::Float(0.0, 1.0),
};
pub const MARGIN_WINDOW_PER_EPISODE: Knob = Knob {
    name: "margin_window_per_episode",
    description: "quantile mode: start each episode with an empty window (default true), \
                  or carry the margins over",
    range: Range::None,
};

pub const KNOBS: [&Knob; 15] = [
    &MODE,
    &MARGIN_THRESHOLD,
    &SIMILARITY_THRESHOLD,
    &MAX_REUSED_PATCHES,
    &TASK_RELEVANT_PATCHES,
    &ATTENTION_LAYER,
    &REUSE_LAYERS,
    &GROWTH_SMOOTHING,
    &MARGIN_THRESHOLD_MODE,
    &GATE_MODE,
    &TARGET_GATE_RATE,
    &MARGIN_WINDOW,
    &MARGIN_THRESHOLD_FLOOR,
    &MARGIN_THRESHOLD_CEILING,
    &MARGIN_WINDOW_PER_EPISODE,
];

/// The knobs of VLA-Cache and the gate; `None` layers take the depth-scaled defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct CacheConfig {
    pub mode: CacheMode,
    pub margin_threshold: f32,
    pub similarity_threshold: f32,
    pub max_reused_patches: usize,
    pub task_relevant_patches: usize,
    pub attention_layer: Option<usize>,
    pub reuse_layers: Option<Vec<usize>>,
    pub growth_smoothing: f32,
    pub margin_threshold_mode: ThresholdMode,
    pub gate_mode: GateMode,
    pub target_gate_rate: f32,
    pub margin_window: usize,
    pub margin_threshold_floor: f32,
    pub margin_threshold_ceiling: f32,
    pub margin_window_per_episode: bool,
}

impl Default for CacheConfig {
    /// OpenVLA's settings in the papers, for a 16 x 16 patch grid.
    fn default() -> Self {
        Self {
            mode: CacheMode::Gated,
            margin_threshold: 0.65,
            similarity_threshold: 0.996,
            max_reused_patches: 120,
            task_relevant_patches: 120,
            attention_layer: None,
            reuse_layers: None,
            growth_smoothing: 0.55,
            margin_threshold_mode: ThresholdMode::Fixed,
            gate_mode: GateMode::Previous,
            target_gate_rate: 0.2,
            margin_window: 100,
            margin_threshold_floor: 0.05,
            margin_threshold_ceiling: 0.95,
            margin_window_per_episode: true,
        }
    }
}

/// Patches per image that the papers' patch counts are given for (a 16 x 16 grid).
const PAPER_PATCHES: usize = 256;

/// The layers a configuration resolves to at one LLM depth.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ResolvedLayers {
    pub attention_layer: usize,
    pub reuse_layers: Vec<usize>,
}

impl CacheConfig {
    /// The gated paper's OpenVLA-OFT settings: θ_m 0.50, per image 150 static and 100
    /// task-relevant patches.
    pub fn oft_default() -> Self {
        Self {
            margin_threshold: 0.5,
            max_reused_patches: 150,
            task_relevant_patches: 100,
            ..Self::default()
        }
    }

    /// The defaults of a model family (OFT or OpenVLA), with the patch counts scaled from
    /// the papers' 256 patches per image to the model's grid: 120 of 256 stays 120 of 256,
    /// and becomes 30 of an 8 x 8 grid.
    pub fn for_model(oft: bool, patches_per_image: usize) -> Self {
        let base = if oft {
            Self::oft_default()
        } else {
            Self::default()
        };
        let scale = |n: usize| (n * patches_per_image + PAPER_PATCHES / 2) / PAPER_PATCHES;
        Self {
            max_reused_patches: scale(base.max_reused_patches),
            task_relevant_patches: scale(base.task_relevant_patches),
            ..base
        }
    }

    /// Every value within its knob's range.
    pub fn check_ranges(&self) -> Result<()> {
        let values = [
            (&MARGIN_THRESHOLD, f64::from(self.margin_threshold)),
            (&SIMILARITY_THRESHOLD, f64::from(self.similarity_threshold)),
            (&MAX_REUSED_PATCHES, self.max_reused_patches as f64),
            (&TASK_RELEVANT_PATCHES, self.task_relevant_patches as f64),
            (&GROWTH_SMOOTHING, f64::from(self.growth_smoothing)),
            (&TARGET_GATE_RATE, f64::from(self.target_gate_rate)),
            (&MARGIN_WINDOW, self.margin_window as f64),
            (
                &MARGIN_THRESHOLD_FLOOR,
                f64::from(self.margin_threshold_floor),
            ),
            (
                &MARGIN_THRESHOLD_CEILING,
                f64::from(self.margin_threshold_ceiling),
            ),
        ];
        for (knob, value) in values {
            knob.range.check(knob.name, value)?;
        }
        if self.margin_threshold_floor > self.margin_threshold_ceiling {
            bail!(
                "margin_threshold_floor {} is above margin_threshold_ceiling {}",
                self.margin_threshold_floor,
                self.margin_threshold_ceiling
            );
        }
        Ok(())
    }

    /// Checks every knob, and the layers against an LLM of `depth` layers, which they
    /// resolve to.
    pub fn validate(&self, depth: usize) -> Result<ResolvedLayers> {
        self.check_ranges()?;
        let attention_layer = self
            .attention_layer
            .unwrap_or_else(|| default_attention_layer(depth));
        if attention_layer >= depth {
            bail!("attention_layer {attention_layer} is not a layer of this {depth}-layer LLM");
        }
        let reuse_layers = self
            .reuse_layers
            .clone()
            .unwrap_or_else(|| default_reuse_layers(depth));
        if let Some(&bad) = reuse_layers.iter().find(|&&l| l == 0 || l >= depth) {
            bail!("reuse layer {bad} is outside 1..{depth}");
        }
        Ok(ResolvedLayers {
            attention_layer,
            reuse_layers,
        })
    }
}

/// What a user set; everything left `None` takes the model family's default.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CacheOverrides {
    pub mode: Option<CacheMode>,
    pub margin_threshold: Option<f32>,
    pub similarity_threshold: Option<f32>,
    pub max_reused_patches: Option<usize>,
    pub task_relevant_patches: Option<usize>,
    pub attention_layer: Option<usize>,
    pub reuse_layers: Option<Vec<usize>>,
    pub growth_smoothing: Option<f32>,
    pub margin_threshold_mode: Option<ThresholdMode>,
    pub gate_mode: Option<GateMode>,
    pub target_gate_rate: Option<f32>,
    pub margin_window: Option<usize>,
    pub margin_threshold_floor: Option<f32>,
    pub margin_threshold_ceiling: Option<f32>,
    pub margin_window_per_episode: Option<bool>,
}

impl CacheOverrides {
    /// The overrides over `defaults`.
    pub fn over(&self, defaults: CacheConfig) -> CacheConfig {
        CacheConfig {
            mode: self.mode.unwrap_or(defaults.mode),
            margin_threshold: self.margin_threshold.unwrap_or(defaults.margin_threshold),
            similarity_threshold: self
                .similarity_threshold
                .unwrap_or(defaults.similarity_threshold),
            max_reused_patches: self
                .max_reused_patches
                .unwrap_or(defaults.max_reused_patches),
            task_relevant_patches: self
                .task_relevant_patches
                .unwrap_or(defaults.task_relevant_patches),
            attention_layer: self.attention_layer.or(defaults.attention_layer),
            reuse_layers: self.reuse_layers.clone().or(defaults.reuse_layers),
            growth_smoothing: self.growth_smoothing.unwrap_or(defaults.growth_smoothing),
            margin_threshold_mode: self
                .margin_threshold_mode
                .unwrap_or(defaults.margin_threshold_mode),
            gate_mode: self.gate_mode.unwrap_or(defaults.gate_mode),
            target_gate_rate: self.target_gate_rate.unwrap_or(defaults.target_gate_rate),
            margin_window: self.margin_window.unwrap_or(defaults.margin_window),
            margin_threshold_floor: self
                .margin_threshold_floor
                .unwrap_or(defaults.margin_threshold_floor),
            margin_threshold_ceiling: self
                .margin_threshold_ceiling
                .unwrap_or(defaults.margin_threshold_ceiling),
            margin_window_per_episode: self
                .margin_window_per_episode
                .unwrap_or(defaults.margin_window_per_episode),
        }
    }
}

/// One gated configuration that replay, calibration and the simulator evaluate: the paper's
/// gate at a fixed θ_m, the same-step verification at a fixed θ_m, or a quantile θ_m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "gate", rename_all = "snake_case")]
pub enum GatedRun {
    Previous { margin_threshold: f32 },
    Verify { margin_threshold: f32 },
    Quantile { target_gate_rate: f32 },
}

impl GatedRun {
    /// `base` with this run's gate.
    pub fn apply(&self, base: &CacheConfig) -> CacheConfig {
        let gated = CacheConfig {
            mode: CacheMode::Gated,
            ..base.clone()
        };
        match *self {
            Self::Previous { margin_threshold } => CacheConfig {
                margin_threshold,
                margin_threshold_mode: ThresholdMode::Fixed,
                gate_mode: GateMode::Previous,
                ..gated
            },
            Self::Verify { margin_threshold } => CacheConfig {
                margin_threshold,
                margin_threshold_mode: ThresholdMode::Fixed,
                gate_mode: GateMode::Verify,
                ..gated
            },
            Self::Quantile { target_gate_rate } => CacheConfig {
                target_gate_rate,
                margin_threshold_mode: ThresholdMode::Quantile,
                gate_mode: GateMode::Previous,
                ..gated
            },
        }
    }

    /// The fixed θ_m, if this run has one.
    pub fn fixed_threshold(&self) -> Option<f32> {
        match *self {
            Self::Previous { margin_threshold } | Self::Verify { margin_threshold } => {
                Some(margin_threshold)
            }
            Self::Quantile { .. } => None,
        }
    }

    /// A name usable in ROS topic names: `gated_0_65`, `verify_0_65`, `quantile_0_2`.
    pub fn name(&self) -> String {
        let (prefix, value) = match *self {
            Self::Previous { margin_threshold } => ("gated", margin_threshold),
            Self::Verify { margin_threshold } => ("verify", margin_threshold),
            Self::Quantile { target_gate_rate } => ("quantile", target_gate_rate),
        };
        format!("{prefix}_{}", format!("{value}").replace(['.', '-'], "_"))
    }

    /// For tables and legends: `gated θ_m=0.65`, `verify θ_m=0.65`, `quantile rate=0.2`.
    pub fn label(&self) -> String {
        match *self {
            Self::Previous { margin_threshold } => format!("gated θ_m={margin_threshold}"),
            Self::Verify { margin_threshold } => format!("verify θ_m={margin_threshold}"),
            Self::Quantile { target_gate_rate } => format!("quantile rate={target_gate_rate}"),
        }
    }

    /// The runs of a grid: the paper's gate at each θ_m, verify at each of its θ_m, the
    /// quantile at each target rate.
    pub fn grid(thresholds: &[f32], verify: &[f32], rates: &[f32]) -> Vec<Self> {
        let previous = thresholds
            .iter()
            .map(|&margin_threshold| Self::Previous { margin_threshold });
        let verified = verify
            .iter()
            .map(|&margin_threshold| Self::Verify { margin_threshold });
        let quantile = rates
            .iter()
            .map(|&target_gate_rate| Self::Quantile { target_gate_rate });
        previous.chain(verified).chain(quantile).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn family_defaults_scale_to_the_patch_grid() {
        let openvla = CacheConfig::for_model(false, 256);
        assert_eq!(openvla, CacheConfig::default());
        let small = CacheConfig::for_model(false, 64);
        assert_eq!(
            (small.max_reused_patches, small.task_relevant_patches),
            (30, 30)
        );
        let oft = CacheConfig::for_model(true, 256);
        assert_eq!(oft.margin_threshold, 0.5);
        assert_eq!(
            (oft.max_reused_patches, oft.task_relevant_patches),
            (150, 100)
        );
    }

    #[test]
    fn overrides_win_and_the_rest_is_the_family_default() {
        let overrides = CacheOverrides {
            margin_threshold: Some(0.3),
            reuse_layers: Some(vec![1, 2]),
            ..CacheOverrides::default()
        };
        let config = overrides.over(CacheConfig::for_model(true, 256));
        assert_eq!(config.margin_threshold, 0.3);
        assert_eq!(config.reuse_layers, Some(vec![1, 2]));
        assert_eq!(config.max_reused_patches, 150);
        assert_eq!(config.mode, CacheMode::Gated);
    }

    #[test]
    fn validation_names_the_knob_and_resolves_the_layers() {
        let ok = CacheConfig::default().validate(32).unwrap();
        assert_eq!(ok.attention_layer, 15);
        assert_eq!(ok.reuse_layers, vec![2, 6, 9, 11]);
        let cases = [
            (
                CacheConfig {
                    margin_threshold: 1.5,
                    ..CacheConfig::default()
                },
                "margin_threshold",
            ),
            (
                CacheConfig {
                    margin_threshold: f32::NAN,
                    ..CacheConfig::default()
                },
                "margin_threshold",
            ),
            (
                CacheConfig {
                    similarity_threshold: -0.1,
                    ..CacheConfig::default()
                },
                "similarity_threshold",
            ),
            (
                CacheConfig {
                    max_reused_patches: 5000,
                    ..CacheConfig::default()
                },
                "max_reused_patches",
            ),
            (
                CacheConfig {
                    attention_layer: Some(8),
                    ..CacheConfig::default()
                },
                "attention_layer 8",
            ),
            (
                CacheConfig {
                    reuse_layers: Some(vec![0, 2]),
                    ..CacheConfig::default()
                },
                "reuse layer 0",
            ),
        ];
        for (config, named) in cases {
            let err = config.validate(8).unwrap_err().to_string();
            assert!(err.contains(named), "{err:?} should name {named}");
        }
    }
}
