//! The action guard: what stands between the model's output and a command. Every chunk is
//! checked for shape and finite values and refused when its frame is older than
//! `stale_image_timeout` by a clock that honours ROS time; then its end-effector deltas are
//! scaled (`action_scale`), held to the per-axis step limits and kept inside the workspace
//! box, clipped or refused as configured. The node, replay and the simulator apply the same
//! guard, so their figures describe what the node would publish.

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
#[derive(Debug, Clone, PartialEq)]
pub struct GuardConfig {
    /// Values per action the consumer takes (Action.msg: 7, the last the gripper).
    pub action_dim: usize,
    /// Factor on the end-effector deltas (every dimension but the gripper), applied before
    /// the limits: OpenVLA's advice for a new robot is to start with the actions scaled down.
    pub action_scale: f64,
    /// Per-axis step limits: bounds of each action value, after scaling.
    pub low: Option<Vec<f64>>,
    pub high: Option<Vec<f64>>,
    /// Where the end effector may go: the current position plus the chunk's deltas so far
    /// must stay inside.
    pub workspace: Option<Workspace>,
    /// What a value past a limit or a target outside the box gets.
    pub on_violation: Violation,
    /// Seconds; 0: no limit.
    pub stale_timeout: f64,
}

impl Default for GuardConfig {
    fn default() -> Self {
        Self {
            action_dim: 0,
            action_scale: 1.0,
            low: None,
            high: None,
            workspace: None,
            on_violation: Violation::Clip,
            stale_timeout: 0.0,
        }
    }
}

/// An axis-aligned box for the end-effector position, in the frame of its pose input (the
/// frame the actions' translations are in), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// What the guard does with an action past its limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Violation {
    /// Clip it to the limit and let it out (counted).
    #[default]
    Clip,
    /// Let none of the chunk out.
    Refuse,
}

snake_case_from_str!(
    Violation,
    "limit violation",
    "clip" => Violation::Clip,
    "refuse" => Violation::Refuse
);

/// Why a chunk, or a frame before inference, was not let out.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum Refusal {
    #[error("{0}")]
    Shape(String),
    #[error("action value {0} is not finite; not published")]
    NonFinite(f64),
    #[error("the frame was {age:.3} s old, past stale_image_timeout {timeout} s; not published")]
    Stale { age: f64, timeout: f64 },
    #[error(
        "action value {value} on axis {axis} is past its step limit [{low}, {high}]; not published"
    )]
    StepLimit {
        axis: usize,
        value: f64,
        low: f64,
        high: f64,
    },
    #[error("the action would take the end effector to {target:?}, outside the workspace box; not published")]
    Workspace { target: [f64; 3] },
    #[error("a workspace box is set but no end-effector pose has arrived; not published")]
    NoPose,
}

impl Refusal {
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Shape(_) => "shape",
            Self::NonFinite(_) => "non_finite",
            Self::Stale { .. } => "stale",
            Self::StepLimit { .. } => "step_limit",
            Self::Workspace { .. } => "workspace",
            Self::NoPose => "no_pose",
        }
    }
}

/// A chunk the guard let out: one row per control tick, clipped.
#[derive(Debug, Clone, PartialEq)]
pub struct GuardedChunk {
    pub rows: Vec<Vec<f64>>,
    /// Values the step limits or the workspace box changed.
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

    /// The step's chunk as it may go out, or why it may not. `ee_position` is the end
    /// effector's position when the chunk was planned (needed by a workspace box only).
    pub fn check(
        &self,
        report: &StepReport,
        stamp_ns: i64,
        clock: &Clock,
        ee_position: Option<[f64; 3]>,
    ) -> Result<GuardedChunk, Refusal> {
        let rows = &report.action_chunk;
        self.check_shape(report)?;
        if let Some(&bad) = rows.iter().flatten().find(|a| !a.is_finite()) {
            return Err(Refusal::NonFinite(bad));
        }
        self.check_fresh(stamp_ns, clock)?;
        let mut rows: Vec<Vec<f64>> = rows.iter().map(|row| self.scaled(row)).collect();
        let mut clipped = 0;
        for row in &mut rows {
            clipped += self.limit_steps(row)?;
        }
        if let Some(workspace) = &self.config.workspace {
            let start = ee_position.ok_or(Refusal::NoPose)?;
            clipped += self.keep_inside(workspace, start, &mut rows)?;
        }
        Ok(GuardedChunk { rows, clipped })
    }

    fn check_shape(&self, report: &StepReport) -> Result<(), Refusal> {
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
        Ok(())
    }

    /// The row with its end-effector deltas scaled; the gripper (last) is a position, kept.
    fn scaled(&self, row: &[f64]) -> Vec<f64> {
        let last = row.len().saturating_sub(1);
        let scale = self.config.action_scale;
        row.iter()
            .enumerate()
            .map(|(i, &a)| if i < last { a * scale } else { a })
            .collect()
    }

    /// Holds each value to its step limit; returns how many it clipped.
    fn limit_steps(&self, row: &mut [f64]) -> Result<usize, Refusal> {
        let mut clipped = 0;
        for (axis, a) in row.iter_mut().enumerate() {
            let low = self
                .config
                .low
                .as_ref()
                .map_or(f64::NEG_INFINITY, |l| l[axis]);
            let high = self.config.high.as_ref().map_or(f64::INFINITY, |h| h[axis]);
            let value = *a;
            if (low..=high).contains(&value) {
                continue;
            }
            if self.config.on_violation == Violation::Refuse {
                return Err(Refusal::StepLimit {
                    axis,
                    value,
                    low,
                    high,
                });
            }
            *a = value.clamp(low, high);
            clipped += 1;
        }
        Ok(clipped)
    }

    /// Walks the chunk's translations from `start`; a step that would leave the box is
    /// shortened to end on its wall (or the chunk refused). Returns the values it changed.
    fn keep_inside(
        &self,
        workspace: &Workspace,
        start: [f64; 3],
        rows: &mut [Vec<f64>],
    ) -> Result<usize, Refusal> {
        let mut at = start;
        let mut clipped = 0;
        for row in rows {
            let target: [f64; 3] = std::array::from_fn(|i| at[i] + row[i]);
            let inside: [f64; 3] =
                std::array::from_fn(|i| target[i].clamp(workspace.min[i], workspace.max[i]));
            if inside != target {
                if self.config.on_violation == Violation::Refuse {
                    return Err(Refusal::Workspace { target });
                }
                for i in 0..3 {
                    if inside[i] != target[i] {
                        row[i] = inside[i] - at[i];
                        clipped += 1;
                    }
                }
            }
            at = inside;
        }
        Ok(clipped)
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
            ..GuardConfig::default()
        })
    }

    #[test]
    fn actions_are_clipped_and_counted() {
        let r = report(vec![vec![0.5, -3.0, 2.0], vec![0.0, 0.0, 0.5]], 6);
        let out = guard(0.0).check(&r, 0, &Clock::System, None).unwrap();
        assert_eq!(out.rows, vec![vec![0.5, -1.0, 1.0], vec![0.0, 0.0, 0.5]]);
        assert_eq!(out.clipped, 2);
    }

    #[test]
    fn bad_shapes_and_values_are_refused() {
        let g = guard(0.0);
        let refuse = |r: StepReport| g.check(&r, 0, &Clock::System, None).unwrap_err();
        assert_eq!(refuse(report(vec![], 0)).kind(), "shape");
        assert_eq!(refuse(report(vec![vec![0.0; 7]], 7)).kind(), "shape");
        assert_eq!(refuse(report(vec![vec![0.0; 3]], 7)).kind(), "shape");
        assert_eq!(
            refuse(report(vec![vec![0.0, f64::NAN, 0.0]], 3)).kind(),
            "non_finite"
        );
        // A continuous head has no tokens.
        assert!(g
            .check(&report(vec![vec![0.0; 3]], 0), 0, &Clock::System, None)
            .is_ok());
    }

    /// A 7-dim guard with the box [0, 1]^3 and step limits of 0.1 on the translations.
    fn arm_guard(on_violation: Violation) -> ActionGuard {
        let limit = [0.1, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0];
        ActionGuard::new(GuardConfig {
            action_dim: 7,
            action_scale: 0.5,
            low: Some(limit.iter().map(|l| -l).collect()),
            high: Some(limit.to_vec()),
            workspace: Some(Workspace {
                min: [0.0; 3],
                max: [1.0; 3],
            }),
            on_violation,
            ..GuardConfig::default()
        })
    }

    #[test]
    fn deltas_are_scaled_before_the_limits_and_the_gripper_is_not() {
        let g = arm_guard(Violation::Clip);
        let r = report(vec![vec![0.1, -0.4, 0.0, 0.2, 0.0, 0.0, 1.0]], 7);
        let out = g.check(&r, 0, &Clock::System, Some([0.5; 3])).unwrap();
        assert_eq!(out.rows, vec![vec![0.05, -0.1, 0.0, 0.1, 0.0, 0.0, 1.0]]);
        assert_eq!(out.clipped, 1, "-0.4 scaled to -0.2, then held to -0.1");
        let refused = arm_guard(Violation::Refuse).check(&r, 0, &Clock::System, Some([0.5; 3]));
        assert!(matches!(refused, Err(Refusal::StepLimit { axis: 1, .. })));
    }

    #[test]
    fn the_chunk_stays_inside_the_workspace_box() {
        // From x = 0.92, three steps of +0.05 (after scaling): the second is cut to end on
        // the wall, the third to nothing; y walks down from 0.015 likewise.
        let row = vec![0.1, -0.02, 0.0, 0.0, 0.0, 0.0, 0.0];
        let r = report(vec![row.clone(), row.clone(), row], 21);
        let g = arm_guard(Violation::Clip);
        let out = g
            .check(&r, 0, &Clock::System, Some([0.92, 0.015, 0.5]))
            .unwrap();
        let xy: Vec<_> = out.rows.iter().map(|r| (r[0], r[1])).collect();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(xy[0].0, 0.05) && close(xy[1].0, 0.03) && close(xy[2].0, 0.0));
        assert!(close(xy[0].1, -0.01) && close(xy[1].1, -0.005) && close(xy[2].1, 0.0));
        assert_eq!(out.clipped, 4);
        let refused = arm_guard(Violation::Refuse)
            .check(&r, 0, &Clock::System, Some([0.92, 0.015, 0.5]))
            .unwrap_err();
        assert_eq!(refused.kind(), "workspace");
        let no_pose = g.check(&r, 0, &Clock::System, None).unwrap_err();
        assert_eq!(no_pose, Refusal::NoPose);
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
            g.check(&r, 98 * SECOND, &clock, None).is_ok(),
            "no /clock yet: no age"
        );
        now.store(100 * SECOND, Ordering::SeqCst);
        assert!(g.check(&r, 99 * SECOND + SECOND / 2, &clock, None).is_ok());
        let stale = g.check(&r, 98 * SECOND, &clock, None).unwrap_err();
        assert!(matches!(stale, Refusal::Stale { age, .. } if (age - 2.0).abs() < 1e-9));
        assert!(g.check(&r, 98 * SECOND, &Clock::System, None).is_err());
        assert!(g.check_fresh(98 * SECOND, &Clock::At(98 * SECOND)).is_ok());
        assert!(guard(0.0).check(&r, 0, &clock, None).is_ok(), "0: no limit");
    }
}
