//! Compute per step, as multiply-accumulates x 1e-12 ("TFLOPs" in VLA-Cache's tables).

use crate::model::config::{TextConfig, VisionTowerConfig};

/// Shapes that fix a step's cost.
#[derive(Debug, Clone)]
pub struct CostModel {
    pub text: TextConfig,
    pub towers: Vec<VisionTowerConfig>,
    pub projector_macs_per_row: u64,
    /// Image patches per step, over all images.
    pub num_patches: usize,
}

const TERA: f64 = 1e12;

impl CostModel {
    /// VLA-Cache's convention: LLM prefill only, per layer 4nd² + 2n²d + 3ndm, n = tokens
    /// computed at that layer.
    pub fn paper_tflops(&self, computed_per_layer: &[usize]) -> f64 {
        let (d, m) = (
            self.text.hidden_size as f64,
            self.text.intermediate_size as f64,
        );
        computed_per_layer
            .iter()
            .map(|&n| {
                let n = n as f64;
                4.0 * n * d * d + 2.0 * n * n * d + 3.0 * n * d * m
            })
            .sum::<f64>()
            / TERA
    }

    /// Everything a step runs: vision towers (all but the unused last block), projector,
    /// prefill with attention over the full-length K/V, lm_head on `logit_rows`, and
    /// `decode_steps` one-token steps.
    pub fn complete_tflops(
        &self,
        computed_per_layer: &[usize],
        prompt_len: usize,
        logit_rows: usize,
        decode_steps: usize,
    ) -> f64 {
        let prefill: f64 = computed_per_layer
            .iter()
            .map(|&n| self.llm_layer_macs(n, prompt_len))
            .sum();
        let lm_head = (self.text.hidden_size * self.text.vocab_size) as f64;
        let decode: f64 = (1..=decode_steps)
            .map(|i| {
                let kv_len = prompt_len + i;
                self.text.num_hidden_layers as f64 * self.llm_layer_macs(1, kv_len) + lm_head
            })
            .sum();
        self.vision_tflops() + (prefill + logit_rows as f64 * lm_head + decode) / TERA
    }

    /// The vision towers and the projector: what a second pass over the same observation
    /// (verify mode's recompute) does not run again.
    pub fn vision_tflops(&self) -> f64 {
        let vision: f64 =
            self.towers.iter().map(|t| self.tower_macs(t)).sum::<f64>() * self.images() as f64;
        let projector = (self.projector_macs_per_row * self.num_patches as u64) as f64;
        (vision + projector) / TERA
    }

    /// Images per step (OpenVLA-OFT feeds two).
    fn images(&self) -> usize {
        let per_image = self.towers.first().map_or(1, |t| t.num_patches());
        (self.num_patches / per_image.max(1)).max(1)
    }

    fn llm_layer_macs(&self, n: usize, kv_len: usize) -> f64 {
        let t = &self.text;
        let (n, d, m) = (n as f64, t.hidden_size as f64, t.intermediate_size as f64);
        let kv_dim = (t.num_kv_heads() * t.head_dim()) as f64;
        let projections = 2.0 * n * d * d + 2.0 * n * d * kv_dim;
        let attention = 2.0 * n * kv_len as f64 * d;
        projections + attention + 3.0 * n * d * m
    }

    fn tower_macs(&self, t: &VisionTowerConfig) -> f64 {
        let (d, m) = (t.embed_dim as f64, t.mlp_hidden_dim as f64);
        let tokens = (t.num_patches() + t.num_prefix_tokens()) as f64;
        let patch_embed = t.num_patches() as f64 * (3 * t.patch_size * t.patch_size) as f64 * d;
        let block = 4.0 * tokens * d * d + 2.0 * tokens * tokens * d + 2.0 * tokens * d * m;
        patch_embed + (t.depth - 1) as f64 * block
    }
}
