//! A small OpenVLA (fused DINOv2-like + SigLIP-like towers, fused-gelu-mlp projector, Llama)
//! built from a `VarMap`, so the inference constructors create trainable variables under the
//! published tensor names.

use anyhow::Result;
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde_json::{json, Value};

use crate::model::config::OpenVlaConfig;
use crate::model::linear::LlmWeights;
use crate::model::llama::Llama;
use crate::model::oft::ProprioProjector;
use crate::model::projector::Projector;
use crate::model::vit::VisionTransformer;
use crate::synthetic::SplitMix;

use super::data::{ACTION_DIM, IMAGE_SIZE};

pub struct Preset {
    pub name: &'static str,
    /// 28-pixel patches: an 8 x 8 grid, a quarter of OpenVLA's 256 tokens per image, which is
    /// what lets a 2-core machine train it in an hour.
    patch_size: usize,
    tower_dim: usize,
    /// Published depth; the last block is stored but never run (Prismatic reads the one before).
    tower_depth: usize,
    tower_heads: usize,
    hidden: usize,
    layers: usize,
    heads: usize,
}

/// `sim-tiny`: the simulator policy; `micro`: the same layout at test speed.
pub const PRESETS: [Preset; 2] = [
    Preset {
        name: "sim-tiny",
        patch_size: 28,
        tower_dim: 48,
        tower_depth: 3,
        tower_heads: 2,
        hidden: 96,
        layers: 3,
        heads: 3,
    },
    Preset {
        name: "micro",
        patch_size: 28,
        tower_dim: 32,
        tower_depth: 2,
        tower_heads: 2,
        hidden: 64,
        layers: 2,
        heads: 2,
    },
];

pub fn preset(name: &str) -> Result<&'static Preset> {
    crate::text_enum::by_name(&PRESETS, name, |p| p.name, "preset")
}

const TOWER_IDS: [&str; 2] = ["sim_vit_dinov2_reg4", "sim_vit_siglip"];
const TOWER_NAMES: [&str; 2] = ["featurizer", "fused_featurizer"];

/// `config.json` as `random_checkpoint` writes it, with the dataset's statistics as
/// `norm_stats[stats_key]`.
pub fn config_json(
    preset: &Preset,
    base_vocab: usize,
    stats_key: &str,
    norm_stats: &Value,
) -> Value {
    let t = preset;
    let tower = |registers: usize, dino: bool| {
        json!({"embed_dim": t.tower_dim, "depth": t.tower_depth, "num_heads": t.tower_heads,
               "mlp_hidden_dim": 4 * t.tower_dim, "patch_size": t.patch_size, "image_size": IMAGE_SIZE,
               "num_reg_tokens": registers, "class_token": dino, "layer_scale": dino,
               "act_layer": "gelu"})
    };
    json!({
        "architectures": ["OpenVLAForActionPrediction"],
        "model_type": "openvla",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "timm_model_ids": TOWER_IDS,
        "image_sizes": [IMAGE_SIZE, IMAGE_SIZE],
        "use_fused_vision_backbone": true,
        "n_action_bins": 256,
        "pad_to_multiple_of": 64,
        "norm_stats": {stats_key: norm_stats},
        "text_config": {"model_type": "llama", "vocab_size": base_vocab + 64, "hidden_size": t.hidden,
                        "intermediate_size": 4 * t.hidden, "num_hidden_layers": t.layers,
                        "num_attention_heads": t.heads, "max_position_embeddings": 2048,
                        "pad_token_id": base_vocab},
        "vision_configs": [tower(4, true), tower(0, false)],
    })
}

/// Frames with their token sequences and the rows that predict the action tokens.
pub struct Batch {
    /// `[b, 224, 224, 3]` RGB bytes as f32.
    pub frames: Tensor,
    /// `[b * text_len]`: BOS, the prompt after BOS and the action inputs, right-padded; the
    /// padding comes after every real row, so causal attention never sees it.
    pub ids: Vec<u32>,
    pub text_len: usize,
    /// Flat indices into the `b * (patches + text_len)` positions (BOS, patches, text).
    pub rows: Tensor,
    /// `[rows]` the action token each row predicts.
    pub targets: Tensor,
    /// OFT's parallel decoding (else OpenVLA's causal teacher forcing).
    pub parallel: Option<ParallelInputs>,
    /// `[b, proprio_dim]` normalized proprio, one row after each sample's patches.
    pub proprio: Option<Tensor>,
}

/// What OFT's bidirectional pass needs beside the ids.
pub struct ParallelInputs {
    /// `[b, text_len, 1]`: 0 at the action placeholders, whose embeddings OFT zeroes, else 1.
    pub kept: Tensor,
    /// `[b, 1, 1, seq]` additive attention mask: -inf at each sequence's padding.
    pub key_padding: Tensor,
}

/// `oft_config.json` of a checkpoint trained with parallel decoding (one camera, OFT's
/// discrete head: its L1 head is not trained here).
pub fn oft_config_json(chunk: usize, proprio_dim: Option<usize>) -> Value {
    json!({"num_images_in_input": 1, "chunk_size": chunk, "action_dim": ACTION_DIM,
           "proprio_dim": proprio_dim.unwrap_or(0), "use_proprio": proprio_dim.is_some(),
           "action_head": "discrete"})
}

/// Where the proprio projector's variables live in the var map; OFT publishes them in a
/// file of their own ([`PROPRIO_FILE`]) without the prefix.
pub const PROPRIO_PREFIX: &str = "proprio_projector.";
pub const PROPRIO_FILE: &str = "proprio_projector.safetensors";

/// The modules of `OpenVla` with their differentiable forwards.
pub struct TrainModel {
    towers: Vec<(VisionTransformer, [f32; 3], [f32; 3])>,
    projector: Projector,
    proprio: Option<ProprioProjector>,
    llm: Llama,
}

impl TrainModel {
    /// Creates (or, when `varmap` already holds them, reuses) every published tensor, and
    /// OFT's proprio projector for `proprio_dim`.
    pub fn new(
        config: &OpenVlaConfig,
        proprio_dim: Option<usize>,
        varmap: &VarMap,
        device: &Device,
    ) -> Result<Self> {
        let vb = VarBuilder::from_varmap(varmap, DType::F32, device);
        let mut towers = Vec::new();
        for (cfg, name) in config.vision_towers()?.iter().zip(TOWER_NAMES) {
            let tvb = vb.pp("vision_backbone").pp(name);
            towers.push((
                VisionTransformer::new(cfg, tvb.clone())?,
                cfg.image_mean,
                cfg.image_std,
            ));
            // The published layout has the last block and the final norm, which never run.
            let (d, last) = (cfg.embed_dim, tvb.pp(format!("blocks.{}", cfg.depth - 1)));
            for (shape, name) in [
                (vec![d], "norm1.weight"),
                (vec![d], "norm1.bias"),
                (vec![3 * d, d], "attn.qkv.weight"),
                (vec![3 * d], "attn.qkv.bias"),
                (vec![d, d], "attn.proj.weight"),
                (vec![d], "attn.proj.bias"),
                (vec![d], "norm2.weight"),
                (vec![d], "norm2.bias"),
                (vec![cfg.mlp_hidden_dim, d], "mlp.fc1.weight"),
                (vec![cfg.mlp_hidden_dim], "mlp.fc1.bias"),
                (vec![d, cfg.mlp_hidden_dim], "mlp.fc2.weight"),
                (vec![d], "mlp.fc2.bias"),
            ] {
                last.get(shape, name)?;
            }
            if cfg.layer_scale {
                last.get(d, "ls1.scale_factor")?;
                last.get(d, "ls2.scale_factor")?;
            }
            tvb.get(d, "norm.weight")?;
            tvb.get(d, "norm.bias")?;
        }
        let vision_dim = towers.iter().map(|t| t.0.config().embed_dim).sum();
        let projector = Projector::new(
            vision_dim,
            config.text_config.hidden_size,
            true,
            vb.pp("projector"),
        )?;
        let hidden = config.text_config.hidden_size;
        let proprio = proprio_dim
            .map(|dim| {
                ProprioProjector::new(dim, hidden, vb.pp(PROPRIO_PREFIX.trim_end_matches('.')))
            })
            .transpose()?;
        let weights = LlmWeights::float(vb.pp("language_model"));
        let llm = Llama::new(&config.text_config, &weights)?;
        Ok(Self {
            towers,
            projector,
            proprio,
            llm,
        })
    }

    /// Teacher-forced logits `[rows, vocab]` of a batch.
    pub fn forward(&self, batch: &Batch) -> Result<Tensor> {
        let (b, l) = (batch.frames.dim(0)?, batch.text_len);
        let frames = &batch.frames;
        // HWC bytes -> CHW in [0, 1], then each tower's normalization, as `normalized_pixels`.
        let pixels = (frames.permute((0, 3, 1, 2))? / 255.0)?;
        let mut features = Vec::new();
        for (vit, mean, std) in &self.towers {
            let mean = Tensor::new(mean, frames.device())?.reshape((1, 3, 1, 1))?;
            let std = Tensor::new(std, frames.device())?.reshape((1, 3, 1, 1))?;
            let normed = pixels
                .broadcast_sub(&mean)?
                .broadcast_div(&std)?
                .contiguous()?;
            features.push(vit.forward_train(&normed)?);
        }
        let mut prefix = vec![self.projector.forward(&Tensor::cat(&features, 2)?)?];
        let hidden = prefix[0].dim(2)?;
        if let (Some(projector), Some(state)) = (&self.proprio, &batch.proprio) {
            prefix.push(projector.forward(state)?.unsqueeze(1)?);
        }
        let mut text = self.llm.embed(&batch.ids)?.reshape((b, l, hidden))?;
        if let Some(parallel) = &batch.parallel {
            text = text.broadcast_mul(&parallel.kept)?;
        }
        // [BOS] + patches (+ proprio) + the rest of the text, as the engine lays it out.
        let mut parts = vec![text.narrow(1, 0, 1)?];
        parts.extend(prefix);
        parts.push(text.narrow(1, 1, l - 1)?);
        let embeddings = Tensor::cat(&parts, 1)?;
        let padding = batch.parallel.as_ref().map(|p| &p.key_padding);
        Ok(self.llm.forward_train(&embeddings, &batch.rows, padding)?)
    }
}

/// Seeded initialization: norms at 1, biases at 0, LayerScale at 0.1, linear and patch weights
/// N(0, 1/fan_in) (attention must be far from uniform over ~280 rows to learn fast), embeddings
/// and tokens N(0, 0.02).
pub fn initialize(varmap: &VarMap, seed: u64) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = SplitMix::new(seed);
    for name in names {
        let var = &data[name];
        let shape = var.shape().clone();
        let is_norm = name.ends_with("norm.weight")
            || name.ends_with("norm1.weight")
            || name.ends_with("norm2.weight")
            || name.ends_with("layernorm.weight");
        let value = if is_norm {
            Tensor::ones(shape, DType::F32, var.device())?
        } else if name.ends_with(".bias") {
            Tensor::zeros(shape, DType::F32, var.device())?
        } else if name.ends_with("scale_factor") {
            Tensor::full(0.1f32, shape, var.device())?
        } else {
            // Linear and patch weights (`.weight`, at least 2-D) by fan-in; the token,
            // position, class and register embeddings at 0.02.
            let dims = shape.dims();
            let std =
                if name.ends_with(".weight") && dims.len() >= 2 && !name.contains("embed_tokens") {
                    (dims[1..].iter().product::<usize>() as f32).powf(-0.5)
                } else {
                    0.02
                };
            let values: Vec<f32> = (0..shape.elem_count())
                .map(|_| rng.normal() * std)
                .collect();
            Tensor::from_vec(values, shape, var.device())?
        };
        var.set(&value)?;
    }
    Ok(())
}
