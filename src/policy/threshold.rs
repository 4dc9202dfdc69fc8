//! The θ_m in force. `fixed`: the configured θ_m, the paper's gate. `quantile`: θ_m follows a
//! running quantile of the recent margins, so that a target share of steps recompute — the
//! "automatic threshold adaptation via online margin statistics" the paper leaves open —
//! clamped to a floor and a ceiling.

use std::collections::VecDeque;

use super::cache_config::{CacheConfig, ThresholdMode};

/// Margins seen before the quantile is trusted; until then the fixed θ_m holds.
pub const MIN_SAMPLES: usize = 5;

/// The recent margins the quantile is taken over.
#[derive(Debug, Clone, Default)]
pub struct MarginHistory {
    margins: VecDeque<f32>,
}

impl MarginHistory {
    /// θ_m for the next step's gate.
    pub fn threshold(&self, cache: &CacheConfig) -> f32 {
        let fixed = cache.margin_threshold;
        if cache.margin_threshold_mode == ThresholdMode::Fixed {
            return fixed;
        }
        let (floor, ceiling) = (cache.margin_threshold_floor, cache.margin_threshold_ceiling);
        if self.margins.len() < MIN_SAMPLES {
            return fixed.clamp(floor, ceiling);
        }
        let mut sorted: Vec<f32> = self.margins.iter().copied().collect();
        sorted.sort_by(f32::total_cmp);
        // The gate fires below θ: with θ the k-th smallest margin, k of n lie below it.
        let k = (cache.target_gate_rate * sorted.len() as f32).round() as usize;
        let theta = match sorted.get(k) {
            Some(&m) => m,
            None => ceiling,
        };
        theta.clamp(floor, ceiling)
    }

    /// Adds a step's margin, forgetting the oldest past `window`.
    pub fn observe(&mut self, margin: f32, window: usize) {
        self.margins.push_back(margin);
        while self.margins.len() > window.max(1) {
            self.margins.pop_front();
        }
    }

    pub fn clear(&mut self) {
        self.margins.clear();
    }

    pub fn len(&self) -> usize {
        self.margins.len()
    }

    pub fn is_empty(&self) -> bool {
        self.margins.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::SplitMix;

    fn quantile(rate: f32, window: usize) -> CacheConfig {
        CacheConfig {
            margin_threshold_mode: ThresholdMode::Quantile,
            target_gate_rate: rate,
            margin_window: window,
            ..CacheConfig::default()
        }
    }

    /// The share of steps whose previous margin falls below the θ_m in force.
    fn gate_rate(config: &CacheConfig, margins: &[f32]) -> f64 {
        let mut history = MarginHistory::default();
        let mut fired = 0;
        for pair in margins.windows(2) {
            history.observe(pair[0], config.margin_window);
            fired += usize::from(pair[0] < history.threshold(config));
        }
        fired as f64 / (margins.len() - 1) as f64
    }

    #[test]
    fn the_quantile_tracks_its_target_share_on_a_long_episode() {
        // A long episode whose margins drift: confident early, less so later, with noise.
        let mut rng = SplitMix::new(7);
        let margins: Vec<f32> = (0..4000)
            .map(|t| {
                let drift = 0.8 - 0.4 * (t as f32 / 4000.0);
                (drift + 0.2 * (rng.uniform() - 0.5)).clamp(0.0, 1.0)
            })
            .collect();
        for rate in [0.1, 0.2, 0.4] {
            let share = gate_rate(&quantile(rate, 100), &margins);
            assert!((share - rate as f64).abs() < 0.03, "target {rate}: {share}");
        }
        // A fixed θ_m knows nothing of the drift: from 0 at the start to most steps at the end.
        let fixed = CacheConfig {
            margin_threshold: 0.5,
            ..CacheConfig::default()
        };
        assert!(gate_rate(&fixed, &margins[..1000]) < 0.01);
        assert!(gate_rate(&fixed, &margins[3000..]) > 0.3);
    }

    #[test]
    fn floor_ceiling_warm_up_and_window() {
        let mut config = quantile(0.5, 10);
        config.margin_threshold_floor = 0.3;
        config.margin_threshold_ceiling = 0.6;
        let mut history = MarginHistory::default();
        assert_eq!(
            history.threshold(&config),
            0.6,
            "warm-up: the fixed 0.65, clamped"
        );
        for m in [0.01; 20] {
            history.observe(m, config.margin_window);
        }
        assert_eq!(history.len(), 10);
        assert_eq!(history.threshold(&config), 0.3, "floor");
        for m in [0.99; 10] {
            history.observe(m, config.margin_window);
        }
        assert_eq!(
            history.threshold(&config),
            0.6,
            "ceiling; the low margins left the window"
        );
        let fixed = CacheConfig::default();
        assert_eq!(history.threshold(&fixed), fixed.margin_threshold);
    }
}
