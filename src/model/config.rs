//! `config.json` of a published OpenVLA snapshot, and the vision tower presets.
//!
//! Keys missing from `text_config` take Hugging Face `LlamaConfig` defaults, because OpenVLA's
//! config builds `text_config` on top of a default `LlamaConfig` and the reference behaves so.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::Deserialize;

/// The top-level OpenVLA (Prismatic) configuration.
#[derive(Debug, Clone, Deserialize)]
pub struct OpenVlaConfig {
    pub timm_model_ids: Vec<String>,
    pub use_fused_vision_backbone: bool,
    #[serde(default)]
    pub image_sizes: Vec<usize>,
    #[serde(default)]
    pub timm_override_act_layers: Vec<Option<String>>,
    #[serde(default = "default_action_bins")]
    pub n_action_bins: usize,
    #[serde(default)]
    pub pad_to_multiple_of: usize,
    #[serde(default)]
    pub norm_stats: BTreeMap<String, DatasetStatistics>,
    pub text_config: TextConfig,
    /// One entry per `timm_model_ids` entry, for ids that have no built-in preset.
    #[serde(default)]
    pub vision_configs: Vec<VisionConfigEntry>,
}

fn default_action_bins() -> usize {
    256
}

/// `text_config`: the Llama backbone, with `LlamaConfig`'s defaults.
#[derive(Debug, Clone, Deserialize)]
pub struct TextConfig {
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_ffn")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    pub num_key_value_heads: Option<usize>,
    #[serde(default = "d_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "d_theta")]
    pub rope_theta: f64,
    #[serde(default = "d_max_pos")]
    pub max_position_embeddings: usize,
    pub pad_token_id: Option<u32>,
    pub rope_scaling: Option<serde_json::Value>,
    pub hidden_act: Option<String>,
}

fn d_vocab() -> usize {
    32000
}
fn d_hidden() -> usize {
    4096
}
fn d_ffn() -> usize {
    11008
}
fn d_layers() -> usize {
    32
}
fn d_heads() -> usize {
    32
}
fn d_eps() -> f64 {
    1e-6
}
fn d_theta() -> f64 {
    10000.0
}
fn d_max_pos() -> usize {
    2048
}

impl TextConfig {
    pub fn num_kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    fn validate(&self) -> Result<()> {
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            bail!(
                "text_config.hidden_size {} is not a multiple of text_config.num_attention_heads {}",
                self.hidden_size,
                self.num_attention_heads
            );
        }
        if !self.num_attention_heads.is_multiple_of(self.num_kv_heads()) {
            bail!(
                "text_config.num_attention_heads {} is not a multiple of text_config.num_key_value_heads {}",
                self.num_attention_heads,
                self.num_kv_heads()
            );
        }
        if self.rope_scaling.as_ref().is_some_and(|v| !v.is_null()) {
            bail!("text_config.rope_scaling is not supported (Llama-2 checkpoints have none)");
        }
        if let Some(act) = &self.hidden_act {
            if act != "silu" {
                bail!("text_config.hidden_act {act:?} is not supported (expected \"silu\")");
            }
        }
        Ok(())
    }
}

/// `norm_stats[key]` (and `dataset_statistics.json[key]`).
#[derive(Debug, Clone, Deserialize)]
pub struct DatasetStatistics {
    pub action: ActionStatistics,
    /// Proprioception statistics (OpenVLA-OFT normalizes its proprio input with them).
    #[serde(default)]
    pub proprio: Option<ActionStatistics>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct ActionStatistics {
    pub q01: Vec<f64>,
    pub q99: Vec<f64>,
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// The ViT activation; timm's `gelu` is exact (erf), `gelu_tanh` the tanh approximation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VitActivation {
    Gelu,
    GeluTanh,
}

impl VitActivation {
    fn from_timm_name(name: &str) -> Result<Self> {
        match name {
            "gelu" => Ok(Self::Gelu),
            "gelu_tanh" | "gelu_pytorch_tanh" => Ok(Self::GeluTanh),
            other => bail!("unsupported act_layer {other:?} (expected \"gelu\" or \"gelu_tanh\")"),
        }
    }
}

/// One `vision_configs` entry as written in `config.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct VisionConfigEntry {
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_hidden_dim: usize,
    pub patch_size: usize,
    pub image_size: usize,
    pub num_reg_tokens: usize,
    pub class_token: bool,
    pub layer_scale: bool,
    pub act_layer: String,
    /// Normalization; when absent, `preprocessor_config.json` or the family default applies.
    pub image_mean: Option<[f32; 3]>,
    pub image_std: Option<[f32; 3]>,
}

/// A resolved timm-style ViT tower.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionTowerConfig {
    pub timm_id: String,
    pub embed_dim: usize,
    pub depth: usize,
    pub num_heads: usize,
    pub mlp_hidden_dim: usize,
    pub patch_size: usize,
    pub image_size: usize,
    pub num_reg_tokens: usize,
    pub class_token: bool,
    pub layer_scale: bool,
    pub act: VitActivation,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
}

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// OpenVLA's end-effector action, one token each: x, y, z, roll, pitch, yaw, gripper
/// (Action.msg's size).
pub const ACTION_DIM: usize = 7;
/// The gripper's place in the action: last.
pub const GRIPPER: usize = ACTION_DIM - 1;

/// The side of the square image every published OpenVLA tower takes.
pub const OPENVLA_IMAGE_SIZE: usize = 224;
pub const SIGLIP_MEAN: [f32; 3] = [0.5, 0.5, 0.5];
pub const SIGLIP_STD: [f32; 3] = [0.5, 0.5, 0.5];

impl VisionTowerConfig {
    /// Built-in presets for the timm ids that published OpenVLA checkpoints use.
    pub fn preset(timm_id: &str) -> Option<Self> {
        let base = timm_id.split('.').next().unwrap_or(timm_id);
        let tower = match base {
            "vit_large_patch14_reg4_dinov2" => Self {
                timm_id: timm_id.to_string(),
                embed_dim: 1024,
                depth: 24,
                num_heads: 16,
                mlp_hidden_dim: 4096,
                patch_size: 14,
                image_size: OPENVLA_IMAGE_SIZE,
                num_reg_tokens: 4,
                class_token: true,
                layer_scale: true,
                act: VitActivation::Gelu,
                image_mean: IMAGENET_MEAN,
                image_std: IMAGENET_STD,
            },
            "vit_so400m_patch14_siglip_224" => Self {
                timm_id: timm_id.to_string(),
                embed_dim: 1152,
                depth: 27,
                num_heads: 16,
                mlp_hidden_dim: 4304,
                patch_size: 14,
                image_size: OPENVLA_IMAGE_SIZE,
                num_reg_tokens: 0,
                class_token: false,
                layer_scale: false,
                act: VitActivation::Gelu,
                image_mean: SIGLIP_MEAN,
                image_std: SIGLIP_STD,
            },
            _ => return None,
        };
        Some(tower)
    }

    fn from_entry(timm_id: &str, entry: &VisionConfigEntry) -> Result<Self> {
        let siglip_like = timm_id.contains("siglip");
        let (mean, std) = if siglip_like {
            (SIGLIP_MEAN, SIGLIP_STD)
        } else {
            (IMAGENET_MEAN, IMAGENET_STD)
        };
        Ok(Self {
            timm_id: timm_id.to_string(),
            embed_dim: entry.embed_dim,
            depth: entry.depth,
            num_heads: entry.num_heads,
            mlp_hidden_dim: entry.mlp_hidden_dim,
            patch_size: entry.patch_size,
            image_size: entry.image_size,
            num_reg_tokens: entry.num_reg_tokens,
            class_token: entry.class_token,
            layer_scale: entry.layer_scale,
            act: VitActivation::from_timm_name(&entry.act_layer)
                .with_context(|| format!("vision_configs entry for {timm_id:?}: act_layer"))?,
            image_mean: entry.image_mean.unwrap_or(mean),
            image_std: entry.image_std.unwrap_or(std),
        })
    }

    pub fn num_patches(&self) -> usize {
        let side = self.image_size / self.patch_size;
        side * side
    }

    pub fn num_prefix_tokens(&self) -> usize {
        usize::from(self.class_token) + self.num_reg_tokens
    }

    fn validate(&self) -> Result<()> {
        let id = &self.timm_id;
        if self.depth < 2 {
            bail!(
                "vision tower {id:?}: depth {} < 2 (features come from the second-to-last block)",
                self.depth
            );
        }
        if !self.embed_dim.is_multiple_of(self.num_heads) {
            bail!(
                "vision tower {id:?}: embed_dim {} is not a multiple of num_heads {}",
                self.embed_dim,
                self.num_heads
            );
        }
        if self.patch_size == 0 || !self.image_size.is_multiple_of(self.patch_size) {
            bail!(
                "vision tower {id:?}: image_size {} is not a multiple of patch_size {}",
                self.image_size,
                self.patch_size
            );
        }
        Ok(())
    }
}

impl OpenVlaConfig {
    /// Reads `config.json`; errors name the file and the key.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Self::from_json(&text).with_context(|| format!("in {}", path.display()))
    }

    pub fn from_json(text: &str) -> Result<Self> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let config: Self = serde_path_to_error::deserialize(de)
            .map_err(|e| anyhow::anyhow!("key `{}`: {}", e.path(), e.inner()))?;
        config.text_config.validate().context("text_config")?;
        if config.timm_model_ids.is_empty() {
            bail!("key `timm_model_ids`: empty list");
        }
        let expected_towers = if config.use_fused_vision_backbone {
            2
        } else {
            1
        };
        if config.timm_model_ids.len() != expected_towers {
            bail!(
                "key `timm_model_ids`: {} ids, but use_fused_vision_backbone={} needs {}",
                config.timm_model_ids.len(),
                config.use_fused_vision_backbone,
                expected_towers
            );
        }
        if config.n_action_bins < 2 {
            bail!("key `n_action_bins`: {} < 2", config.n_action_bins);
        }
        config.vision_towers()?;
        Ok(config)
    }

    /// The resolved towers, in `timm_model_ids` order: a preset, else the `vision_configs` entry.
    pub fn vision_towers(&self) -> Result<Vec<VisionTowerConfig>> {
        self.timm_model_ids
            .iter()
            .enumerate()
            .map(|(i, id)| {
                let mut tower = match (VisionTowerConfig::preset(id), self.vision_configs.get(i)) {
                    (_, Some(entry)) => VisionTowerConfig::from_entry(id, entry)?,
                    (Some(preset), None) => preset,
                    (None, None) => bail!(
                        "key `timm_model_ids[{i}]`: {id:?} has no built-in preset and `vision_configs[{i}]` is missing"
                    ),
                };
                if let Some(Some(act)) = self.timm_override_act_layers.get(i) {
                    tower.act = VitActivation::from_timm_name(act)
                        .with_context(|| format!("key `timm_override_act_layers[{i}]`"))?;
                }
                if let Some(&size) = self.image_sizes.get(i) {
                    tower.image_size = size;
                }
                tower.validate()?;
                Ok(tower)
            })
            .collect()
    }

    /// V: the tokenizer's vocabulary without the padding rows (32000 for OpenVLA-7B).
    pub fn base_vocab_size(&self) -> usize {
        self.text_config.vocab_size - self.pad_to_multiple_of
    }
}
