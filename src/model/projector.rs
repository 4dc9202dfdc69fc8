//! Prismatic's MLP projector from vision features to LLM embeddings (exact GELU).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::linear::Linear;
use crate::kernels::Epilogue;

/// `fused-gelu-mlp` (fc1-GELU-fc2-GELU-fc3) for fused towers, `gelu-mlp` (fc1-GELU-fc2) otherwise.
pub struct Projector {
    layers: Vec<Linear>,
}

impl Projector {
    pub fn new(vision_dim: usize, llm_dim: usize, fused: bool, vb: VarBuilder) -> Result<Self> {
        let layers = if fused {
            let initial = 4 * vision_dim;
            vec![
                Linear::load(vision_dim, initial, true, vb.pp("fc1"))?,
                Linear::load(initial, llm_dim, true, vb.pp("fc2"))?,
                Linear::load(llm_dim, llm_dim, true, vb.pp("fc3"))?,
            ]
        } else {
            vec![
                Linear::load(vision_dim, llm_dim, true, vb.pp("fc1"))?,
                Linear::load(llm_dim, llm_dim, true, vb.pp("fc2"))?,
            ]
        };
        Ok(Self { layers })
    }

    /// Multiply-accumulates per patch row.
    pub fn macs_per_row(&self) -> u64 {
        self.layers.iter().map(|l| l.weight_elems() as u64).sum()
    }
}

impl Module for Projector {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut xs = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let epilogue = if i < last {
                Epilogue::BiasGeluErf
            } else {
                Epilogue::Bias
            };
            xs = layer.forward_then(&xs, epilogue)?;
        }
        Ok(xs)
    }
}
