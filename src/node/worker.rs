//! The inference worker: the engine on its own thread, fed by [`Shared`]'s frame slot,
//! every chunk through the runtime's action guard, and the messages derived from one step
//! record.
//!
//! With `control_rate` 0 every frame plans a chunk and its first action goes out. Above
//! 0 a control clock owns the beat: ticks on a fixed grid (`t0 + k / control_rate`, its
//! phase kept whatever planning takes), at most one command a tick, the current chunk's
//! next row; the next chunk is planned from the latest frame when it runs low, and a plan
//! that arrives between ticks waits for the next one. A tick with nothing new sends
//! nothing.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::commander::Commander;
use super::control_clock::ControlClock;
pub use super::outputs::Outputs;
use super::overlay::MarginTrail;
use super::params::Settings;
use super::planner::{EncodedInputs, Planner, Scheduler};
use super::shared::{lock, Fault, Inbox, Shared, StepOutcome};
use crate::msgs;
use crate::policy::Engine;
use crate::runtime::image::EncodedFrame;
use crate::runtime::{
    Companions, FrameStamp, Refusal, Skipped, StepClock, StepController, StepRecord, Stepped,
};

/// One camera frame with OpenVLA-OFT's companions as the inbox held them.
struct InboxFrame {
    frame: Arc<EncodedFrame>,
    received: Instant,
    companions: Companions<Arc<EncodedFrame>>,
}

struct Work {
    observation: Option<InboxFrame>,
    instruction: Option<String>,
    reset: bool,
    /// Frames stopped arriving after a command: stop the arm.
    watchdog: bool,
    /// A RunPolicy goal ended: drop the instruction and stop the arm.
    stop_task: bool,
    /// A chunk planned while the current one streamed.
    planned: Option<(u64, StepOutcome)>,
}

/// The planned chunk being streamed, one row per control tick.
struct Chunk {
    record: StepRecord,
    next: usize,
}

/// A step the planner works on while the current chunk streams.
struct Pending {
    id: u64,
    frame: FrameStamp,
    received: Instant,
    /// Actions sent when it was dispatched: those sent since are the time it took.
    ticks: u64,
    dispatched: Instant,
}

/// A planned step, ready to go through the guard.
struct Planned {
    frame: FrameStamp,
    received: Instant,
    outcome: StepOutcome,
}

pub struct Worker<O: Outputs> {
    planner: Planner,
    shared: Arc<Shared>,
    outputs: O,
    /// The runtime's step rules: freshness, companions, the guard.
    controller: StepController,
    instruction: Option<String>,
    generation: u64,
    chunk: Option<Chunk>,
    /// The control clock, while `control_rate` > 0.
    clock: Option<ControlClock>,
    commander: Commander,
    /// The RunPolicy goal (start or end) this worker last saw.
    task_generation: u64,
    pending: Option<Pending>,
    /// Actions streamed from chunks, for latency compensation.
    ticks: u64,
    /// Each step's margin, for the gate decision the overlay shows.
    margins: MarginTrail,
    /// The settings this piece of work reads, one snapshot taken as it starts.
    settings: Arc<Settings>,
}

/// Takes the latest frame, with the latest companions beside it.
fn take_observation(inbox: &mut Inbox) -> Option<InboxFrame> {
    let (frame, received) = inbox.frame.take()?;
    Some(InboxFrame {
        frame: Arc::new(frame),
        received,
        companions: inbox.companions.clone(),
    })
}

fn controller(planner: &Planner, settings: &Settings) -> StepController {
    StepController::new(
        planner.needs,
        settings.guard_config(),
        settings.max_sync_skew,
    )
}

impl<O: Outputs> Worker<O> {
    /// A robot's worker, its engine on `scheduler`'s thread.
    pub fn new(
        engine: Engine,
        shared: Arc<Shared>,
        outputs: O,
        scheduler: &Scheduler,
    ) -> anyhow::Result<Self> {
        let generation = shared.settings_generation.load(Ordering::SeqCst);
        let settings = shared.settings();
        let clock = settings
            .control_period()
            .map(|period| ControlClock::new(period, Instant::now()));
        let planner = scheduler.planner(engine, Arc::clone(&shared));
        // The task outlives the worker: an activation after a deactivate (or a configure
        // after a cleanup) goes on with the instruction the robot was given.
        let instruction = lock(&shared.status).instruction.clone();
        Ok(Self {
            controller: controller(&planner, &settings),
            planner,
            shared,
            outputs,
            instruction,
            generation,
            chunk: None,
            clock,
            commander: Commander::default(),
            task_generation: 0,
            pending: None,
            ticks: 0,
            margins: MarginTrail::default(),
            settings,
        })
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
            let next_tick = self.clock.as_ref().map(|c| c.next);
            let tick_due = next_tick.map(|t| now >= t);
            let frame_due = tick_due.is_none() && inbox.frame.is_some();
            let watchdog = self.watchdog_deadline(&inbox);
            let watchdog_due = watchdog.is_some_and(|t| now >= t);
            if frame_due
                || tick_due == Some(true)
                || watchdog_due
                || inbox.instruction.is_some()
                || inbox.reset
                || inbox.stop_task
                || inbox.planned.is_some()
            {
                let observation = frame_due.then(|| take_observation(&mut inbox)).flatten();
                return Some(Work {
                    observation,
                    instruction: inbox.instruction.take(),
                    reset: std::mem::take(&mut inbox.reset),
                    watchdog: watchdog_due,
                    stop_task: std::mem::take(&mut inbox.stop_task),
                    planned: inbox.planned.take(),
                });
            }
            let wake_at = match (next_tick, watchdog) {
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
        (self.planner.into_engine(), self.outputs)
    }

    fn handle(&mut self, work: Work) {
        self.settings = self.shared.settings();
        self.task_generation = self.shared.task_generation.load(Ordering::SeqCst);
        if work.stop_task {
            self.stop_task();
        }
        if work.reset {
            self.planner.reset();
            self.chunk = None;
            self.pending = None;
            self.commander.reset();
            lock(&self.shared.status).command_rate.restart();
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
        if let Some((id, outcome)) = work.planned {
            self.arrived(id, outcome);
        }
        if let Some(observation) = work.observation {
            self.plan(observation);
        }
        self.tick();
    }

    /// The next chunk is planned from the latest frame once `replan_remaining` actions or
    /// fewer are left (0: when it runs out).
    fn replan_when_low(&mut self) {
        let settings = Arc::clone(&self.settings);
        if self.pending.is_some() {
            return;
        }
        let left = self
            .chunk
            .as_ref()
            .map_or(0, |c| c.record.published.len().saturating_sub(c.next));
        if left <= settings.replan_remaining {
            let observation = take_observation(&mut lock(&self.shared.inbox));
            if let Some(observation) = observation {
                self.plan(observation);
            }
        }
    }

    /// Frames stopped: the chunk planned from the last one is dropped and the arm told to
    /// stop, once per outage.
    fn stop_for_watchdog(&mut self) {
        let settings = Arc::clone(&self.settings);
        self.chunk = None;
        self.pending = None;
        self.commander.stop(&self.outputs, &settings, self.now());
        let stops = {
            let mut status = lock(&self.shared.status);
            status.command_rate.restart();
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
        let settings = Arc::clone(&self.settings);
        self.instruction = None;
        {
            let mut status = lock(&self.shared.status);
            status.instruction = None;
            status.command_rate.restart();
        }
        self.chunk = None;
        self.pending = None;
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
        self.pending = None;
    }

    fn apply_settings(&mut self) {
        let settings = Arc::clone(&self.settings);
        if let Err(e) = self.planner.set_cache_config(settings.cache.clone()) {
            self.shared.fault(
                Fault::Failed,
                format!("cannot apply the cache settings: {e:#}"),
            );
        }
        self.controller = controller(&self.planner, &settings);
        // A new rate starts a new grid; the same rate keeps its phase.
        self.clock = match (settings.control_period(), self.clock.take()) {
            (None, _) => None,
            (Some(period), Some(clock)) if clock.period == period => Some(clock),
            (Some(period), _) => Some(ControlClock::new(period, Instant::now())),
        };
    }

    /// A control tick, if one is due: the chunk's next action, or nothing.
    fn tick(&mut self) {
        let Some(due) = self
            .clock
            .as_ref()
            .map(|c| c.next)
            .filter(|&t| Instant::now() >= t)
        else {
            return;
        };
        let enabled = self.settings.commands.enable_output;
        if !enabled || !self.task_current() {
            self.chunk = None;
        }
        let next_action = self.chunk.as_mut().and_then(|chunk| {
            let action = chunk.record.action_msg(chunk.next)?;
            chunk.next += 1;
            Some((action, chunk.next >= chunk.record.published.len()))
        });
        match next_action {
            Some((action, last)) => {
                self.ticks += 1;
                let covers = self.covers(due, last);
                self.publish_action(action, Some(covers));
            }
            None if enabled && self.instruction.is_some() => {
                lock(&self.shared.status).counters.ticks_without_command += 1;
            }
            None => {}
        }
        self.replan_when_low();
        if let Some(clock) = self.clock.as_mut() {
            let missed = clock.advance(due, Instant::now());
            lock(&self.shared.status).counters.ticks_missed += missed;
        }
    }

    /// The time the command sent at `due` stands for, until the next goes out: one period
    /// inside a chunk; after a chunk's last row, the ticks until the next plan is expected
    /// back (dispatched now unless it already is), so a twist spreads its delta over the
    /// time it is actually applied.
    fn covers(&self, due: Instant, last: bool) -> f64 {
        let Some(clock) = self.clock.as_ref() else {
            return 0.0;
        };
        let ticks = if last {
            let dispatched = self.pending.as_ref().map_or(due, |p| p.dispatched);
            clock.ticks_until(due, dispatched)
        } else {
            1
        };
        clock.period.as_secs_f64() * ticks as f64
    }

    /// Plans a chunk from one observation. Frame-driven, it waits for the step and sends
    /// the first action; rate-driven, the planner works while the ticks stream the current
    /// chunk, and [`Self::arrived`] takes it over.
    fn plan(&mut self, observation: InboxFrame) {
        let settings = Arc::clone(&self.settings);
        let frame = FrameStamp::of(observation.frame.header());
        let clock = StepClock::Live(self.shared.clock());
        let admitted = match self
            .controller
            .admit(frame.clone(), &observation.companions, &clock)
        {
            Ok(admitted) => admitted,
            Err(Skipped::Stale(refusal)) => {
                return self.shared.fault(Fault::Stale, refusal.to_string())
            }
            Err(Skipped::Incomplete(why)) => {
                return self.shared.fault(Fault::Incomplete, why.to_string())
            }
        };
        let inputs = EncodedInputs {
            camera: Arc::clone(&observation.frame),
            admitted,
            max_pixels: settings.max_image_pixels,
        };
        let Some(instruction) = self.instruction.clone() else {
            let mut status = lock(&self.shared.status);
            status.counters.frames_without_instruction += 1;
            if status.counters.frames_without_instruction == 1 {
                tracing::info!(
                    "frames arrive but no instruction yet: waiting for /vla/instruction"
                );
            }
            return;
        };
        let received = observation.received;
        if settings.control_rate > 0.0 {
            let id = self.planner.dispatch(inputs, instruction);
            self.pending = Some(Pending {
                id,
                frame,
                received,
                ticks: self.ticks,
                dispatched: Instant::now(),
            });
            return;
        }
        self.chunk = None;
        let outcome = self.planner.step(inputs, instruction);
        self.send_planned(
            Planned {
                frame,
                received,
                outcome,
            },
            0,
        );
    }

    /// A dispatched plan is back: the actions whose time passed while it was planned (those
    /// the current chunk sent meanwhile) are skipped, so the arm neither waits nor goes back.
    fn arrived(&mut self, id: u64, outcome: StepOutcome) {
        let Some(pending) = self.pending.take_if(|p| p.id == id) else {
            // Planned before a reset, a new instruction or goal.
            return self.shared.discard_step("a stale plan");
        };
        if let Some(clock) = self.clock.as_mut() {
            clock.plan_took(pending.dispatched.elapsed());
        }
        let elapsed = (self.ticks - pending.ticks) as usize;
        let planned = Planned {
            frame: pending.frame,
            received: pending.received,
            outcome,
        };
        self.send_planned(planned, elapsed);
        // One that arrived late may already be short: the next is planned now, not a tick
        // later.
        if self.chunk.is_some() {
            self.replan_when_low();
        }
    }

    /// A planned step through the guard: its chunk (from row `skip`) and its diagnostics go
    /// out. Frame-driven, its first row is sent at once; on the control clock it waits for
    /// the next tick.
    fn send_planned(&mut self, planned: Planned, skip: usize) {
        let (report, frames) = match planned.outcome {
            Ok(step) => (step.report, step.frames),
            Err((fault, msg)) => return self.shared.fault(fault, msg),
        };
        if !self.task_current() {
            return self.shared.discard_step("its goal changed mid-step");
        }
        let settings = Arc::clone(&self.settings);
        let clock = self.shared.clock();
        let frame = planned.frame;
        let ee_pose = self.shared.ee_pose();
        let ee_position = match &ee_pose {
            Ok(Some(p)) => Some(p.pose.position.into()),
            _ => None,
        };
        let stepped = Stepped {
            source: frame,
            report,
        };
        let record = self
            .controller
            .judge(stepped, &StepClock::Live(clock), ee_position);
        let refused = record.refusal.clone();
        let enabled = settings.commands.enable_output;
        lock(&self.shared.status).counters.values_clipped += record.clipped as u64;
        let send_now = self.clock.is_none();
        // The actions go out first; the diagnostics then carry any refusal.
        match refused {
            None => {
                if enabled {
                    self.publish_chunk(&record, send_now.then_some(skip));
                }
                let node_ms =
                    planned.received.elapsed().as_secs_f64() * 1e3 - record.report.latency_ms.total;
                let mut status = lock(&self.shared.status);
                status.counters.frames_planned += 1;
                status.counters.actions_skipped += skip as u64;
                status.overhead_ms = Some(node_ms);
            }
            Some(refusal) => {
                let step = format!(
                    "episode {} step {}",
                    record.report.episode, record.report.step
                );
                // A transform that is missing or stale says why there is no pose.
                let why = match (&refusal, &ee_pose) {
                    (Refusal::NoPose, Err(reason)) => format!(" ({reason})"),
                    _ => String::new(),
                };
                self.shared
                    .fault(Fault::from(&refusal), format!("{step}: {refusal}{why}"));
            }
        }
        self.publish_diagnostics(&record, enabled);
        self.publish_overlay(&record, frames);
        if enabled && skip < record.published.len() {
            let next = if send_now { skip + 1 } else { skip };
            self.chunk = Some(Chunk { record, next });
        }
    }
}

mod publish;
#[cfg(test)]
mod tests;
