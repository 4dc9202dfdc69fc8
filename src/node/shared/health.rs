//! The node's health: a counter for every frame's fate, the faults that bump them, the
//! command rate, and the `/diagnostics` view of it all.
//!
//! Every camera frame received ends in exactly one counter: dropped (replaced in the slot
//! before the worker took it, received while the robot was not active, or its step's outcome
//! discarded: a goal started or ended meanwhile), rejected (could not be decoded), stale,
//! without an instruction, incomplete (OpenVLA-OFT's wrist image or proprio missing or out
//! of sync), failed (the engine erred), non-finite, refused (the step limits or the
//! workspace box), or planned (a chunk came of it). Once the worker is idle (or stopped)
//! their sum is `frames_received`.

use std::time::{Duration, Instant};

use super::{lock, Shared};
use crate::msgs::{CacheDiagnostics, DiagnosticArray, DiagnosticStatus, Header, KeyValue, Time};
use crate::node::events::StepEvent;
use crate::runtime::Refusal;

/// The node's counters, declared once: from each row its `Counters` field, its key in
/// `/diagnostics` (in this order) and, after `<=`, the [`Fault`] that bumps it.
macro_rules! counters {
    ($($(#[$doc:meta])* $field:ident $(<= $fault:ident)?,)+) => {
        #[derive(Debug, Clone, Default)]
        pub struct Counters {
            $($(#[$doc])* pub $field: u64,)+
        }

        impl Counters {
            /// Every counter with its `/diagnostics` key.
            pub fn named(&self) -> Vec<(&'static str, u64)> {
                vec![$((stringify!($field), self.$field),)+]
            }

            /// Counts `fault` where it belongs.
            fn count(&mut self, fault: Fault) {
                match fault {
                    $($(Fault::$fault => self.$field += 1,)?)+
                }
            }
        }
    };
}

counters! {
    frames_received,
    frames_dropped,
    frames_rejected <= Rejected,
    frames_stale <= Stale,
    frames_without_instruction,
    frames_incomplete <= Incomplete,
    frames_planned,
    steps_failed <= Failed,
    actions_nonfinite <= NonFinite,
    actions_published,
    instructions_rejected <= Instruction,
    messages_undecodable <= Undecodable,
    image_publishers_lost <= PublisherLost,
    /// Chunks the step limits or the workspace box refused (limit_violation refuse, or no
    /// end-effector pose for the box).
    actions_refused <= Limited,
    /// Action values the step limits or the workspace box clipped.
    values_clipped,
    /// Zero twists the watchdog sent.
    watchdog_stops,
    /// GripperCommand goals sent.
    gripper_goals,
    /// Rows of new chunks skipped because their time passed while they were planned.
    actions_skipped,
    /// Control ticks with an instruction and commands on but nothing new to send (the
    /// next plan was not back yet).
    ticks_without_command,
    /// Control ticks that passed while the worker was busy (not sent late: skipped).
    ticks_missed,
    /// Cache overlays handed to their thread (only while `~/cache_overlay` has a subscriber).
    overlays_published,
}

/// The rate commands actually leave at, smoothed over the last few.
#[derive(Default)]
pub(in crate::node) struct CommandRate {
    last: Option<Instant>,
    interval_s: Option<f64>,
}

impl CommandRate {
    pub fn sent(&mut self, at: Instant) {
        if let Some(last) = self.last.replace(at) {
            let gap = (at - last).as_secs_f64();
            self.interval_s = Some(self.interval_s.map_or(gap, |s| 0.8 * s + 0.2 * gap));
        }
    }

    /// A pause (reset, stop, watchdog): the next gap is not part of the rate.
    pub fn restart(&mut self) {
        self.last = None;
    }

    pub fn hz(&self) -> Option<f64> {
        self.interval_s.filter(|s| *s > 0.0).map(|s| 1.0 / s)
    }
}

#[derive(Default)]
pub(in crate::node) struct Status {
    pub counters: Counters,
    pub last_error: String,
    last_error_at: Option<Instant>,
    pub instruction: Option<String>,
    pub last_step: Option<CacheDiagnostics>,
    /// The last published action: DDS delivery of its frame to publication, less inference.
    pub overhead_ms: Option<f64>,
    pub lifecycle_state: &'static str,
    pub command_rate: CommandRate,
}

/// Counter slots, so that errors name the counter they bump.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    Rejected,
    Stale,
    Incomplete,
    Failed,
    NonFinite,
    Instruction,
    Undecodable,
    PublisherLost,
    Limited,
}

/// The counter an action the guard refused goes to.
impl From<&Refusal> for Fault {
    fn from(refusal: &Refusal) -> Self {
        match refusal {
            Refusal::Shape(_) => Self::Failed,
            Refusal::NonFinite(_) => Self::NonFinite,
            Refusal::Stale { .. } => Self::Stale,
            Refusal::StepLimit { .. } | Refusal::Workspace { .. } | Refusal::NoPose => {
                Self::Limited
            }
        }
    }
}

impl Shared {
    /// Counts a fault, keeps it as `last_error` and logs it.
    pub fn fault(&self, fault: Fault, message: String) {
        tracing::warn!(?fault, "{message}");
        if fault != Fault::PublisherLost {
            self.tell_task(StepEvent::Fault(message.clone()));
        }
        let mut status = lock(&self.status);
        status.counters.count(fault);
        status.last_error = message;
        status.last_error_at = Some(Instant::now());
    }

    pub fn counters(&self) -> Counters {
        lock(&self.status).counters.clone()
    }

    /// The /diagnostics view: every counter and the last step's figures as key/values.
    pub fn diagnostic_array(&self, node: &str) -> DiagnosticArray {
        let status = lock(&self.status);
        let mut values: Vec<(&str, String)> = status
            .counters
            .named()
            .into_iter()
            .map(|(key, n)| (key, n.to_string()))
            .collect();
        values.extend([
            (
                "command_rate_hz",
                status
                    .command_rate
                    .hz()
                    .map_or_else(String::new, |hz| format!("{hz:.2}")),
            ),
            (
                "instruction",
                status.instruction.clone().unwrap_or_default(),
            ),
            ("last_error", status.last_error.clone()),
            ("lifecycle_state", status.lifecycle_state.to_string()),
        ]);
        if let Some(d) = &status.last_step {
            values.extend([
                ("episode", d.episode.to_string()),
                ("step", d.step.to_string()),
                ("mode", d.mode.clone()),
                ("margin", d.margin.to_string()),
                ("margin_threshold", d.margin_threshold.to_string()),
                ("gate_fired", d.gate_fired.to_string()),
                ("cache_state", d.cache_state.clone()),
                ("static_patches", d.static_patches.to_string()),
                ("task_relevant_patches", d.task_relevant_patches.to_string()),
                ("reused_patches", d.reused_patches.to_string()),
                ("tflops", d.tflops.to_string()),
                ("tflops_full", d.tflops_full.to_string()),
                ("latency_ms", d.latency_ms.to_string()),
                ("commands_enabled", d.commands_enabled.to_string()),
            ]);
        }
        if let Some(ms) = status.overhead_ms {
            values.push(("node_overhead_ms", format!("{ms:.3}")));
        }
        let recent_error = status
            .last_error_at
            .is_some_and(|t| t.elapsed() < Duration::from_secs(10));
        let (level, message) = match (&status.last_step, recent_error) {
            _ if !self.is_active() => (DiagnosticStatus::OK, status.lifecycle_state.to_string()),
            (_, true) => (DiagnosticStatus::WARN, status.last_error.clone()),
            (None, false) => (DiagnosticStatus::OK, "waiting for frames".to_string()),
            (Some(_), false) => (DiagnosticStatus::OK, "running".to_string()),
        };
        DiagnosticArray {
            header: Header {
                stamp: Time::now(),
                frame_id: String::new(),
            },
            status: vec![DiagnosticStatus {
                level,
                name: format!("{node}: policy"),
                message,
                hardware_id: node.to_string(),
                values: values
                    .into_iter()
                    .map(|(key, value)| KeyValue {
                        key: key.to_string(),
                        value,
                    })
                    .collect(),
            }],
        }
    }
}
