//! The runs a comparison sweeps (replay, the simulator's evaluation, calibration): each mode
//! once, the gated one at every setting of its grid, and each run's cache settings.

use super::cache_config::{CacheConfig, CacheMode, GatedRun};

/// Which runs: the modes, and the gate's settings for the gated mode.
#[derive(Debug, Clone, Default)]
pub struct Sweep {
    pub modes: Vec<CacheMode>,
    /// θ_m values; each gives one run of the paper's gate.
    pub thresholds: Vec<f32>,
    /// θ_m values; each gives one run of the same-step verification.
    pub verify_thresholds: Vec<f32>,
    /// Target gate rates; each gives one run of the quantile θ_m.
    pub target_gate_rates: Vec<f32>,
}

impl Sweep {
    /// The modes in the order given, each once, the gated one as its grid: the paper's gate
    /// at each θ_m, verify at each of its θ_m, the quantile at each target rate.
    pub fn runs(&self) -> Vec<RunSpec> {
        let mut modes: Vec<CacheMode> = Vec::new();
        for &mode in &self.modes {
            if !modes.contains(&mode) {
                modes.push(mode);
            }
        }
        modes
            .into_iter()
            .flat_map(|mode| self.runs_of(mode))
            .collect()
    }

    /// [`Sweep::runs`] with full first, asked for or not: the reference of the others.
    pub fn runs_after_full(&self) -> Vec<RunSpec> {
        let rest = self
            .runs()
            .into_iter()
            .filter(|r| r.mode != CacheMode::Full);
        std::iter::once(RunSpec::ungated(CacheMode::Full))
            .chain(rest)
            .collect()
    }

    fn runs_of(&self, mode: CacheMode) -> Vec<RunSpec> {
        if mode != CacheMode::Gated {
            return vec![RunSpec::ungated(mode)];
        }
        GatedRun::grid(
            &self.thresholds,
            &self.verify_thresholds,
            &self.target_gate_rates,
        )
        .into_iter()
        .map(|g| RunSpec {
            mode,
            gated: Some(g),
        })
        .collect()
    }
}

/// One run of a sweep: a mode, and the gate of a gated run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSpec {
    pub mode: CacheMode,
    /// The gate of a gated run.
    pub gated: Option<GatedRun>,
}

impl RunSpec {
    pub fn ungated(mode: CacheMode) -> Self {
        Self { mode, gated: None }
    }

    /// Its cache settings: the shared ones, with its mode and gate.
    pub fn cache_config(&self, shared: &CacheConfig) -> CacheConfig {
        match self.gated {
            Some(g) => g.apply(shared),
            None => CacheConfig {
                mode: self.mode,
                ..shared.clone()
            },
        }
    }

    /// What tables show: `full`, `vla_cache`, `gated θ_m=0.65`, ...
    pub fn label(&self) -> String {
        match self.gated {
            Some(g) => g.label(),
            None => self.mode.as_str().to_string(),
        }
    }

    /// A name usable in ROS topic names: `full`, `vla_cache`, `gated_0_65`, `verify_0_65`,
    /// `quantile_0_2`.
    pub fn name(&self) -> String {
        match self.gated {
            Some(g) => g.name(),
            None => self.mode.as_str().to_string(),
        }
    }

    /// The fixed θ_m of a gated run (none for full, vla_cache and the quantile).
    pub fn margin_threshold(&self) -> Option<f32> {
        self.gated.and_then(|g| g.fixed_threshold())
    }

    /// θ_m of a run of the paper's gate: what the threshold plots sweep.
    pub fn paper_threshold(&self) -> Option<f32> {
        match self.gated {
            Some(GatedRun::Previous { margin_threshold }) => Some(margin_threshold),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_leads_each_mode_runs_once_and_gated_expands_to_its_grid() {
        let sweep = Sweep {
            modes: vec![CacheMode::Gated, CacheMode::VlaCache, CacheMode::Gated],
            thresholds: vec![0.3, 0.5],
            verify_thresholds: vec![0.5],
            target_gate_rates: vec![0.2],
        };
        let names: Vec<String> = sweep.runs_after_full().iter().map(RunSpec::name).collect();
        assert_eq!(
            names,
            [
                "full",
                "gated_0_3",
                "gated_0_5",
                "verify_0_5",
                "quantile_0_2",
                "vla_cache"
            ]
        );
        let verify = sweep.runs()[2];
        let shared = CacheConfig::default();
        let config = verify.cache_config(&shared);
        assert_eq!(config.mode, CacheMode::Gated);
        assert_eq!(config.margin_threshold, 0.5);
        assert_eq!(
            RunSpec::ungated(CacheMode::VlaCache)
                .cache_config(&shared)
                .mode,
            CacheMode::VlaCache
        );
    }
}
