//! Stage 3: the entropy-adaptive layer schedule, and where reuse applies.

use anyhow::Result;

use crate::model::llama::LayerAttention;

/// Mean row entropy of each layer's head-mean attention (rows renormalized, +1e-10 guards).
pub fn layer_entropies(attention: &[LayerAttention]) -> Result<Vec<f32>> {
    attention
        .iter()
        .map(|layer| {
            let rows = layer.probs.to_vec2::<f32>()?;
            let total: f32 = rows
                .iter()
                .map(|row| {
                    let sum: f32 = row.iter().sum::<f32>() + 1e-10;
                    -row.iter()
                        .map(|&a| {
                            let a = a / sum;
                            a * (a + 1e-10).ln()
                        })
                        .sum::<f32>()
                })
                .sum();
            Ok(total / rows.len().max(1) as f32)
        })
        .collect()
}

/// reuse = 1 - min-max-normalized entropy, with upward steps damped by `growth_smoothing`.
pub fn reuse_proportions(entropies: &[f32], growth_smoothing: f32) -> Vec<f32> {
    let min = entropies.iter().copied().fold(f32::INFINITY, f32::min);
    let max = entropies.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut reuse: Vec<f32> = entropies
        .iter()
        .map(|&h| 1.0 - (h - min) / (max - min + 1e-10))
        .collect();
    for i in 1..reuse.len() {
        let delta = reuse[i] - reuse[i - 1];
        if delta > 0.0 {
            reuse[i] = reuse[i - 1] + growth_smoothing * delta;
        }
    }
    reuse
}

/// The reference's layers, for OpenVLA-7B's 32-layer Llama.
const REFERENCE_DEPTH: usize = 32;
const REFERENCE_ATTENTION_LAYER: usize = 15;
const REFERENCE_REUSE_LAYERS: [usize; 4] = [2, 6, 9, 11];

fn scale_layer(layer: usize, depth: usize) -> usize {
    ((layer * depth) as f64 / REFERENCE_DEPTH as f64 + 0.5).floor() as usize
}

/// Default attention layer for a depth: the reference's 15/32 scaled, rounded half up.
pub fn default_attention_layer(depth: usize) -> usize {
    scale_layer(REFERENCE_ATTENTION_LAYER, depth).min(depth.saturating_sub(1))
}

/// Default reuse layers for a depth: [2, 6, 9, 11]/32 scaled, rounded half up, kept in
/// 1..depth (layer 0 always computes everything), duplicates removed.
pub fn default_reuse_layers(depth: usize) -> Vec<usize> {
    let mut layers: Vec<usize> = REFERENCE_REUSE_LAYERS
        .iter()
        .map(|&l| scale_layer(l, depth).clamp(1, depth.saturating_sub(1).max(1)))
        .collect();
    layers.dedup();
    layers
}

/// How many of the reusable patches stop being computed at each layer.
///
/// At each reuse layer k = max(1, floor(reuse\[l\] |R|)); the dropped set only grows, and
/// layers after the last reuse layer keep its set.
pub fn dropped_per_layer(
    reuse: &[f32],
    reuse_layers: &[usize],
    reusable: usize,
    depth: usize,
) -> Vec<usize> {
    let mut dropped = 0usize;
    (0..depth)
        .map(|l| {
            if reusable > 0 && reuse_layers.contains(&l) {
                let proportion = reuse.get(l).copied().unwrap_or(0.0).clamp(0.0, 1.0);
                let k = ((proportion * reusable as f32) as usize).max(1);
                dropped = dropped.max(k.min(reusable));
            }
            dropped
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_layers_scale_with_depth() {
        assert_eq!(default_reuse_layers(32), vec![2, 6, 9, 11]);
        assert_eq!(default_attention_layer(32), 15);
        assert_eq!(default_reuse_layers(8), vec![1, 2, 3]);
        assert_eq!(default_attention_layer(8), 4);
        assert_eq!(default_reuse_layers(4), vec![1]);
        assert_eq!(default_attention_layer(4), 2);
    }

    #[test]
    fn reuse_is_one_minus_normalized_entropy_with_damped_growth() {
        let reuse = reuse_proportions(&[2.0, 1.0, 0.0, 2.0], 0.5);
        // 1 - h = [0, 0.5, 1, 0]; upward steps halved: 0, 0.25, 0.625, 0.
        let expected = [0.0, 0.25, 0.625, 0.0];
        for (r, e) in reuse.iter().zip(expected) {
            assert!((r - e).abs() < 1e-6, "{reuse:?}");
        }
    }

    #[test]
    fn dropped_set_only_grows_and_holds_after_the_last_reuse_layer() {
        let reuse = [0.0, 0.0, 0.8, 0.0, 0.2, 0.0, 0.5, 0.0];
        let dropped = dropped_per_layer(&reuse, &[2, 4, 6], 10, 8);
        assert_eq!(dropped, vec![0, 0, 8, 8, 8, 8, 8, 8]);
        // At least one patch is dropped at a reuse layer when any is reusable ...
        assert_eq!(dropped_per_layer(&[0.0; 4], &[1], 5, 4), vec![0, 1, 1, 1]);
        // ... and none when nothing is.
        assert_eq!(dropped_per_layer(&[1.0; 4], &[1], 0, 4), vec![0; 4]);
    }
}
