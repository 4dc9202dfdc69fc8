//! The control clock that owns the command beat: a fixed grid of ticks, phase kept, and how
//! many ticks a command stands for while the next plan is out.

use std::time::{Duration, Instant};

/// The control clock: ticks at `anchor + k x period`.
pub struct ControlClock {
    pub period: Duration,
    pub next: Instant,
    /// How long a dispatched plan takes to come back (smoothed), to foresee when the
    /// next command can go out.
    plan_time: Option<Duration>,
}

impl ControlClock {
    pub fn new(period: Duration, now: Instant) -> Self {
        Self {
            period,
            next: now,
            plan_time: None,
        }
    }

    /// The tick after `due` that is still ahead of `now`; the ticks an overrun passed are
    /// skipped, not sent late in a burst, and the grid keeps its phase. Returns how many
    /// were skipped.
    pub fn advance(&mut self, due: Instant, now: Instant) -> u64 {
        let mut next = due + self.period;
        let mut missed = 0;
        if next <= now {
            missed = ((now - next).as_nanos() / self.period.as_nanos()) as u64 + 1;
            next += self.period * missed as u32;
        }
        self.next = next;
        missed
    }

    pub fn plan_took(&mut self, took: Duration) {
        self.plan_time = Some(match self.plan_time {
            Some(t) => t.mul_f64(0.7) + took.mul_f64(0.3),
            None => took,
        });
    }

    /// Ticks from `due` until a plan dispatched at `dispatched` is expected back and out:
    /// the period the command sent at `due` covers, in ticks (at least one).
    pub fn ticks_until(&self, due: Instant, dispatched: Instant) -> u32 {
        let Some(plan) = self.plan_time else {
            return 1;
        };
        let back = (dispatched + plan).saturating_duration_since(due);
        (back.as_secs_f64() / self.period.as_secs_f64())
            .ceil()
            .max(1.0) as u32
    }
}
