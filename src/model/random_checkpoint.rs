//! Random-weight checkpoints in the published OpenVLA layout, for benchmarks at shapes no
//! fixture can ship (weights seeded, so every run benchmarks the same model).

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use rayon::prelude::*;
use serde_json::json;

use super::config::{ACTION_DIM, OPENVLA_IMAGE_SIZE};
use super::weights::{counted, not_found, of_shape};
use crate::synthetic::SplitMix;

/// A vision tower shape: (timm id, embed_dim, depth, heads, mlp, registers, class token, LayerScale).
struct TowerShape {
    id: &'static str,
    dim: usize,
    depth: usize,
    heads: usize,
    mlp: usize,
    registers: usize,
    class_token: bool,
    layer_scale: bool,
}

pub struct ModelPreset {
    pub name: &'static str,
    /// OpenVLA-OFT: two images, proprio, L1-regression head over chunks of 8.
    oft: bool,
    towers: [TowerShape; 2],
    /// The published towers: the config names their timm ids and no shapes.
    published_towers: bool,
    /// Weights on disk: bf16 as OpenVLA publishes them, or f32.
    pub bf16: bool,
    hidden: usize,
    ffn: usize,
    layers: usize,
    heads: usize,
    vocab: usize,
}

const fn towers(dim: usize, depth: usize, heads: usize, mlp: usize) -> [TowerShape; 2] {
    [
        TowerShape {
            id: "random_vit_dinov2_reg4",
            dim,
            depth,
            heads,
            mlp,
            registers: 4,
            class_token: true,
            layer_scale: true,
        },
        TowerShape {
            id: "random_vit_siglip",
            dim,
            depth,
            heads,
            mlp,
            registers: 0,
            class_token: false,
            layer_scale: false,
        },
    ]
}

const TINY: ModelPreset = ModelPreset {
    name: "tiny",
    oft: false,
    towers: towers(32, 3, 2, 64),
    published_towers: false,
    bf16: false,
    hidden: 64,
    ffn: 128,
    layers: 4,
    heads: 4,
    vocab: 576,
};

const MID: ModelPreset = ModelPreset {
    name: "mid",
    oft: false,
    towers: towers(512, 4, 8, 2048),
    published_towers: false,
    bf16: false,
    hidden: 1024,
    ffn: 2816,
    layers: 8,
    heads: 16,
    vocab: 32064,
};

/// OpenVLA-7B: DINOv2 ViT-L/14 (4 registers) and SigLIP So400m/14 at 224 px, Llama-2 7B.
const OPENVLA_7B: ModelPreset = ModelPreset {
    name: "openvla-7b-shape",
    oft: false,
    towers: [
        TowerShape {
            id: "vit_large_patch14_reg4_dinov2.lvd142m",
            dim: 1024,
            depth: 24,
            heads: 16,
            mlp: 4096,
            registers: 4,
            class_token: true,
            layer_scale: true,
        },
        TowerShape {
            id: "vit_so400m_patch14_siglip_224",
            dim: 1152,
            depth: 27,
            heads: 16,
            mlp: 4304,
            registers: 0,
            class_token: false,
            layer_scale: false,
        },
    ],
    published_towers: true,
    bf16: true,
    hidden: 4096,
    ffn: 11008,
    layers: 32,
    heads: 32,
    vocab: 32064,
};

/// `tiny`: the fixtures' size (`oft-tiny` as OpenVLA-OFT); `mid`: LLM 8 layers x 1024 and two 4-layer towers; `oft-mid`:
/// `mid` as an OpenVLA-OFT checkpoint; `openvla-7b-shape`: OpenVLA-7B's shapes in bf16;
/// `openvla-oft-7b-shape`: OpenVLA-OFT-7B's (two images, proprio, chunks of 8).
pub const PRESETS: [ModelPreset; 6] = [
    TINY,
    ModelPreset {
        name: "oft-tiny",
        oft: true,
        ..TINY
    },
    MID,
    ModelPreset {
        name: "oft-mid",
        oft: true,
        ..MID
    },
    OPENVLA_7B,
    ModelPreset {
        name: "openvla-oft-7b-shape",
        oft: true,
        ..OPENVLA_7B
    },
];

impl ModelPreset {
    /// The dtype its weights are stored in.
    pub fn dtype(&self) -> DType {
        if self.bf16 {
            DType::BF16
        } else {
            DType::F32
        }
    }
}

const OFT_CHUNK: usize = 8;
const PROPRIO_DIM: usize = 8;

pub fn preset(name: &str) -> Result<&'static ModelPreset> {
    crate::text_enum::by_name(&PRESETS, name, |p| p.name, "preset")
}

/// How a random tensor is filled.
#[derive(Clone, Copy)]
enum Fill {
    Normal(f32),
    Constant(f32),
}

/// The tensors of a checkpoint, described first and generated shard by shard.
#[derive(Clone)]
struct Weights {
    seed: u64,
    specs: Vec<(String, Vec<usize>, Fill)>,
}

/// Shards of at most this many bytes, as Hugging Face splits large checkpoints.
const MAX_SHARD_BYTES: usize = 2 << 30;

impl Weights {
    fn new(seed: u64) -> Self {
        Self {
            seed,
            specs: Vec::new(),
        }
    }

    fn normal(&mut self, name: String, shape: &[usize], std: f32) -> Result<()> {
        self.specs.push((name, shape.to_vec(), Fill::Normal(std)));
        Ok(())
    }

    fn constant(&mut self, name: String, shape: &[usize], value: f32) -> Result<()> {
        self.specs
            .push((name, shape.to_vec(), Fill::Constant(value)));
        Ok(())
    }

    /// A Linear with fan-in scaled weights (and a zero bias).
    fn linear(&mut self, prefix: &str, inp: usize, out: usize, bias: bool) -> Result<()> {
        self.normal(
            format!("{prefix}.weight"),
            &[out, inp],
            (inp as f32).powf(-0.5),
        )?;
        if bias {
            self.constant(format!("{prefix}.bias"), &[out], 0.0)?;
        }
        Ok(())
    }

    /// Tensor `index`'s values, from its own stream (so tensors generate in parallel).
    fn generate(&self, index: usize, dtype: DType) -> Result<Tensor> {
        let (_, shape, fill) = &self.specs[index];
        let tensor = match *fill {
            Fill::Constant(value) => Tensor::full(value, shape.as_slice(), &Device::Cpu)?,
            Fill::Normal(std) => {
                let n: usize = shape.iter().product();
                const CHUNK: usize = 1 << 20;
                let mut data = vec![0f32; n];
                data.par_chunks_mut(CHUNK).enumerate().for_each(|(c, out)| {
                    let stream = (self.seed << 32) ^ ((index as u64) << 16) ^ c as u64;
                    let mut rng = SplitMix::new(stream);
                    out.iter_mut().for_each(|v| *v = rng.normal() * std);
                });
                Tensor::from_vec(data, shape.as_slice(), &Device::Cpu)?
            }
        };
        Ok(tensor.to_dtype(dtype)?)
    }

    /// `model.safetensors`, or `model-0000i-of-0000n.safetensors` with their index.
    fn save(&self, dir: &Path, dtype: DType) -> Result<()> {
        let mut shards: Vec<Vec<usize>> = vec![Vec::new()];
        let mut bytes = 0;
        for (i, (_, shape, _)) in self.specs.iter().enumerate() {
            let size = shape.iter().product::<usize>() * dtype.size_in_bytes();
            if bytes + size > MAX_SHARD_BYTES && bytes > 0 {
                shards.push(Vec::new());
                bytes = 0;
            }
            shards.last_mut().expect("one shard at least").push(i);
            bytes += size;
        }
        if shards.len() == 1 {
            return self.save_shard(&shards[0], &dir.join("model.safetensors"), dtype);
        }
        let progress = indicatif::ProgressBar::new(shards.len() as u64);
        let mut weight_map = serde_json::Map::new();
        for (k, shard) in shards.iter().enumerate() {
            let file = format!("model-{:05}-of-{:05}.safetensors", k + 1, shards.len());
            self.save_shard(shard, &dir.join(&file), dtype)?;
            for &i in shard {
                weight_map.insert(self.specs[i].0.clone(), file.clone().into());
            }
            progress.inc(1);
        }
        progress.finish_and_clear();
        let total: usize = self
            .specs
            .iter()
            .map(|(_, shape, _)| shape.iter().product::<usize>() * dtype.size_in_bytes())
            .sum();
        let index = json!({"metadata": {"total_size": total}, "weight_map": weight_map});
        let path = dir.join("model.safetensors.index.json");
        std::fs::write(&path, serde_json::to_string_pretty(&index)?)
            .with_context(|| format!("cannot write {}", path.display()))
    }

    /// Every tensor, f32, in one file (OFT's head files).
    fn save_file(&self, path: &Path) -> Result<()> {
        let all: Vec<usize> = (0..self.specs.len()).collect();
        self.save_shard(&all, path, DType::F32)
    }

    fn save_shard(&self, indices: &[usize], path: &Path, dtype: DType) -> Result<()> {
        let tensors = indices
            .iter()
            .map(|&i| Ok((self.specs[i].0.clone(), self.generate(i, dtype)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        candle_core::safetensors::save(&tensors, path)
            .with_context(|| format!("cannot write {}", path.display()))
    }

    fn layer_norm(&mut self, prefix: &str, dim: usize) -> Result<()> {
        self.constant(format!("{prefix}.weight"), &[dim], 1.0)?;
        self.constant(format!("{prefix}.bias"), &[dim], 0.0)
    }

    fn tower(&mut self, prefix: &str, t: &TowerShape) -> Result<()> {
        let p = 14;
        self.normal(
            format!("{prefix}.patch_embed.proj.weight"),
            &[t.dim, 3, p, p],
            (588f32).powf(-0.5),
        )?;
        self.constant(format!("{prefix}.patch_embed.proj.bias"), &[t.dim], 0.0)?;
        self.normal(format!("{prefix}.pos_embed"), &[1, 256, t.dim], 0.5)?;
        if t.class_token {
            self.normal(format!("{prefix}.cls_token"), &[1, 1, t.dim], 0.5)?;
        }
        if t.registers > 0 {
            self.normal(format!("{prefix}.reg_token"), &[1, t.registers, t.dim], 0.5)?;
        }
        for i in 0..t.depth {
            let b = format!("{prefix}.blocks.{i}");
            self.layer_norm(&format!("{b}.norm1"), t.dim)?;
            self.linear(&format!("{b}.attn.qkv"), t.dim, 3 * t.dim, true)?;
            self.linear(&format!("{b}.attn.proj"), t.dim, t.dim, true)?;
            self.layer_norm(&format!("{b}.norm2"), t.dim)?;
            self.linear(&format!("{b}.mlp.fc1"), t.dim, t.mlp, true)?;
            self.linear(&format!("{b}.mlp.fc2"), t.mlp, t.dim, true)?;
            if t.layer_scale {
                self.constant(format!("{b}.ls1.scale_factor"), &[t.dim], 0.5)?;
                self.constant(format!("{b}.ls2.scale_factor"), &[t.dim], 0.5)?;
            }
        }
        self.layer_norm(&format!("{prefix}.norm"), t.dim)
    }
}

/// Where a random checkpoint's weights live.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightStorage {
    /// Safetensors beside the config, as published.
    Files,
    /// Only the config, tokenizer and OFT's small head files are written; the towers',
    /// projector's and LLM's weights are generated on the device as the model loads (a 7B
    /// shape without a 15 GB file), by [`RandomWeights`].
    InMemory,
}

/// The towers', projector's and LLM's tensors of a preset.
fn describe(preset: &ModelPreset, seed: u64) -> Result<Weights> {
    let mut w = Weights::new(seed);
    let names = [
        "vision_backbone.featurizer",
        "vision_backbone.fused_featurizer",
    ];
    for (name, tower) in names.iter().zip(&preset.towers) {
        w.tower(name, tower)?;
    }
    let vision_dim: usize = preset.towers.iter().map(|t| t.dim).sum();
    let d = preset.hidden;
    w.linear("projector.fc1", vision_dim, 4 * vision_dim, true)?;
    w.linear("projector.fc2", 4 * vision_dim, d, true)?;
    w.linear("projector.fc3", d, d, true)?;
    w.normal(
        "language_model.model.embed_tokens.weight".into(),
        &[preset.vocab, d],
        1.0,
    )?;
    for i in 0..preset.layers {
        let l = format!("language_model.model.layers.{i}");
        for proj in ["q_proj", "k_proj", "v_proj", "o_proj"] {
            w.linear(&format!("{l}.self_attn.{proj}"), d, d, false)?;
        }
        w.linear(&format!("{l}.mlp.gate_proj"), d, preset.ffn, false)?;
        w.linear(&format!("{l}.mlp.up_proj"), d, preset.ffn, false)?;
        w.linear(&format!("{l}.mlp.down_proj"), preset.ffn, d, false)?;
        w.constant(format!("{l}.input_layernorm.weight"), &[d], 1.0)?;
        w.constant(format!("{l}.post_attention_layernorm.weight"), &[d], 1.0)?;
    }
    w.constant("language_model.model.norm.weight".into(), &[d], 1.0)?;
    // Peaked logits (std ~8), so margins spread over (0, 1) as a trained model's do.
    w.normal(
        "language_model.lm_head.weight".into(),
        &[preset.vocab, d],
        8.0 / (d as f32).sqrt(),
    )?;
    Ok(w)
}

/// Writes `config.json`, `tokenizer.json` (and OFT's heads) for `preset` into `dir`, with
/// `model.safetensors` (shards above 2 GB) when `storage` is [`WeightStorage::Files`].
pub fn write_random_checkpoint(
    dir: &Path,
    preset: &ModelPreset,
    tokenizer_json: &[u8],
    seed: u64,
    storage: WeightStorage,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let d = preset.hidden;
    if storage == WeightStorage::Files {
        describe(preset, seed)?.save(dir, preset.dtype())?;
    }
    if preset.oft {
        write_oft_heads(dir, d, seed)?;
    }

    let vision_configs: Vec<_> = preset
        .towers
        .iter()
        .map(|t| {
            json!({"embed_dim": t.dim, "depth": t.depth, "num_heads": t.heads, "mlp_hidden_dim": t.mlp,
                   "patch_size": 14, "image_size": OPENVLA_IMAGE_SIZE, "num_reg_tokens": t.registers,
                   "class_token": t.class_token, "layer_scale": t.layer_scale, "act_layer": "gelu"})
        })
        .collect();
    let mut config = json!({
        "architectures": ["OpenVLAForActionPrediction"],
        "model_type": "openvla",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "timm_model_ids": preset.towers.iter().map(|t| t.id).collect::<Vec<_>>(),
        "image_sizes": [OPENVLA_IMAGE_SIZE, OPENVLA_IMAGE_SIZE],
        "use_fused_vision_backbone": true,
        "n_action_bins": 256,
        "pad_to_multiple_of": 64,
        "norm_stats": {"synthetic": {
            "action": {
                "q01": [-0.05, -0.05, -0.05, -0.2, -0.2, -0.2, 0.0],
                "q99": [0.05, 0.05, 0.05, 0.2, 0.2, 0.2, 1.0],
                "mask": [true, true, true, true, true, true, false]},
            "proprio": {"q01": vec![-1.0; PROPRIO_DIM], "q99": vec![1.0; PROPRIO_DIM]}}},
        "text_config": {"model_type": "llama", "vocab_size": preset.vocab, "hidden_size": d,
                        "intermediate_size": preset.ffn, "num_hidden_layers": preset.layers,
                        "num_attention_heads": preset.heads, "max_position_embeddings": 2048},
        "vision_configs": vision_configs,
    });
    if preset.published_towers {
        config
            .as_object_mut()
            .expect("an object")
            .remove("vision_configs");
    }
    std::fs::write(
        dir.join("config.json"),
        serde_json::to_string_pretty(&config)?,
    )?;
    std::fs::write(dir.join("tokenizer.json"), tokenizer_json)?;
    Ok(())
}

/// A preset's towers, projector and LLM generated tensor by tensor as the model loads them,
/// on the model's device: on the CPU the values the files of [`WeightStorage::Files`] hold
/// (same seed, same streams), elsewhere the device's own generator (curand), seeded.
#[derive(Clone)]
pub struct RandomWeights {
    weights: Weights,
    stored: DType,
    index: HashMap<String, usize>,
    delivered: Arc<AtomicUsize>,
}

impl RandomWeights {
    pub fn new(preset: &ModelPreset, seed: u64) -> Result<Self> {
        let weights = describe(preset, seed)?;
        let index = (weights.specs.iter().enumerate())
            .map(|(i, (name, _, _))| (name.clone(), i))
            .collect();
        Ok(Self {
            weights,
            stored: preset.dtype(),
            index,
            delivered: Arc::default(),
        })
    }

    pub fn seed(&self) -> u64 {
        self.weights.seed
    }

    /// A counter of the bytes handed out (the model's weights), as [`ShardReader`]'s.
    ///
    /// [`ShardReader`]: super::weights::ShardReader
    pub fn delivered_bytes(&self) -> Arc<AtomicUsize> {
        self.delivered.clone()
    }
}

impl SimpleBackend for RandomWeights {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        of_shape(self.get_unchecked(name, dtype, dev)?, shape, name)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let &i = self.index.get(name).ok_or_else(|| not_found(name))?;
        let (_, shape, fill) = &self.weights.specs[i];
        let tensor = match (fill, dev) {
            (_, Device::Cpu) => self
                .weights
                .generate(i, self.stored)
                .map_err(candle_core::Error::wrap)?,
            (Fill::Constant(value), _) => Tensor::full(*value, shape.as_slice(), dev)?,
            (Fill::Normal(std), _) => Tensor::randn(0f32, *std, shape.as_slice(), dev)?,
        };
        Ok(counted(&self.delivered, tensor.to_dtype(dtype)?))
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }
}

/// `oft_config.json`, the proprio projector and the L1-regression head, named as OFT's.
fn write_oft_heads(dir: &Path, d: usize, seed: u64) -> Result<()> {
    let mut proprio = Weights::new(seed ^ 1);
    proprio.linear("fc1", PROPRIO_DIM, d, true)?;
    proprio.linear("fc2", d, d, true)?;
    proprio.save_file(&dir.join("proprio_projector.safetensors"))?;
    let mut head = Weights::new(seed ^ 2);
    head.layer_norm("model.layer_norm1", d * ACTION_DIM)?;
    head.linear("model.fc1", d * ACTION_DIM, d, true)?;
    for i in 0..2 {
        head.layer_norm(&format!("model.mlp_resnet_blocks.{i}.ffn.0"), d)?;
        head.linear(&format!("model.mlp_resnet_blocks.{i}.ffn.1"), d, d, true)?;
    }
    head.layer_norm("model.layer_norm2", d)?;
    head.linear("model.fc2", d, ACTION_DIM, true)?;
    head.save_file(&dir.join("action_head.safetensors"))?;
    let config = json!({"num_images_in_input": 2, "chunk_size": OFT_CHUNK, "action_dim": ACTION_DIM,
                        "proprio_dim": PROPRIO_DIM, "use_proprio": true, "action_head": "l1_regression"});
    std::fs::write(
        dir.join("oft_config.json"),
        serde_json::to_string_pretty(&config)?,
    )?;
    Ok(())
}
