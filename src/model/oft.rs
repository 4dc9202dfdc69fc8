//! OpenVLA-OFT: parallel decoding of an action chunk, proprio projector and L1-regression head.
//!
//! OFT checkpoints are the VLA in OpenVLA's layout plus two small heads that OFT publishes as
//! PyTorch files; `tests/reference/convert_oft_heads.py` turns them into
//! `proprio_projector.safetensors` and `action_head.safetensors`, and `oft_config.json` holds the
//! settings OFT's evaluation passes on its command line.

use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{layer_norm, linear, LayerNorm, Linear, VarBuilder};
use serde::Deserialize;

/// OFT's stop token, appended after the action placeholders as at training time.
pub const STOP_TOKEN_ID: u32 = 2;
/// Placeholder id of the action positions; their input embeddings are zeroed anyway.
pub const PLACEHOLDER_TOKEN_ID: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OftHead {
    /// Argmax at the action positions and OpenVLA's de-tokenization.
    Discrete,
    /// The MLPResNet regression head on the action positions' hidden states.
    L1Regression,
}

/// `oft_config.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct OftConfig {
    #[serde(default = "one")]
    pub num_images_in_input: usize,
    pub chunk_size: usize,
    pub action_dim: usize,
    #[serde(default)]
    pub proprio_dim: usize,
    #[serde(default)]
    pub use_proprio: bool,
    pub action_head: OftHead,
}

fn one() -> usize {
    1
}

impl OftConfig {
    pub fn action_positions(&self) -> usize {
        self.chunk_size * self.action_dim
    }
}

/// fc1 (proprio -> d), GELU, fc2 (d -> d): one extra "patch" after the image patches.
pub struct ProprioProjector {
    fc1: Linear,
    fc2: Linear,
}

impl ProprioProjector {
    pub fn new(proprio_dim: usize, llm_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            fc1: linear(proprio_dim, llm_dim, vb.pp("fc1"))?,
            fc2: linear(llm_dim, llm_dim, vb.pp("fc2"))?,
        })
    }
}

impl Module for ProprioProjector {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(xs)?.gelu_erf()?)
    }
}

struct ResidualBlock {
    norm: LayerNorm,
    fc: Linear,
}

/// OFT's L1-regression head: MLPResNet over each chunk step's concatenated hidden states.
pub struct L1RegressionHead {
    layer_norm1: LayerNorm,
    fc1: Linear,
    blocks: Vec<ResidualBlock>,
    layer_norm2: LayerNorm,
    fc2: Linear,
    chunk_size: usize,
}

const HEAD_BLOCKS: usize = 2;
const HEAD_LAYER_NORM_EPS: f64 = 1e-5;

impl L1RegressionHead {
    pub fn new(cfg: &OftConfig, llm_dim: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let vb = vb.pp("model");
        let input = llm_dim * cfg.action_dim;
        let blocks = (0..HEAD_BLOCKS)
            .map(|i| {
                let ffn = vb.pp(format!("mlp_resnet_blocks.{i}.ffn"));
                Ok(ResidualBlock {
                    norm: layer_norm(llm_dim, HEAD_LAYER_NORM_EPS, ffn.pp("0"))?,
                    fc: linear(llm_dim, llm_dim, ffn.pp("1"))?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            layer_norm1: layer_norm(input, HEAD_LAYER_NORM_EPS, vb.pp("layer_norm1"))?,
            fc1: linear(input, llm_dim, vb.pp("fc1"))?,
            blocks,
            layer_norm2: layer_norm(llm_dim, HEAD_LAYER_NORM_EPS, vb.pp("layer_norm2"))?,
            fc2: linear(llm_dim, cfg.action_dim, vb.pp("fc2"))?,
            chunk_size: cfg.chunk_size,
        })
    }

    /// Hidden states `[chunk * action_dim, d]` -> normalized actions `[chunk, action_dim]`.
    pub fn forward(&self, hidden: &Tensor) -> candle_core::Result<Tensor> {
        let xs = hidden.reshape((self.chunk_size, ()))?;
        let mut xs = self.fc1.forward(&self.layer_norm1.forward(&xs)?)?.relu()?;
        for block in &self.blocks {
            xs = (block.fc.forward(&block.norm.forward(&xs)?)?.relu()? + xs)?;
        }
        self.fc2.forward(&self.layer_norm2.forward(&xs)?)
    }
}

/// What an OFT checkpoint adds to the VLA.
pub struct OftModules {
    pub config: OftConfig,
    pub proprio: Option<ProprioProjector>,
    pub l1_head: Option<L1RegressionHead>,
}

fn head_builder(path: &Path, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
    if !path.is_file() {
        bail!(
            "missing {} (convert OFT's .pt heads with tests/reference/convert_oft_heads.py)",
            path.display()
        );
    }
    // SAFETY: read-only memory map of a file that must not change while loaded.
    unsafe { VarBuilder::from_mmaped_safetensors(&[path], dtype, device) }
        .with_context(|| format!("cannot map {}", path.display()))
}

impl OftModules {
    pub fn load(
        dir: &Path,
        config: OftConfig,
        llm_dim: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let proprio = if config.use_proprio {
            let path = dir.join("proprio_projector.safetensors");
            let vb = head_builder(&path, dtype, device)?;
            Some(
                ProprioProjector::new(config.proprio_dim, llm_dim, vb)
                    .with_context(|| path.display().to_string())?,
            )
        } else {
            None
        };
        let l1_head = match config.action_head {
            OftHead::L1Regression => {
                let path = dir.join("action_head.safetensors");
                let vb = head_builder(&path, dtype, device)?;
                Some(
                    L1RegressionHead::new(&config, llm_dim, vb)
                        .with_context(|| path.display().to_string())?,
                )
            }
            OftHead::Discrete => None,
        };
        Ok(Self {
            config,
            proprio,
            l1_head,
        })
    }
}
