//! Action tokens -> continuous 7-DoF end-effector actions.

use anyhow::{bail, Result};

use crate::model::config::{ActionStatistics, DatasetStatistics, OpenVlaConfig};
use std::collections::BTreeMap;

pub use crate::model::config::{ACTION_DIM, GRIPPER};

/// De-tokenizes OpenVLA's action tokens and un-normalizes them with q01/q99 statistics.
#[derive(Debug, Clone)]
pub struct ActionDecoder {
    /// V: the vocabulary without padding; action tokens are its last `bins` ids.
    base_vocab: i64,
    bin_centers: Vec<f64>,
    stats: ActionStatistics,
    /// OpenVLA-OFT adds 1e-8 to (q99 - q01) when un-normalizing.
    range_epsilon: f64,
    pub unnorm_key: String,
}

impl ActionDecoder {
    /// `unnorm_key` may be omitted only when the checkpoint has a single key.
    pub fn new(
        config: &OpenVlaConfig,
        norm_stats: &BTreeMap<String, DatasetStatistics>,
        unnorm_key: Option<&str>,
    ) -> Result<Self> {
        let keys = || norm_stats.keys().cloned().collect::<Vec<_>>().join(", ");
        let key = match unnorm_key {
            Some(k) if norm_stats.contains_key(k) => k.to_string(),
            Some(k) => bail!("unknown unnorm_key {k:?}; this checkpoint has: {}", keys()),
            None if norm_stats.len() == 1 => norm_stats.keys().next().cloned().unwrap_or_default(),
            None if norm_stats.is_empty() => bail!("the checkpoint has no norm_stats"),
            None => bail!(
                "several datasets in norm_stats, choose an unnorm_key: {}",
                keys()
            ),
        };
        let stats = norm_stats[&key].action.clone();
        if stats.q01.len() != stats.q99.len()
            || stats
                .mask
                .as_ref()
                .is_some_and(|m| m.len() != stats.q01.len())
        {
            bail!("norm_stats[{key:?}].action: q01, q99 and mask differ in length");
        }
        let bins = config.n_action_bins;
        let edges: Vec<f64> = (0..bins)
            .map(|i| -1.0 + 2.0 * i as f64 / (bins - 1) as f64)
            .collect();
        let bin_centers = edges.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        Ok(Self {
            base_vocab: config.base_vocab_size() as i64,
            bin_centers,
            stats,
            range_epsilon: 0.0,
            unnorm_key: key,
        })
    }

    /// OpenVLA-OFT's form of the un-normalization.
    pub fn with_oft_epsilon(self) -> Self {
        Self {
            range_epsilon: 1e-8,
            ..self
        }
    }

    pub fn action_dim(&self) -> usize {
        self.stats.q01.len()
    }

    /// Normalized action in [-1, 1] of one token.
    pub fn normalized(&self, token: u32) -> f64 {
        let last = self.bin_centers.len() as i64 - 1;
        let idx = (self.base_vocab - token as i64 - 1).clamp(0, last);
        self.bin_centers[idx as usize]
    }

    /// De-tokenizes and un-normalizes one action's tokens.
    pub fn decode(&self, tokens: &[u32]) -> Vec<f64> {
        self.unnormalize(tokens.iter().map(|&t| self.normalized(t)))
    }

    /// `a' = 0.5 (a + 1) (q99 - q01) + q01` where the mask is set, `a` elsewhere.
    pub fn unnormalize(&self, normalized: impl Iterator<Item = f64>) -> Vec<f64> {
        normalized
            .enumerate()
            .map(|(i, a)| {
                let masked = self
                    .stats
                    .mask
                    .as_ref()
                    .is_none_or(|m| m.get(i).copied().unwrap_or(false));
                match (masked, self.stats.q01.get(i), self.stats.q99.get(i)) {
                    (true, Some(lo), Some(hi)) => {
                        0.5 * (a + 1.0) * (hi - lo + self.range_epsilon) + lo
                    }
                    _ => a,
                }
            })
            .collect()
    }
}
