//! The margin gate: the model's own confidence decides whether the cache may be used.

/// Drops the cache when the previous step's mean top-1/top-2 margin fell below θ_m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarginGate {
    pub threshold: f32,
}

impl MarginGate {
    pub fn fires(&self, previous_margin: f32) -> bool {
        previous_margin < self.threshold
    }
}
