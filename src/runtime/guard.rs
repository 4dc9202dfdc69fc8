//! The action guard: what stands between the model's output and a command. Every chunk is
//! checked for shape and finite values, clipped to the configured limits, and refused when
//! its frame is older than `stale_image_timeout` by a clock that honours ROS time. The node,
//! replay and the simulator apply the same guard, so their figures describe what the node
//! would publish.

use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;

use thiserror::Error;

use crate::msgs::Time;
use crate::policy::StepReport;

/// "Now" for staleness, in nanoseconds of the clock that stamps the frames.
#[derive(Debug, Clone)]
pub enum Clock {
    /// The wall clock (ROS system time).
    System,
    /// ROS time under `use_sim_time`: the latest `/clock` message; 0 until the first one,
    /// when no age can be known.
    Simulated(Arc<AtomicI64>),
    /// A fixed instant: replay's receive time of the frame plus the step's latency.
    At(i64),
}

impl Clock {
    pub fn simulated() -> Self {
        Self::Simulated(Arc::new(AtomicI64::new(0)))
    }

    pub fn now_ns(&self) -> Option<i64> {
        match self {
            Self::System => Some(Time::now().as_nanos()),
            Self::Simulated(now) => Some(now.load(Ordering::SeqCst)).filter(|&t| t != 0),
            Self::At(t) => Some(*t),
        }
    }

    /// Seconds since `stamp_ns` (negative for a stamp ahead of the clock); `None` before a
    /// simulated clock has ticked.
    pub fn age(&self, stamp_ns: i64) -> Option<f64> {
        self.now_ns().map(|now| (now - stamp_ns) as f64 * 1e-9)
    }
}

/// The limits the guard applies.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GuardConfig {
    /// Values per action the consumer takes (Action.msg: 7).
    pub action_dim: usize,
    /// Per-dimension bounds the actions are clipped to.
    pub low: Option<Vec<f64>>,
    pub high: Option<Vec<f64>>,
    /// Seconds; 0: no limit.
    pub stale_timeout: f64,
}

/// Why a chunk, or a frame before inference, was not let out.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum Refusal {
    #[error("{0}")]
    Shape(String),
    #[error("action value {0} is not finite; not published")]
    NonFinite(f64),
    #[error("the frame was {age:.3} s old, past stale_image_timeout {timeout} s; not published")]
    Stale { age: f64, timeout: f64 },
}

impl Refusal {
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Shape(_) => "shape",
            Self::NonFinite(_) => "non_finite",
            Self::Stale { .. } => "stale",
        }
    }
}

/// A chunk the guard let out: one row per control tick, clipped.
#[derive(Debug, Clone, PartialEq)]
pub struct GuardedChunk {
    pub rows: Vec<Vec<f64>>,
    /// Values the limits changed.
    pub clipped: usize,
}

#[derive(Debug, Clone, Default)]
pub struct ActionGuard {
    pub config: GuardConfig,
}

impl ActionGuard {
    pub fn new(config: GuardConfig) -> Self {
        Self { config }
    }

    /// Refuses a frame already too old to act on (checked before inference is spent on it).
    pub fn check_fresh(&self, stamp_ns: i64, clock: &Clock) -> Result<(), Refusal> {
        let timeout = self.config.stale_timeout;
        match clock.age(stamp_ns) {
            Some(age) if timeout > 0.0 && age > timeout => Err(Refusal::Stale { age, timeout }),
            _ => Ok(()),
        }
    }

    /// The step's chunk as it may go out, or why it may not.
    pub fn check(
        &self,
        report: &StepReport,
        stamp_ns: i64,
        clock: &Clock,
    ) -> Result<GuardedChunk, Refusal> {
        let dim = self.config.action_dim;
        let rows = &report.action_chunk;
        if rows.is_empty() {
            return Err(Refusal::Shape("the model gave no action".into()));
        }
        if let Some(row) = rows.iter().find(|r| r.len() != dim) {
            return Err(Refusal::Shape(format!(
                "the model gives {} action dims, the output carries {dim}",
                row.len()
            )));
        }
        let tokens = report.token_ids.len();
        if tokens != 0 && tokens != dim * rows.len() {
            return Err(Refusal::Shape(format!(
                "{tokens} action tokens for {} actions of {dim}",
                rows.len()
            )));
        }
        if let Some(&bad) = rows.iter().flatten().find(|a| !a.is_finite()) {
            return Err(Refusal::NonFinite(bad));
        }
        self.check_fresh(stamp_ns, clock)?;
        let mut clipped = 0;
        let rows = rows
            .iter()
            .map(|row| {
                row.iter()
                    .enumerate()
                    .map(|(i, &a)| {
                        let lo = self.config.low.as_ref().map_or(f64::NEG_INFINITY, |l| l[i]);
                        let hi = self.config.high.as_ref().map_or(f64::INFINITY, |h| h[i]);
                        let c = a.clamp(lo, hi);
                        clipped += usize::from(c != a);
                        c
                    })
                    .collect()
            })
            .collect();
        Ok(GuardedChunk { rows, clipped })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SECOND: i64 = 1_000_000_000;

    fn report(rows: Vec<Vec<f64>>, tokens: usize) -> StepReport {
        StepReport {
            token_ids: vec![31_000; tokens],
            action_chunk: rows,
            ..StepReport::default()
        }
    }

    fn guard(stale_timeout: f64) -> ActionGuard {
        ActionGuard::new(GuardConfig {
            action_dim: 3,
            low: Some(vec![-1.0, -1.0, 0.0]),
            high: Some(vec![1.0, 1.0, 1.0]),
            stale_timeout,
        })
    }

    #[test]
    fn actions_are_clipped_and_counted() {
        let r = report(vec![vec![0.5, -3.0, 2.0], vec![0.0, 0.0, 0.5]], 6);
        let out = guard(0.0).check(&r, 0, &Clock::System).unwrap();
        assert_eq!(out.rows, vec![vec![0.5, -1.0, 1.0], vec![0.0, 0.0, 0.5]]);
        assert_eq!(out.clipped, 2);
    }

    #[test]
    fn bad_shapes_and_values_are_refused() {
        let g = guard(0.0);
        let refuse = |r: StepReport| g.check(&r, 0, &Clock::System).unwrap_err();
        assert_eq!(refuse(report(vec![], 0)).kind(), "shape");
        assert_eq!(refuse(report(vec![vec![0.0; 7]], 7)).kind(), "shape");
        assert_eq!(refuse(report(vec![vec![0.0; 3]], 7)).kind(), "shape");
        assert_eq!(
            refuse(report(vec![vec![0.0, f64::NAN, 0.0]], 3)).kind(),
            "non_finite"
        );
        // A continuous head has no tokens.
        assert!(g
            .check(&report(vec![vec![0.0; 3]], 0), 0, &Clock::System)
            .is_ok());
    }

    #[test]
    fn staleness_is_judged_by_the_clock_that_stamps_the_frames() {
        let g = guard(1.0);
        let r = report(vec![vec![0.0; 3]], 3);
        // Simulated time at 100 s: a frame stamped 99.5 s is fresh, 98 s is stale, and the
        // wall clock (decades ahead of sim time) plays no part.
        let clock = Clock::simulated();
        let Clock::Simulated(now) = &clock else {
            unreachable!()
        };
        assert!(
            g.check(&r, 98 * SECOND, &clock).is_ok(),
            "no /clock yet: no age"
        );
        now.store(100 * SECOND, Ordering::SeqCst);
        assert!(g.check(&r, 99 * SECOND + SECOND / 2, &clock).is_ok());
        let stale = g.check(&r, 98 * SECOND, &clock).unwrap_err();
        assert!(matches!(stale, Refusal::Stale { age, .. } if (age - 2.0).abs() < 1e-9));
        assert!(g.check(&r, 98 * SECOND, &Clock::System).is_err());
        assert!(g.check_fresh(98 * SECOND, &Clock::At(98 * SECOND)).is_ok());
        assert!(guard(0.0).check(&r, 0, &clock).is_ok(), "0: no limit");
    }
}
