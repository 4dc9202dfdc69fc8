//! A gate that sees the scene, not only the policy's confidence: a waiting policy is sure of
//! its zero action, so its margin does not fall when the lamp lights. Before a step reuses
//! anything, the patches it would reuse are compared with the frame their K/V came from (their
//! anchors); when they have drifted too far, the cache is dropped and the step runs in full.
//! It costs one pass over the reused patches' pixels.

use serde::{Deserialize, Serialize};

/// How the drift of the patches a step would reuse is summed up.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneGate {
    /// No scene gate.
    #[default]
    Off,
    /// The largest drift (1 - cosine similarity to its anchor) of any patch to be reused.
    MaxDrift,
    /// The drifts weighted by the previous step's task attention (each patch's share of the
    /// text-to-patch attention): what changed where the policy looks.
    AttentionDrift,
}

snake_case_from_str!(
    SceneGate,
    "scene gate",
    "off" => SceneGate::Off,
    "max_drift" => SceneGate::MaxDrift,
    "attention_drift" => SceneGate::AttentionDrift
);

/// One image's patches a step would reuse, with what the signal reads of them.
pub struct ReusedPatches<'a> {
    /// Indices in the image's patch grid.
    pub patches: &'a [usize],
    /// Every patch's cosine similarity to its anchor.
    pub anchor_similarity: &'a [f32],
    /// Every patch's task relevance at the previous step.
    pub relevance: &'a [f32],
}

impl SceneGate {
    /// The signal over the images' reused patches; `None` when off.
    pub fn signal(&self, images: &[ReusedPatches]) -> Option<f32> {
        let drift = |im: &ReusedPatches, p: usize| (1.0 - im.anchor_similarity[p]).max(0.0);
        match self {
            Self::Off => None,
            Self::MaxDrift => Some(
                images
                    .iter()
                    .flat_map(|im| im.patches.iter().map(|&p| drift(im, p)))
                    .fold(0.0, f32::max),
            ),
            Self::AttentionDrift => {
                let total: f32 = images
                    .iter()
                    .map(|im| im.relevance.iter().sum::<f32>())
                    .sum();
                let weighted: f32 = images
                    .iter()
                    .flat_map(|im| {
                        im.patches
                            .iter()
                            .map(move |&p| im.relevance[p] * drift(im, p))
                    })
                    .sum();
                Some(if total > 0.0 { weighted / total } else { 0.0 })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_signals_read_only_the_reused_patches_drift() {
        let similarity = [1.0, 0.9, 0.99, 0.5];
        let relevance = [0.1, 0.6, 0.2, 0.1];
        let image = |patches| ReusedPatches {
            patches,
            anchor_similarity: &similarity,
            relevance: &relevance,
        };
        // Patch 3 drifted most but is not reused.
        let reused = [image(&[0, 1, 2])];
        assert_eq!(SceneGate::Off.signal(&reused), None);
        let max = SceneGate::MaxDrift.signal(&reused).unwrap();
        assert!((max - 0.1).abs() < 1e-6);
        let attention = SceneGate::AttentionDrift.signal(&reused).unwrap();
        assert!((attention - (0.6 * 0.1 + 0.2 * 0.01)).abs() < 1e-6);
        assert_eq!(SceneGate::MaxDrift.signal(&[image(&[])]), Some(0.0));
    }
}
