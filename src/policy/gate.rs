//! The margin gate: the model's own confidence decides whether the cache may be used.

/// Drops the cache when a step's mean top-1/top-2 margin fell below θ_m: the previous
/// step's (the paper), or in verify mode the cached step's own.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarginGate {
    pub threshold: f32,
}

impl MarginGate {
    pub fn fires(&self, margin: f32) -> bool {
        margin < self.threshold
    }
}
