//! The knobs of VLA-Cache and the gate, declared once (`cache_knobs!`): the configuration,
//! its defaults and the model families', the user's overrides over them, each knob's name,
//! range and help ([`KNOBS`]), and the one validation that the engine, the node's
//! parameters, the CLI and replay all go through.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::knobs::{choice_knob_type, KnobType};
pub use super::knobs::{Knob, KnobKind, KnobValue, Range};
use super::layer_schedule::{default_attention_layer, default_reuse_layers};
pub use super::scene_gate::SceneGate;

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

/// What stage 1 compares a patch of the new frame with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StaticReference {
    /// The previous frame (the paper): a slow change passes every pairwise test.
    #[default]
    Previous,
    /// The frame the patch's K/V were computed from ([`super::patch_anchors`]): the change
    /// adds up until it crosses the threshold.
    Anchor,
}

snake_case_from_str!(
    StaticReference,
    "static reference",
    "previous" => StaticReference::Previous,
    "anchor" => StaticReference::Anchor
);

choice_knob_type!(
    CacheMode,
    ThresholdMode,
    GateMode,
    StaticReference,
    SceneGate
);

/// Patch counts are per image; a 4096-patch grid is far past any published tower.
const MAX_PATCHES: i64 = 4096;

/// Declares every knob once: the field of [`CacheConfig`] and its default, the optional
/// field of [`CacheOverrides`], and the [`Knob`] (name, range, what it does) from which the
/// node's parameters and the `gvla` flags are made.
macro_rules! cache_knobs {
    ($(
        $(#[$doc:meta])*
        $field:ident: $ty:ty = $default:expr,
        $knob:ident = $name:literal, $range:expr, $description:literal;
    )+) => {
        /// The knobs of VLA-Cache and the gate; `None` layers take the depth-scaled defaults.
        #[derive(Debug, Clone, PartialEq)]
        pub struct CacheConfig {
            $($(#[$doc])* pub $field: $ty,)+
        }

        impl Default for CacheConfig {
            /// OpenVLA's settings in the papers, for a 16 x 16 patch grid.
            fn default() -> Self {
                Self { $($field: $default,)+ }
            }
        }

        /// What a user set; everything left `None` takes the model family's default.
        #[derive(Debug, Clone, Default, PartialEq)]
        pub struct CacheOverrides {
            $(pub $field: Option<$ty>,)+
        }

        impl CacheOverrides {
            /// The overrides over `defaults`.
            pub fn over(&self, defaults: CacheConfig) -> CacheConfig {
                CacheConfig {
                    $($field: self.$field.clone().unwrap_or(defaults.$field),)+
                }
            }

            /// Overrides the knob `name`.
            pub fn set(&mut self, name: &str, value: &KnobValue) -> Result<()> {
                match name {
                    $($name => self.$field = Some(from_value(name, value)?),)+
                    other => bail!("unknown cache knob {other:?}"),
                }
                Ok(())
            }
        }

        impl CacheConfig {
            /// The value of the knob `name`.
            pub fn get(&self, name: &str) -> Option<KnobValue> {
                match name {
                    $($name => Some(self.$field.to_value()),)+
                    _ => None,
                }
            }

            /// Sets the knob `name`, unchecked against the others (see [`Self::check_ranges`]).
            pub fn set(&mut self, name: &str, value: &KnobValue) -> Result<()> {
                match name {
                    $($name => self.$field = from_value(name, value)?,)+
                    other => bail!("unknown cache knob {other:?}"),
                }
                Ok(())
            }
        }

        $(pub const $knob: Knob = Knob {
            name: $name,
            description: $description,
            range: $range,
            kind: <$ty as KnobType>::KIND,
        };)+

        pub const KNOBS: &[&Knob] = &[$(&$knob),+];
    };
}

fn from_value<T: KnobType>(name: &str, value: &KnobValue) -> Result<T> {
    T::from_value(value).with_context(|| name.to_string())
}

cache_knobs! {
    mode: CacheMode = CacheMode::Gated,
        MODE = "cache_mode", Range::None,
        "every token every step, VLA-Cache's reuse, or reuse behind the margin gate";
    margin_threshold: f32 = 0.65,
        MARGIN_THRESHOLD = "margin_threshold", Range::Float(0.0, 1.0),
        "θ_m: the gate drops the cache when the previous step's margin is below it";
    similarity_threshold: f32 = 0.996,
        SIMILARITY_THRESHOLD = "similarity_threshold", Range::Float(0.0, 1.0),
        "patch cosine similarity above which a patch counts as static";
    max_reused_patches: usize = 120,
        MAX_REUSED_PATCHES = "max_reused_patches", Range::Int(0, MAX_PATCHES),
        "static patches reused at most, per image; given for 256 patches, scaled to the \
         model's patch grid";
    task_relevant_patches: usize = 120,
        TASK_RELEVANT_PATCHES = "task_relevant_patches", Range::Int(0, MAX_PATCHES),
        "the most attended patches, never reused, per image; scaled likewise";
    attention_layer: Option<usize> = None,
        ATTENTION_LAYER = "attention_layer", Range::Int(-1, 1 << 16),
        "LLM layer whose attention ranks task relevance; -1: 15/32 of the depth";
    reuse_layers: Option<Vec<usize>> = None,
        REUSE_LAYERS = "reuse_layers", Range::None,
        "LLM layers (1..depth) where reuse applies; empty: [2,6,9,11]/32 of the depth";
    growth_smoothing: f32 = 0.55,
        GROWTH_SMOOTHING = "growth_smoothing", Range::Float(0.0, 1.0),
        "damping of upward steps of the per-layer reuse proportions";
    margin_threshold_mode: ThresholdMode = ThresholdMode::Fixed,
        MARGIN_THRESHOLD_MODE = "margin_threshold_mode", Range::None,
        "θ_m as set, or a running quantile of the recent margins so that target_gate_rate \
         of the steps recompute";
    gate_mode: GateMode = GateMode::Previous,
        GATE_MODE = "gate_mode", Range::None,
        "the previous step's margin gates this one (the paper), or also recompute in full a \
         cached step whose own margin is below θ_m before publishing it";
    target_gate_rate: f32 = 0.2,
        TARGET_GATE_RATE = "target_gate_rate", Range::Float(0.0, 1.0),
        "quantile mode's share of steps that recompute";
    margin_window: usize = 100,
        MARGIN_WINDOW = "margin_window", Range::Int(1, 100_000),
        "quantile mode's window, in steps";
    margin_threshold_floor: f32 = 0.05,
        MARGIN_THRESHOLD_FLOOR = "margin_threshold_floor", Range::Float(0.0, 1.0),
        "quantile mode's lowest θ_m";
    margin_threshold_ceiling: f32 = 0.95,
        MARGIN_THRESHOLD_CEILING = "margin_threshold_ceiling", Range::Float(0.0, 1.0),
        "quantile mode's highest θ_m";
    margin_window_per_episode: bool = true,
        MARGIN_WINDOW_PER_EPISODE = "margin_window_per_episode", Range::None,
        "quantile mode: start each episode with an empty window (true), or carry the margins \
         over";
    static_reference: StaticReference = StaticReference::Previous,
        STATIC_REFERENCE = "static_reference", Range::None,
        "what stage 1 compares each patch with: the previous frame (the paper), or the frame \
         its K/V were computed from, so that a slow change adds up against \
         similarity_threshold";
    max_reuse_age: usize = 0,
        MAX_REUSE_AGE = "max_reuse_age", Range::Int(0, 100_000),
        "steps in a row a patch may be reused before it is computed again; 0: no limit";
    scene_gate: SceneGate = SceneGate::Off,
        SCENE_GATE = "scene_gate", Range::None,
        "gated mode: also drop the cache before a step whose patches to reuse drifted from \
         the frame their K/V came from: by the largest drift, or the drifts weighted by the \
         task attention";
    scene_gate_threshold: f32 = 0.02,
        SCENE_GATE_THRESHOLD = "scene_gate_threshold", Range::Float(0.0, 1.0),
        "the scene gate drops the cache when its signal (1 - cosine similarity) is above this";
}

/// A knob's help: what it does and its defaults (OpenVLA's, and OpenVLA-OFT's where they
/// differ).
pub fn help(knob: &Knob) -> String {
    let of = |config: CacheConfig| config.get(knob.name).expect("a knob of the table");
    let (openvla, oft) = (of(CacheConfig::default()), of(CacheConfig::oft_default()));
    let defaults = if openvla == oft {
        openvla.to_string()
    } else {
        format!("{openvla}; {oft} for OpenVLA-OFT")
    };
    knob.help_with(&defaults)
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
        for knob in KNOBS {
            if let Some(value) = self.get(knob.name).and_then(|v| v.number()) {
                knob.range.check(knob.name, value)?;
            }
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
    fn every_knob_of_the_table_reads_and_writes_its_field() {
        let oft = CacheConfig::oft_default();
        let mut config = CacheConfig::default();
        let mut overrides = CacheOverrides::default();
        for knob in KNOBS {
            let value = oft.get(knob.name).unwrap();
            config.set(knob.name, &value).unwrap();
            overrides.set(knob.name, &value).unwrap();
            let discriminant = std::mem::discriminant::<KnobKind>;
            assert_eq!(
                discriminant(&knob.kind),
                discriminant(&kind_of(&value)),
                "{}",
                knob.name
            );
        }
        assert_eq!(config, oft);
        assert_eq!(overrides.over(CacheConfig::default()), oft);
        assert!(config.set("no_such_knob", &KnobValue::Bool(true)).is_err());
    }

    fn kind_of(value: &KnobValue) -> KnobKind {
        match value {
            KnobValue::Bool(_) => KnobKind::Bool,
            KnobValue::Float(_) => KnobKind::Float,
            KnobValue::Int(_) => KnobKind::Int,
            KnobValue::Choice(_) => KnobKind::Choice(&[]),
            KnobValue::IntList(_) => KnobKind::IntList,
        }
    }

    #[test]
    fn the_help_carries_range_choices_and_both_families_defaults() {
        assert_eq!(
            help(&MARGIN_THRESHOLD),
            "in [0, 1]: θ_m: the gate drops the cache when the previous step's margin is \
             below it (default 0.65; 0.5 for OpenVLA-OFT)"
        );
        assert!(help(&MODE).starts_with("full | vla_cache | gated: "));
        assert!(help(&MODE).ends_with("(default gated)"));
    }

    #[test]
    fn overrides_win_and_the_rest_is_the_family_default() {
        let overrides = CacheOverrides {
            margin_threshold: Some(0.3),
            reuse_layers: Some(Some(vec![1, 2])),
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
