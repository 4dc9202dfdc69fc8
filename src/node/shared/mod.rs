//! State shared between the DDS side, the parameter callbacks and the inference worker: the
//! [`Shared`] struct, its settings snapshot and its lifecycle and RunPolicy task state. What
//! arrives for the worker is in `inbox`, the counters and `/diagnostics` in `health`.

use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use super::events::{StepEvent, StepEvents};
use super::params::Settings;
use crate::runtime::Clock;

mod health;
mod inbox;

use health::Status;
pub use health::{Counters, Fault};
pub(super) use inbox::Inbox;
pub use inbox::{PlannedStep, StepOutcome};

/// State shared between the DDS side, the parameter callbacks and the worker.
pub struct Shared {
    pub(super) inbox: Mutex<Inbox>,
    pub(super) wake: Condvar,
    pub(super) status: Mutex<Status>,
    /// Shared as a snapshot: a reader holds one whole version while a parameter changes.
    settings: Mutex<Arc<Settings>>,
    pub(super) settings_generation: AtomicU64,
    /// Bumped when a RunPolicy goal starts or ends: a step planned under an older one is
    /// not published.
    pub(super) task_generation: AtomicU64,
    active: AtomicBool,
    /// ROS time from /clock, for `use_sim_time`.
    sim_now_ns: Arc<AtomicI64>,
    /// The RunPolicy server, told of faults and of the end of the active state.
    task_events: Mutex<Option<StepEvents>>,
    /// Someone subscribes to `~/cache_overlay`: the planner keeps each step's frames.
    pub overlay_wanted: AtomicBool,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere must not take the node down with it: the data stays usable.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Shared {
    pub fn new(settings: Settings) -> Self {
        Self {
            inbox: Mutex::default(),
            wake: Condvar::new(),
            status: Mutex::default(),
            settings: Mutex::new(Arc::new(settings)),
            settings_generation: AtomicU64::new(0),
            task_generation: AtomicU64::new(0),
            active: AtomicBool::new(false),
            sim_now_ns: Arc::new(AtomicI64::new(0)),
            task_events: Mutex::default(),
            overlay_wanted: AtomicBool::new(false),
        }
    }

    pub fn set_task_events(&self, events: StepEvents) {
        *lock(&self.task_events) = Some(events);
    }

    fn tell_task(&self, event: StepEvent) {
        if let Some(events) = lock(&self.task_events).as_ref() {
            let _ = events.try_send(event);
        }
    }

    /// The clock frames are judged by: ROS time from /clock under `use_sim_time`.
    pub fn clock(&self) -> Clock {
        if lock(&self.settings).use_sim_time {
            Clock::Simulated(Arc::clone(&self.sim_now_ns))
        } else {
            Clock::System
        }
    }

    /// The settings now, as one snapshot (an `Arc`: no copy).
    pub fn settings(&self) -> Arc<Settings> {
        Arc::clone(&lock(&self.settings))
    }

    /// Checks a value against the current settings without applying it.
    pub fn check_setting(
        &self,
        name: &str,
        value: &ros2_client::ParameterValue,
    ) -> Result<(), String> {
        Settings::clone(&lock(&self.settings)).apply(name, value)
    }

    pub fn apply_setting(
        &self,
        name: &str,
        value: &ros2_client::ParameterValue,
    ) -> Result<(), String> {
        let mut settings = lock(&self.settings);
        let mut next = Settings::clone(&settings);
        next.apply(name, value)?;
        *settings = Arc::new(next);
        drop(settings);
        self.settings_generation.fetch_add(1, Ordering::SeqCst);
        Ok(())
    }

    /// The settings a configured model resolved (the family's cache defaults, its depth).
    pub fn replace_settings(&self, settings: Settings) {
        *lock(&self.settings) = Arc::new(settings);
        self.settings_generation.fetch_add(1, Ordering::SeqCst);
    }

    /// A RunPolicy goal starts: its instruction, as a new episode.
    pub fn start_task(&self, instruction: String) {
        let mut inbox = lock(&self.inbox);
        self.task_generation.fetch_add(1, Ordering::SeqCst);
        inbox.instruction = Some(instruction);
        inbox.reset = true;
        inbox.stop_task = false;
        drop(inbox);
        self.wake.notify_one();
    }

    /// A RunPolicy goal ended: from now on nothing planned before is published, and the
    /// worker stops the arm.
    pub fn stop_task(&self) {
        let mut inbox = lock(&self.inbox);
        self.task_generation.fetch_add(1, Ordering::SeqCst);
        inbox.instruction = None;
        inbox.stop_task = true;
        drop(inbox);
        self.wake.notify_one();
    }

    pub fn set_lifecycle_state(&self, label: &'static str, active: bool) {
        lock(&self.status).lifecycle_state = label;
        let was_active = self.active.swap(active, Ordering::SeqCst);
        if was_active && !active {
            self.tell_task(StepEvent::Deactivated);
        }
    }

    /// Configure-time parameters may change only now.
    pub fn is_unconfigured(&self) -> bool {
        lock(&self.status).lifecycle_state == "unconfigured"
    }

    /// Whether the node is active (a worker runs): RunPolicy goals need it.
    pub fn is_active(&self) -> bool {
        self.active.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests;
