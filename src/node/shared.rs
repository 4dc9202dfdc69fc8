//! State shared between the DDS side, the parameter callbacks and the inference worker:
//! one slot for the latest frame (no queue), OpenVLA-OFT's companions, the settings, and a
//! counter for every frame's fate.
//!
//! Every camera frame received ends in exactly one counter: dropped (replaced in the slot
//! before the worker took it, received while the robot was not active, or its step's outcome
//! discarded: a goal started or ended meanwhile), rejected (could not be decoded), stale,
//! without an instruction, incomplete (OpenVLA-OFT's wrist image or proprio missing or out
//! of sync), failed (the engine erred), non-finite, refused (the step limits or the
//! workspace box), or planned (a chunk came of it). Once the worker is idle (or stopped)
//! their sum is `frames_received`.

use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::events::{StepEvent, StepEvents};
use super::overlay::PreparedFrames;
use super::params::Settings;
use crate::msgs::{
    self, CacheDiagnostics, DiagnosticArray, DiagnosticStatus, Header, KeyValue, Time,
};
use crate::policy::StepReport;
use crate::runtime::image::EncodedFrame;
use crate::runtime::tf::{Rigid, TfTree};
use crate::runtime::{Clock, Companions, Refusal, Stamped};
use glam::{DQuat, DVec3};

/// A planned step: its report, and the frames the towers saw while an overlay is wanted.
pub struct PlannedStep {
    pub report: StepReport,
    pub frames: Option<PreparedFrames>,
}

/// A planned step, or the fault it ended in.
pub type StepOutcome = Result<PlannedStep, (Fault, String)>;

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
pub(super) struct CommandRate {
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
pub(super) struct Status {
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

#[derive(Default)]
pub(super) struct Inbox {
    /// The latest camera frame and when DDS delivered it.
    pub frame: Option<(EncodedFrame, Instant)>,
    /// OpenVLA-OFT's inputs beside the camera: the latest of each, kept until a newer one.
    pub companions: Companions<Arc<EncodedFrame>>,
    pub instruction: Option<String>,
    /// The latest end-effector pose (/vla/ee_pose): the workspace box's and the pose
    /// target's origin.
    pub ee_pose: Option<msgs::PoseStamped>,
    /// /tf and /tf_static, for the pose when `base_frame` and `ee_frame` are set.
    pub tf: TfTree,
    /// When the latest camera frame arrived, for the watchdog.
    pub last_frame_at: Option<Instant>,
    pub reset: bool,
    /// A RunPolicy goal ended: no instruction, no command, until the next.
    pub stop_task: bool,
    /// A plan the planner finished while the worker streamed: its id and outcome.
    pub planned: Option<(u64, StepOutcome)>,
    pub shutdown: bool,
}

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

    pub fn offer_clock(&self, clock: msgs::Clock) {
        self.sim_now_ns
            .store(clock.clock.as_nanos(), Ordering::SeqCst);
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

    /// The latest frame wins: one still waiting is dropped and counted. While the robot is
    /// not active no worker will take it: it is dropped at once.
    pub fn offer_frame(&self, frame: EncodedFrame) {
        let now = Instant::now();
        let active = self.is_active();
        let mut inbox = lock(&self.inbox);
        inbox.last_frame_at = Some(now);
        let replaced = if active {
            inbox.frame.replace((frame, now)).is_some()
        } else {
            true
        };
        drop(inbox);
        let mut status = lock(&self.status);
        status.counters.frames_received += 1;
        if replaced {
            status.counters.frames_dropped += 1;
        }
        drop(status);
        self.wake.notify_one();
    }

    /// A frame whose step's outcome is thrown away, unpublished: a goal started or ended
    /// while it ran, or (on the control clock) a reset or new instruction came between.
    pub fn discard_step(&self, why: &str) {
        tracing::debug!("{why}: not published");
        lock(&self.status).counters.frames_dropped += 1;
    }

    /// The wrist camera does not trigger a step: the camera frame does.
    pub fn offer_wrist(&self, frame: EncodedFrame) {
        let stamp_ns = frame.header().stamp.as_nanos();
        lock(&self.inbox).companions.wrist = Some(Stamped {
            stamp_ns,
            value: Arc::new(frame),
        });
    }

    pub fn offer_proprio(&self, state: msgs::JointState) {
        lock(&self.inbox).companions.proprio = Some(Stamped {
            stamp_ns: state.header.stamp.as_nanos(),
            value: Arc::from(state.position),
        });
    }

    pub fn offer_ee_pose(&self, pose: msgs::PoseStamped) {
        lock(&self.inbox).ee_pose = Some(pose);
    }

    pub fn offer_tf(&self, msg: msgs::TfMessage, is_static: bool) {
        let tree = &mut lock(&self.inbox).tf;
        for t in msg.transforms {
            let (v, q) = (t.transform.translation, t.transform.rotation);
            let rigid = Rigid {
                translation: DVec3::new(v.x, v.y, v.z),
                rotation: DQuat::from_xyzw(q.x, q.y, q.z, q.w).normalize(),
            };
            let stamp = t.header.stamp.as_nanos();
            tree.insert(
                &t.header.frame_id,
                &t.child_frame_id,
                rigid,
                stamp,
                is_static,
            );
        }
    }

    /// The end-effector pose the workspace box and the pose target start from: `ee_frame` in
    /// `base_frame` from TF when both are set, else the latest /vla/ee_pose. `Err`: why there
    /// is none (a missing or stale transform is no pose).
    pub fn ee_pose(&self) -> Result<Option<msgs::PoseStamped>, String> {
        let settings = self.settings();
        if settings.base_frame.is_empty() || settings.ee_frame.is_empty() {
            return Ok(lock(&self.inbox).ee_pose.clone());
        }
        let now = self.clock().now_ns().unwrap_or(0);
        let max_age = (settings.tf_timeout * 1e9) as i64;
        let pose = lock(&self.inbox)
            .tf
            .lookup(&settings.base_frame, &settings.ee_frame, now, max_age)
            .map_err(|e| format!("no end-effector pose from TF: {e}"))?;
        let [x, y, z, w] = pose.orientation;
        Ok(Some(msgs::PoseStamped {
            header: Header {
                stamp: msgs::Time::from_nanos(now),
                frame_id: settings.base_frame.clone(),
            },
            pose: msgs::Pose {
                position: pose.position.into(),
                orientation: msgs::Quaternion { x, y, z, w },
            },
        }))
    }

    pub fn offer_instruction(&self, text: String) {
        if text.trim().is_empty() {
            self.fault(
                Fault::Instruction,
                "empty instruction refused; the previous one stays".into(),
            );
            return;
        }
        lock(&self.inbox).instruction = Some(text);
        self.wake.notify_one();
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

    pub fn request_reset(&self) {
        lock(&self.inbox).reset = true;
        self.wake.notify_one();
    }

    /// The planner finished a step the worker dispatched (one the worker had not taken yet
    /// is dropped).
    pub fn deliver_plan(&self, id: u64, outcome: StepOutcome) {
        let replaced = lock(&self.inbox).planned.replace((id, outcome)).is_some();
        if replaced {
            lock(&self.status).counters.frames_dropped += 1;
        }
        self.wake.notify_one();
    }

    /// Ends the worker's loop (deactivate, shutdown).
    pub fn stop_worker(&self) {
        lock(&self.inbox).shutdown = true;
        self.wake.notify_one();
    }

    /// After a worker stopped, and before the next starts: the frame it left in the slot
    /// and a plan that came back after it stopped are not acted on; dropped and counted.
    pub fn drop_unclaimed(&self) {
        let mut inbox = lock(&self.inbox);
        let frame = inbox.frame.take().is_some();
        let plan = inbox.planned.take().is_some();
        drop(inbox);
        lock(&self.status).counters.frames_dropped += u64::from(frame) + u64::from(plan);
    }

    /// Before a worker starts: nothing from before it is acted on.
    pub fn prepare_worker(&self) {
        self.drop_unclaimed();
        lock(&self.inbox).shutdown = false;
    }

    /// The settings a configured model resolved (the family's cache defaults, its depth).
    pub fn replace_settings(&self, settings: Settings) {
        *lock(&self.settings) = Arc::new(settings);
        self.settings_generation.fetch_add(1, Ordering::SeqCst);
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

#[cfg(test)]
mod tests;
