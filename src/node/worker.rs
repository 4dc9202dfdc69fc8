//! The inference worker: the engine on its own thread, fed by [`Shared`]'s frame slot,
//! every chunk through the runtime's action guard, and the messages derived from one step
//! record.
//!
//! With `control_rate` 0 every frame plans a chunk and its first action goes out. Above
//! 0 a control tick streams the current chunk one action at a time and plans the next
//! from the latest frame when it runs out, as OpenVLA-OFT executes open loop.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use image::RgbImage;

use super::commands::Commander;
use super::params::Settings;
use super::shared::{lock, Fault, Frame, Inbox, Shared};
use crate::msgs::{self, CacheDiagnostics};
use crate::policy::engine::Observation as EngineObservation;
use crate::policy::{Engine, StepReport};
use crate::runtime::{self, ActionGuard, Companions, FrameStamp, Refusal, StepRecord};

/// Where the worker's messages go: DDS publishers in the node, a recorder in tests.
pub trait Outputs {
    fn action(&self, msg: msgs::Action) -> Result<(), String>;
    fn chunk(&self, msg: msgs::ActionChunk) -> Result<(), String>;
    fn diagnostics(&self, msg: CacheDiagnostics) -> Result<(), String>;
    fn twist(&self, msg: msgs::TwistStamped) -> Result<(), String>;
    fn pose(&self, msg: msgs::PoseStamped) -> Result<(), String>;
    fn gripper(&self, msg: msgs::Float64) -> Result<(), String>;
    fn gripper_goal(&self, goal: msgs::GripperCommandGoal) -> Result<(), String>;
}

/// One camera frame with OpenVLA-OFT's companions as the inbox held them.
struct Observation {
    frame: Frame,
    received: Instant,
    companions: Companions<Arc<Frame>>,
}

struct Work {
    observation: Option<Observation>,
    instruction: Option<String>,
    reset: bool,
    /// Frames stopped arriving after a command: stop the arm.
    watchdog: bool,
    /// A RunPolicy goal ended: drop the instruction and stop the arm.
    stop_task: bool,
}

/// The planned chunk being streamed, one row per control tick.
struct Chunk {
    record: StepRecord,
    next: usize,
}

/// What the checkpoint takes for one step, decoded.
struct Inputs {
    images: Vec<RgbImage>,
    proprio: Option<Vec<f64>>,
}

pub struct Worker<O: Outputs> {
    engine: Engine,
    shared: Arc<Shared>,
    outputs: O,
    guard: ActionGuard,
    instruction: Option<String>,
    generation: u64,
    chunk: Option<Chunk>,
    /// The next control tick, while `control_rate` > 0.
    next_tick: Option<Instant>,
    commander: Commander,
    /// The RunPolicy goal (start or end) this worker last saw.
    task_generation: u64,
}

/// Takes the latest frame, with the latest companions beside it.
fn take_observation(inbox: &mut Inbox) -> Option<Observation> {
    let (frame, received) = inbox.frame.take()?;
    Some(Observation {
        frame,
        received,
        companions: inbox.companions.clone(),
    })
}

fn fault_of(refusal: &Refusal) -> Fault {
    match refusal {
        Refusal::Shape(_) => Fault::Failed,
        Refusal::NonFinite(_) => Fault::NonFinite,
        Refusal::Stale { .. } => Fault::Stale,
        Refusal::StepLimit { .. } | Refusal::Workspace { .. } | Refusal::NoPose => Fault::Limited,
    }
}

impl<O: Outputs> Worker<O> {
    pub fn new(engine: Engine, shared: Arc<Shared>, outputs: O) -> Self {
        let generation = shared.settings_generation.load(Ordering::SeqCst);
        let settings = shared.settings();
        let next_tick = (settings.control_rate > 0.0).then(Instant::now);
        Self {
            engine,
            shared,
            outputs,
            guard: ActionGuard::new(settings.guard_config()),
            instruction: None,
            generation,
            chunk: None,
            next_tick,
            commander: Commander::default(),
            task_generation: 0,
        }
    }

    /// False once a RunPolicy goal has started or ended since this worker last looked: what
    /// it planned belongs to the goal before.
    fn task_current(&self) -> bool {
        self.shared.task_generation.load(Ordering::SeqCst) == self.task_generation
    }

    /// When the watchdog fires unless a frame arrives: armed by a command, at
    /// `watchdog_timeout` after the latest frame.
    fn watchdog_deadline(&self, inbox: &Inbox) -> Option<Instant> {
        let timeout = self.shared.settings().commands.watchdog_timeout;
        let last = inbox.last_frame_at?;
        (self.commander.armed && timeout > 0.0).then(|| last + Duration::from_secs_f64(timeout))
    }

    /// Waits for an instruction, a reset, or: frame-driven, a frame; rate-driven, the next
    /// tick (the frame then stays in the inbox until a tick plans from it).
    fn next(&self) -> Option<Work> {
        let mut inbox = lock(&self.shared.inbox);
        loop {
            if inbox.shutdown {
                return None;
            }
            let now = Instant::now();
            let tick_due = self.next_tick.map(|t| now >= t);
            let frame_due = tick_due.is_none() && inbox.frame.is_some();
            let watchdog = self.watchdog_deadline(&inbox);
            let watchdog_due = watchdog.is_some_and(|t| now >= t);
            if frame_due
                || tick_due == Some(true)
                || watchdog_due
                || inbox.instruction.is_some()
                || inbox.reset
                || inbox.stop_task
            {
                let observation = frame_due.then(|| take_observation(&mut inbox)).flatten();
                return Some(Work {
                    observation,
                    instruction: inbox.instruction.take(),
                    reset: std::mem::take(&mut inbox.reset),
                    watchdog: watchdog_due,
                    stop_task: std::mem::take(&mut inbox.stop_task),
                });
            }
            let wake_at = match (self.next_tick, watchdog) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            inbox = match wake_at {
                Some(t) => {
                    let wait = t.saturating_duration_since(Instant::now());
                    let woken = self.shared.wake.wait_timeout(inbox, wait);
                    woken.unwrap_or_else(|p| p.into_inner()).0
                }
                None => self
                    .shared
                    .wake
                    .wait(inbox)
                    .unwrap_or_else(|p| p.into_inner()),
            };
        }
    }

    /// Runs until [`Shared::stop_worker`]; the arm is told to stop, and the engine and the
    /// outputs come back for the next activation.
    pub fn run(mut self) -> (Engine, O) {
        while let Some(work) = self.next() {
            self.handle(work);
        }
        if self.commander.armed {
            let settings = self.shared.settings();
            self.commander.stop(&self.outputs, &settings, self.now());
        }
        tracing::info!("worker stopped");
        (self.engine, self.outputs)
    }

    fn handle(&mut self, work: Work) {
        self.task_generation = self.shared.task_generation.load(Ordering::SeqCst);
        if work.stop_task {
            self.stop_task();
        }
        if work.reset {
            self.engine.reset();
            self.chunk = None;
            self.commander.reset();
            tracing::info!("reset: the next frame starts a new episode");
        }
        if work.watchdog {
            self.stop_for_watchdog();
        }
        if let Some(text) = work.instruction {
            self.set_instruction(text);
        }
        let generation = self.shared.settings_generation.load(Ordering::SeqCst);
        if generation != self.generation {
            self.generation = generation;
            self.apply_settings();
        }
        if let Some(observation) = work.observation {
            self.plan(observation);
        }
        self.tick();
    }

    /// Frames stopped: the chunk planned from the last one is dropped and the arm told to
    /// stop, once per outage.
    fn stop_for_watchdog(&mut self) {
        let settings = self.shared.settings();
        self.chunk = None;
        self.commander.stop(&self.outputs, &settings, self.now());
        let stops = {
            let mut status = lock(&self.shared.status);
            status.counters.watchdog_stops += 1;
            status.counters.watchdog_stops
        };
        // Said once; later outages are counted in /diagnostics (watchdog_stops).
        if stops == 1 {
            tracing::warn!(
                timeout_s = settings.commands.watchdog_timeout,
                "no camera frame within watchdog_timeout: sent a zero twist, holding until \
                 frames return (counted as watchdog_stops from now on)"
            );
        }
    }

    /// A RunPolicy goal ended (succeeded, canceled, preempted, out of steps or time): no
    /// instruction until the next one, the chunk dropped, the arm stopped.
    fn stop_task(&mut self) {
        let settings = self.shared.settings();
        self.instruction = None;
        lock(&self.shared.status).instruction = None;
        self.chunk = None;
        self.commander.stop(&self.outputs, &settings, self.now());
        tracing::info!("the goal ended: commands stopped until the next instruction");
    }

    /// Now by the node's clock (ROS time under use_sim_time), for command stamps.
    fn now(&self) -> msgs::Time {
        let now = self.shared.clock().now_ns();
        now.map_or_else(msgs::Time::now, msgs::Time::from_nanos)
    }

    fn set_instruction(&mut self, text: String) {
        if self.instruction.as_ref() == Some(&text) {
            return;
        }
        tracing::info!(instruction = %text, "new instruction: the next frame starts a new episode");
        lock(&self.shared.status).instruction = Some(text.clone());
        self.instruction = Some(text);
        self.chunk = None;
    }

    fn apply_settings(&mut self) {
        let settings = self.shared.settings();
        if let Err(e) = self.engine.set_cache_config(settings.cache.clone()) {
            self.shared.fault(
                Fault::Failed,
                format!("cannot apply the cache settings: {e:#}"),
            );
        }
        self.guard = ActionGuard::new(settings.guard_config());
        self.next_tick = match (settings.control_rate > 0.0, self.next_tick) {
            (false, _) => None,
            (true, Some(t)) => Some(t),
            (true, None) => Some(Instant::now()),
        };
    }

    /// A control tick, if one is due: the chunk's next action, or a new plan.
    fn tick(&mut self) {
        let Some(due) = self.next_tick.filter(|&t| Instant::now() >= t) else {
            return;
        };
        if !self.shared.settings().commands.enable_output || !self.task_current() {
            self.chunk = None;
        }
        let next_action = self.chunk.as_mut().and_then(|chunk| {
            let action = chunk.record.action_msg(chunk.next)?;
            chunk.next += 1;
            Some(action)
        });
        match next_action {
            Some(action) => self.publish_action(action),
            None => {
                let observation = take_observation(&mut lock(&self.shared.inbox));
                if let Some(observation) = observation {
                    self.plan(observation);
                }
            }
        }
        // A tick that overran (planning is slower than a tick) does not make the next
        // actions come in a burst: they keep a period apart.
        let settings = self.shared.settings();
        if settings.control_rate > 0.0 {
            let period = Duration::from_secs_f64(1.0 / settings.control_rate);
            let now = Instant::now();
            let next = due + period;
            self.next_tick = Some(if next > now { next } else { now + period });
        }
    }

    /// Plans a chunk from one observation and sends its first action.
    fn plan(&mut self, observation: Observation) {
        self.chunk = None;
        let settings = self.shared.settings();
        let clock = self.shared.clock();
        let frame = FrameStamp::of(observation.frame.header());
        if let Err(refusal) = self.guard.check_fresh(frame.stamp_ns, &clock) {
            return self.shared.fault(Fault::Stale, refusal.to_string());
        }
        let inputs = match self.inputs(&observation, &settings) {
            Ok(inputs) => inputs,
            Err((fault, msg)) => return self.shared.fault(fault, msg),
        };
        let Some(report) = self.step(&inputs) else {
            return;
        };
        if !self.task_current() {
            tracing::debug!("a goal started or ended during the step: not published");
            return;
        }
        let ee_position = lock(&self.shared.inbox)
            .ee_pose
            .as_ref()
            .map(|p| p.pose.position.into());
        let guarded = self
            .guard
            .check(&report, frame.stamp_ns, &clock, ee_position);
        let refused = guarded.as_ref().err().cloned();
        let record = StepRecord::new(frame, report, guarded);
        let enabled = settings.commands.enable_output;
        lock(&self.shared.status).counters.values_clipped += record.clipped as u64;
        // The actions go out first; the diagnostics then carry any refusal.
        match refused {
            None => {
                if enabled {
                    self.publish_chunk(&record);
                }
                let node_ms = observation.received.elapsed().as_secs_f64() * 1e3
                    - record.report.latency_ms.total;
                let mut status = lock(&self.shared.status);
                status.counters.frames_planned += 1;
                status.overhead_ms = Some(node_ms);
            }
            Some(refusal) => {
                let step = format!(
                    "episode {} step {}",
                    record.report.episode, record.report.step
                );
                self.shared
                    .fault(fault_of(&refusal), format!("{step}: {refusal}"));
            }
        }
        self.publish_diagnostics(&record, enabled);
        if enabled && !record.published.is_empty() {
            self.chunk = Some(Chunk { record, next: 1 });
        }
    }

    /// Runs the engine on one step; a failure or panic becomes a counted fault.
    fn step(&mut self, inputs: &Inputs) -> Option<StepReport> {
        let Some(instruction) = self.instruction.as_deref() else {
            let mut status = lock(&self.shared.status);
            status.counters.frames_without_instruction += 1;
            if status.counters.frames_without_instruction == 1 {
                tracing::info!(
                    "frames arrive but no instruction yet: waiting for /vla/instruction"
                );
            }
            return None;
        };
        let observation = EngineObservation {
            images: &inputs.images,
            proprio: inputs.proprio.as_deref(),
        };
        // A panic inside the engine must not end the worker: it becomes a counted fault, and
        // the episode restarts cold rather than trust state left half-written.
        let step = std::panic::catch_unwind(AssertUnwindSafe(|| {
            self.engine.step_observation(&observation, instruction)
        }));
        match step {
            Ok(Ok(report)) => Some(report),
            Ok(Err(e)) => {
                let msg = format!("inference failed: {e:#}");
                self.shared.fault(Fault::Failed, msg);
                None
            }
            Err(panic) => {
                self.engine.reset();
                let what = panic
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| panic.downcast_ref::<&str>().copied())
                    .unwrap_or("unknown panic");
                let msg = format!("inference panicked: {what}; episode reset");
                self.shared.fault(Fault::Failed, msg);
                None
            }
        }
    }

    fn publish_chunk(&mut self, record: &StepRecord) {
        if let Some(chunk) = record.chunk_msg() {
            if let Err(e) = self.outputs.chunk(chunk) {
                tracing::warn!("cannot publish the action chunk: {e}");
            }
        }
        if let Some(action) = record.action_msg(0) {
            self.publish_action(action);
        }
    }

    /// The Action, and beside it every command configured.
    fn publish_action(&mut self, action: msgs::Action) {
        let settings = self.shared.settings();
        let ee_pose = lock(&self.shared.inbox).ee_pose.clone();
        let now = self.now();
        let goal_sent =
            self.commander
                .send(&self.outputs, &settings, &action, ee_pose.as_ref(), now);
        if let Err(e) = self.outputs.action(action) {
            tracing::warn!("cannot publish the action: {e}");
        }
        let mut status = lock(&self.shared.status);
        status.counters.actions_published += 1;
        status.counters.gripper_goals += u64::from(goal_sent);
    }

    fn publish_diagnostics(&self, record: &StepRecord, commands_enabled: bool) {
        let mut diagnostics = record.diagnostics_msg();
        diagnostics.commands_enabled = commands_enabled;
        let mut status = lock(&self.shared.status);
        let sat = |n: u64| u32::try_from(n).unwrap_or(u32::MAX);
        diagnostics.dropped_frames = sat(status.counters.frames_dropped);
        diagnostics.rejected_frames = sat(status.counters.frames_rejected);
        diagnostics.last_error = status.last_error.clone();
        status.last_step = Some(diagnostics.clone());
        drop(status);
        if let Err(e) = self.outputs.diagnostics(diagnostics) {
            tracing::warn!("cannot publish cache diagnostics: {e}");
        }
    }

    /// The decoded images and proprio the checkpoint takes: the camera's image, then
    /// OpenVLA-OFT's wrist image, stamped close enough to it.
    fn inputs(
        &self,
        observation: &Observation,
        settings: &Settings,
    ) -> Result<Inputs, (Fault, String)> {
        let decode = |frame: &Frame, what: &str| {
            frame
                .decode(settings.max_image_pixels)
                .map_err(|e| (Fault::Rejected, format!("{what} rejected: {e}")))
        };
        let stamp_ns = observation.frame.header().stamp.as_nanos();
        let paired = observation
            .companions
            .for_frame(
                runtime::needs(&self.engine),
                stamp_ns,
                settings.max_sync_skew,
            )
            .map_err(|e| (Fault::Incomplete, e.to_string()))?;
        let mut images = vec![decode(&observation.frame, "frame")?];
        if let Some(wrist) = paired.wrist {
            images.push(decode(wrist, "wrist image")?);
        }
        Ok(Inputs {
            images,
            proprio: paired.proprio.map(<[f64]>::to_vec),
        })
    }
}

#[cfg(test)]
mod tests;
