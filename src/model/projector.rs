//! Prismatic's MLP projector from vision features to LLM embeddings (exact GELU).

use candle_core::{Module, Result, Tensor};
use candle_nn::{linear, Linear, VarBuilder};

/// `fused-gelu-mlp` (fc1-GELU-fc2-GELU-fc3) for fused towers, `gelu-mlp` (fc1-GELU-fc2) otherwise.
pub struct Projector {
    layers: Vec<Linear>,
}

impl Projector {
    pub fn new(vision_dim: usize, llm_dim: usize, fused: bool, vb: VarBuilder) -> Result<Self> {
        let layers = if fused {
            let initial = 4 * vision_dim;
            vec![
                linear(vision_dim, initial, vb.pp("fc1"))?,
                linear(initial, llm_dim, vb.pp("fc2"))?,
                linear(llm_dim, llm_dim, vb.pp("fc3"))?,
            ]
        } else {
            vec![
                linear(vision_dim, llm_dim, vb.pp("fc1"))?,
                linear(llm_dim, llm_dim, vb.pp("fc2"))?,
            ]
        };
        Ok(Self { layers })
    }

    /// Multiply-accumulates per patch row.
    pub fn macs_per_row(&self) -> u64 {
        self.layers
            .iter()
            .map(|l| l.weight().elem_count() as u64)
            .sum()
    }
}

impl Module for Projector {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut xs = xs.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            xs = layer.forward(&xs)?;
            if i < last {
                xs = xs.gelu_erf()?;
            }
        }
        Ok(xs)
    }
}
