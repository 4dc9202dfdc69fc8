//! The inference worker: one slot for the latest frame (no queue), the engine on its own
//! thread, counters for every frame's fate, and the messages it publishes.
//!
//! Every camera frame received ends in exactly one counter: dropped (replaced in the slot
//! before the worker took it), rejected (could not be decoded), stale, without an
//! instruction, incomplete (OpenVLA-OFT's wrist image or proprio missing or out of sync),
//! failed (the engine erred), non-finite, or planned (a chunk came of it). Once the worker
//! is idle their sum is `frames_received`.
//!
//! With `control_rate` 0 every frame plans a chunk and its first action goes out. Above
//! 0 a control tick streams the current chunk one action at a time and plans the next
//! from the latest frame when it runs out, as OpenVLA-OFT executes open loop.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use image::RgbImage;
use ros2_client::Publisher;

use super::decode::{decode_compressed, decode_image, DecodeError};
use super::params::Settings;
use crate::msgs::{
    self, CacheDiagnostics, DiagnosticArray, DiagnosticStatus, Header, KeyValue, Time,
};
use crate::policy::{Engine, StepReport};

/// A frame as it came off the wire; decoded by the worker, never in a DDS callback.
pub enum Frame {
    Raw(msgs::Image),
    Compressed(msgs::CompressedImage),
}

impl Frame {
    fn header(&self) -> &Header {
        match self {
            Self::Raw(m) => &m.header,
            Self::Compressed(m) => &m.header,
        }
    }

    fn decode(&self, max_pixels: u64) -> Result<RgbImage, DecodeError> {
        match self {
            Self::Raw(m) => decode_image(m, max_pixels),
            Self::Compressed(m) => decode_compressed(m, max_pixels),
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct Counters {
    pub frames_received: u64,
    pub frames_dropped: u64,
    pub frames_rejected: u64,
    pub frames_stale: u64,
    pub frames_without_instruction: u64,
    pub frames_incomplete: u64,
    pub frames_planned: u64,
    pub steps_failed: u64,
    pub actions_nonfinite: u64,
    pub actions_published: u64,
    pub instructions_rejected: u64,
    pub messages_undecodable: u64,
    pub image_publishers_lost: u64,
}

#[derive(Default)]
struct Status {
    counters: Counters,
    last_error: String,
    last_error_at: Option<Instant>,
    instruction: Option<String>,
    last_step: Option<CacheDiagnostics>,
    /// The last published action: DDS delivery of its frame to publication, less inference.
    overhead_ms: Option<f64>,
}

#[derive(Default)]
struct Inbox {
    /// The latest camera frame and when DDS delivered it.
    frame: Option<(Frame, Instant)>,
    /// OpenVLA-OFT's inputs beside the camera: the latest of each, kept until a newer one.
    wrist: Option<Arc<Frame>>,
    proprio: Option<Arc<msgs::JointState>>,
    instruction: Option<String>,
    reset: bool,
    shutdown: bool,
}

/// State shared between the DDS side, the parameter callbacks and the worker.
pub struct Shared {
    inbox: Mutex<Inbox>,
    wake: Condvar,
    status: Mutex<Status>,
    settings: Mutex<Settings>,
    settings_generation: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic elsewhere must not take the node down with it: the data stays usable.
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Counter slots, so that errors name the counter they bump.
#[derive(Debug, Clone, Copy)]
pub enum Fault {
    Rejected,
    Stale,
    Incomplete,
    Failed,
    NonFinite,
    Instruction,
    Undecodable,
    PublisherLost,
}

impl Shared {
    pub fn new(settings: Settings) -> Self {
        Self {
            inbox: Mutex::default(),
            wake: Condvar::new(),
            status: Mutex::default(),
            settings: Mutex::new(settings),
            settings_generation: AtomicU64::new(0),
        }
    }

    pub fn settings(&self) -> Settings {
        lock(&self.settings).clone()
    }

    /// Checks a value against the current settings without applying it.
    pub fn check_setting(
        &self,
        name: &str,
        value: &ros2_client::ParameterValue,
    ) -> Result<(), String> {
        lock(&self.settings).clone().apply(name, value)
    }

    pub fn apply_setting(
        &self,
        name: &str,
        value: &ros2_client::ParameterValue,
    ) -> Result<(), String> {
        lock(&self.settings).apply(name, value)?;
        self.settings_generation.fetch_add(1, Ordering::SeqCst);
        Ok(())
    }

    /// The latest frame wins: one still waiting is dropped and counted.
    pub fn offer_frame(&self, frame: Frame) {
        let replaced = lock(&self.inbox)
            .frame
            .replace((frame, Instant::now()))
            .is_some();
        let mut status = lock(&self.status);
        status.counters.frames_received += 1;
        if replaced {
            status.counters.frames_dropped += 1;
        }
        drop(status);
        self.wake.notify_one();
    }

    /// The wrist camera does not trigger a step: the camera frame does.
    pub fn offer_wrist(&self, frame: Frame) {
        lock(&self.inbox).wrist = Some(Arc::new(frame));
    }

    pub fn offer_proprio(&self, state: msgs::JointState) {
        lock(&self.inbox).proprio = Some(Arc::new(state));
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

    pub fn request_reset(&self) {
        lock(&self.inbox).reset = true;
        self.wake.notify_one();
    }

    pub fn shutdown(&self) {
        lock(&self.inbox).shutdown = true;
        self.wake.notify_one();
    }

    /// Counts a fault, keeps it as `last_error` and logs it.
    pub fn fault(&self, fault: Fault, message: String) {
        tracing::warn!(?fault, "{message}");
        let mut status = lock(&self.status);
        let c = &mut status.counters;
        match fault {
            Fault::Rejected => c.frames_rejected += 1,
            Fault::Stale => c.frames_stale += 1,
            Fault::Incomplete => c.frames_incomplete += 1,
            Fault::Failed => c.steps_failed += 1,
            Fault::NonFinite => c.actions_nonfinite += 1,
            Fault::Instruction => c.instructions_rejected += 1,
            Fault::Undecodable => c.messages_undecodable += 1,
            Fault::PublisherLost => c.image_publishers_lost += 1,
        }
        status.last_error = message;
        status.last_error_at = Some(Instant::now());
    }

    pub fn counters(&self) -> Counters {
        lock(&self.status).counters.clone()
    }

    /// The /diagnostics view: every counter and the last step's figures as key/values.
    pub fn diagnostic_array(&self, node: &str) -> DiagnosticArray {
        let status = lock(&self.status);
        let c = &status.counters;
        let mut values: Vec<(&str, String)> = vec![
            ("frames_received", c.frames_received.to_string()),
            ("frames_dropped", c.frames_dropped.to_string()),
            ("frames_rejected", c.frames_rejected.to_string()),
            ("frames_stale", c.frames_stale.to_string()),
            (
                "frames_without_instruction",
                c.frames_without_instruction.to_string(),
            ),
            ("frames_incomplete", c.frames_incomplete.to_string()),
            ("frames_planned", c.frames_planned.to_string()),
            ("steps_failed", c.steps_failed.to_string()),
            ("actions_nonfinite", c.actions_nonfinite.to_string()),
            ("actions_published", c.actions_published.to_string()),
            ("instructions_rejected", c.instructions_rejected.to_string()),
            ("messages_undecodable", c.messages_undecodable.to_string()),
            ("image_publishers_lost", c.image_publishers_lost.to_string()),
            (
                "instruction",
                status.instruction.clone().unwrap_or_default(),
            ),
            ("last_error", status.last_error.clone()),
        ];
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
            ]);
        }
        if let Some(ms) = status.overhead_ms {
            values.push(("node_overhead_ms", format!("{ms:.3}")));
        }
        let recent_error = status
            .last_error_at
            .is_some_and(|t| t.elapsed() < Duration::from_secs(10));
        let (level, message) = match (&status.last_step, recent_error) {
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

pub struct Outputs {
    pub action: Publisher<msgs::Action>,
    pub chunk: Publisher<msgs::ActionChunk>,
    pub diagnostics: Publisher<CacheDiagnostics>,
}

/// One camera frame with what OpenVLA-OFT needs beside it, as the inbox held them.
struct Observation {
    frame: Frame,
    received: Instant,
    wrist: Option<Arc<Frame>>,
    proprio: Option<Arc<msgs::JointState>>,
}

struct Work {
    observation: Option<Observation>,
    instruction: Option<String>,
    reset: bool,
}

/// The planned chunk being streamed, one row per control tick.
struct Chunk {
    header: Header,
    rows: Vec<[f64; 7]>,
    /// Seven tokens per row; empty for a continuous head.
    token_ids: Vec<u32>,
    margin: f32,
    step: u64,
    episode: u64,
    next: usize,
}

impl Chunk {
    fn action(&self, row: usize) -> msgs::Action {
        let token_ids = self
            .token_ids
            .get(7 * row..7 * row + 7)
            .and_then(|t| t.try_into().ok())
            .unwrap_or([0; 7]);
        msgs::Action {
            header: self.header.clone(),
            action: self.rows[row],
            token_ids,
            margin: self.margin,
            step: self.step,
            episode: self.episode,
            chunk_index: row as u32,
        }
    }

    fn message(&self) -> msgs::ActionChunk {
        msgs::ActionChunk {
            header: self.header.clone(),
            chunk_size: self.rows.len() as u32,
            action_dim: 7,
            actions: self.rows.iter().flatten().copied().collect(),
            margin: self.margin,
            step: self.step,
            episode: self.episode,
        }
    }
}

/// The serde name of a unit enum variant (`CacheState::Reused` -> "reused").
fn snake_case<T: serde::Serialize>(value: &T) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(s)) => s,
        _ => String::new(),
    }
}

/// Seconds since `stamp`; negative when the stamp is in the future.
fn age(stamp: &Time) -> f64 {
    (Time::now().as_nanos() - stamp.as_nanos()) as f64 * 1e-9
}

fn skew(a: &Time, b: &Time) -> f64 {
    (a.as_nanos() - b.as_nanos()).abs() as f64 * 1e-9
}

pub struct Worker {
    engine: Engine,
    shared: Arc<Shared>,
    outputs: Outputs,
    instruction: Option<String>,
    generation: u64,
    chunk: Option<Chunk>,
    /// The next control tick, while `control_rate` > 0.
    next_tick: Option<Instant>,
}

impl Worker {
    pub fn new(engine: Engine, shared: Arc<Shared>, outputs: Outputs) -> Self {
        let generation = shared.settings_generation.load(Ordering::SeqCst);
        let next_tick = (shared.settings().control_rate > 0.0).then(Instant::now);
        Self {
            engine,
            shared,
            outputs,
            instruction: None,
            generation,
            chunk: None,
            next_tick,
        }
    }

    /// Waits for an instruction, a reset, or: frame-driven, a frame; rate-driven, the next
    /// tick (the frame then stays in the inbox until a tick plans from it).
    fn next(&self) -> Option<Work> {
        let mut inbox = lock(&self.shared.inbox);
        loop {
            if inbox.shutdown {
                return None;
            }
            let tick_due = self.next_tick.map(|t| Instant::now() >= t);
            let frame_due = tick_due.is_none() && inbox.frame.is_some();
            if frame_due || tick_due == Some(true) || inbox.instruction.is_some() || inbox.reset {
                let observation = frame_due.then(|| take_observation(&mut inbox)).flatten();
                return Some(Work {
                    observation,
                    instruction: inbox.instruction.take(),
                    reset: std::mem::take(&mut inbox.reset),
                });
            }
            inbox = match self.next_tick {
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

    /// Runs until [`Shared::shutdown`].
    pub fn run(mut self) {
        while let Some(work) = self.next() {
            if work.reset {
                self.engine.reset();
                self.chunk = None;
                tracing::info!("reset: the next frame starts a new episode");
            }
            if let Some(text) = work.instruction {
                if self.instruction.as_ref() != Some(&text) {
                    tracing::info!(instruction = %text, "new instruction: the next frame starts a new episode");
                    lock(&self.shared.status).instruction = Some(text.clone());
                    self.instruction = Some(text);
                    self.chunk = None;
                }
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
        tracing::info!("worker stopped");
    }

    fn apply_settings(&mut self) {
        let settings = self.shared.settings();
        if let Err(e) = self.engine.set_cache_config(settings.cache) {
            self.shared.fault(
                Fault::Failed,
                format!("cannot apply the cache settings: {e:#}"),
            );
        }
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
        match &mut self.chunk {
            Some(chunk) if chunk.next < chunk.rows.len() => {
                let action = chunk.action(chunk.next);
                chunk.next += 1;
                self.publish_action(action);
            }
            _ => {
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
        let header = observation.frame.header().clone();
        if let Some(age) = stale(&header, &settings) {
            let msg = format!(
                "frame {age:.3} s old is past stale_image_timeout {} s",
                settings.stale_image_timeout
            );
            return self.shared.fault(Fault::Stale, msg);
        }
        let images = match self.images(&observation, &settings) {
            Ok(images) => images,
            Err((fault, msg)) => return self.shared.fault(fault, msg),
        };
        let proprio = match self.proprio(&observation, &settings) {
            Ok(p) => p,
            Err(msg) => return self.shared.fault(Fault::Incomplete, msg),
        };
        let Some(instruction) = self.instruction.as_deref() else {
            let mut status = lock(&self.shared.status);
            status.counters.frames_without_instruction += 1;
            if status.counters.frames_without_instruction == 1 {
                tracing::info!(
                    "frames arrive but no instruction yet: waiting for /vla/instruction"
                );
            }
            return;
        };
        let engine_observation = crate::policy::engine::Observation {
            images: &images,
            proprio: proprio.as_deref(),
        };
        // A panic inside the engine must not end the worker: it becomes a counted fault, and
        // the episode restarts cold rather than trust state left half-written.
        let step = std::panic::catch_unwind(AssertUnwindSafe(|| {
            self.engine
                .step_observation(&engine_observation, instruction)
        }));
        let report = match step {
            Ok(Ok(report)) => report,
            Ok(Err(e)) => {
                return self
                    .shared
                    .fault(Fault::Failed, format!("inference failed: {e:#}"))
            }
            Err(panic) => {
                self.engine.reset();
                let what = panic
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| panic.downcast_ref::<&str>().copied())
                    .unwrap_or("unknown panic");
                let msg = format!("inference panicked: {what}; episode reset");
                return self.shared.fault(Fault::Failed, msg);
            }
        };
        // The actions go out first; the diagnostics then carry any fault they met.
        match chunk(header.clone(), &report, &settings) {
            Ok(chunk) => {
                if let Err(e) = self.outputs.chunk.publish(chunk.message()) {
                    tracing::warn!("cannot publish the action chunk: {e:?}");
                }
                self.publish_action(chunk.action(0));
                let node_ms =
                    observation.received.elapsed().as_secs_f64() * 1e3 - report.latency_ms.total;
                let mut status = lock(&self.shared.status);
                status.counters.frames_planned += 1;
                status.overhead_ms = Some(node_ms);
                drop(status);
                self.chunk = Some(Chunk { next: 1, ..chunk });
            }
            Err((fault, msg)) => self.shared.fault(fault, msg),
        }
        let diagnostics = self.cache_diagnostics(&header, &report);
        if let Err(e) = self.outputs.diagnostics.publish(diagnostics.clone()) {
            tracing::warn!("cannot publish cache diagnostics: {e:?}");
        }
        lock(&self.shared.status).last_step = Some(diagnostics);
    }

    fn publish_action(&self, action: msgs::Action) {
        if let Err(e) = self.outputs.action.publish(action) {
            tracing::warn!("cannot publish the action: {e:?}");
        }
        lock(&self.shared.status).counters.actions_published += 1;
    }

    /// The decoded images the checkpoint takes: the camera's, then OFT's wrist image.
    fn images(
        &self,
        observation: &Observation,
        settings: &Settings,
    ) -> Result<Vec<RgbImage>, (Fault, String)> {
        let decode = |frame: &Frame, what: &str| {
            frame
                .decode(settings.max_image_pixels)
                .map_err(|e| (Fault::Rejected, format!("{what} rejected: {e}")))
        };
        let mut images = vec![decode(&observation.frame, "frame")?];
        if self.engine.images_per_observation() > 1 {
            let Some(wrist) = &observation.wrist else {
                let msg = "no wrist image yet: this checkpoint takes a wrist image per step";
                return Err((Fault::Incomplete, msg.into()));
            };
            check_sync("wrist image", wrist.header(), observation, settings)
                .map_err(|msg| (Fault::Incomplete, msg))?;
            images.push(decode(wrist, "wrist image")?);
        }
        Ok(images)
    }

    /// Raw proprio, for checkpoints that use it.
    fn proprio(
        &self,
        observation: &Observation,
        settings: &Settings,
    ) -> Result<Option<Vec<f64>>, String> {
        if !self.engine.needs_proprio() {
            return Ok(None);
        }
        let Some(state) = &observation.proprio else {
            return Err("no proprio yet: this checkpoint takes proprio per step".into());
        };
        check_sync("proprio", &state.header, observation, settings)?;
        Ok(Some(state.position.clone()))
    }

    fn cache_diagnostics(&self, header: &Header, r: &StepReport) -> CacheDiagnostics {
        let status = lock(&self.shared.status);
        let sat = |n: u64| u32::try_from(n).unwrap_or(u32::MAX);
        CacheDiagnostics {
            header: header.clone(),
            step: r.step,
            episode: r.episode,
            mode: r.mode.as_str().to_string(),
            margin: r.margin,
            margin_threshold: r.margin_threshold,
            gate_fired: r.gate_fired,
            cache_state: snake_case(&r.cache_state),
            static_patches: sat(r.static_patches as u64),
            task_relevant_patches: sat(r.task_relevant_patches as u64),
            reused_patches: sat(r.reused_patches as u64),
            layer_reuse: r.layer_reuse.clone(),
            tflops: r.tflops,
            tflops_full: r.tflops_full,
            latency_ms: r.latency_ms.total as f32,
            dropped_frames: sat(status.counters.frames_dropped),
            rejected_frames: sat(status.counters.frames_rejected),
            last_error: status.last_error.clone(),
        }
    }
}

/// Takes the latest frame, with the latest wrist image and proprio beside it.
fn take_observation(inbox: &mut Inbox) -> Option<Observation> {
    let (frame, received) = inbox.frame.take()?;
    Some(Observation {
        frame,
        received,
        wrist: inbox.wrist.clone(),
        proprio: inbox.proprio.clone(),
    })
}

/// How old the frame is, if past `stale_image_timeout`.
fn stale(header: &Header, settings: &Settings) -> Option<f64> {
    let age = age(&header.stamp);
    (settings.stale_image_timeout > 0.0 && age > settings.stale_image_timeout).then_some(age)
}

fn check_sync(
    what: &str,
    header: &Header,
    observation: &Observation,
    settings: &Settings,
) -> Result<(), String> {
    let skew = skew(&header.stamp, &observation.frame.header().stamp);
    if settings.max_sync_skew > 0.0 && skew > settings.max_sync_skew {
        return Err(format!(
            "{what} stamped {skew:.3} s from the camera frame, past max_sync_skew {} s",
            settings.max_sync_skew
        ));
    }
    Ok(())
}

/// The report's chunk as it goes out: seven finite values a row, clipped.
fn chunk(
    header: Header,
    report: &StepReport,
    settings: &Settings,
) -> Result<Chunk, (Fault, String)> {
    let step = format!("episode {} step {}", report.episode, report.step);
    let tokens = &report.token_ids;
    if !tokens.is_empty() && tokens.len() != 7 * report.action_chunk.len() {
        let msg = format!(
            "{step}: {} action tokens for {} actions of 7",
            tokens.len(),
            report.action_chunk.len()
        );
        return Err((Fault::Failed, msg));
    }
    let mut rows = Vec::with_capacity(report.action_chunk.len());
    for row in &report.action_chunk {
        let mut action: [f64; 7] = row.as_slice().try_into().map_err(|_| {
            let msg = format!(
                "{step}: the model gives {} action dims, Action.msg carries 7",
                row.len()
            );
            (Fault::Failed, msg)
        })?;
        if let Some(bad) = action.iter().find(|a| !a.is_finite()) {
            return Err((
                Fault::NonFinite,
                format!("{step}: action value {bad} is not finite; not published"),
            ));
        }
        settings.clip(&mut action);
        rows.push(action);
    }
    if rows.is_empty() {
        return Err((Fault::Failed, format!("{step}: the model gave no action")));
    }
    if let Some(age) = stale(&header, settings) {
        return Err((
            Fault::Stale,
            format!("{step}: frame was {age:.3} s old when inference ended; not published"),
        ));
    }
    Ok(Chunk {
        header,
        rows,
        token_ids: tokens.clone(),
        margin: report.margin,
        step: report.step,
        episode: report.episode,
        next: 0,
    })
}
