//! The inference worker: one slot for the latest frame (no queue), the engine on its own
//! thread, counters for every frame's fate, and the messages it publishes.
//!
//! Every frame received ends in exactly one counter: dropped (replaced in the slot before
//! the worker took it), rejected (could not be decoded), stale, without an instruction,
//! failed (the engine erred), non-finite, or published. Once the worker is idle their sum
//! is `frames_received`.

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
    /// The latest frame and when DDS delivered it.
    frame: Option<(Frame, Instant)>,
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
    pub diagnostics: Publisher<CacheDiagnostics>,
}

struct Work {
    frame: Option<(Frame, Instant)>,
    instruction: Option<String>,
    reset: bool,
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

pub struct Worker {
    engine: Engine,
    shared: Arc<Shared>,
    outputs: Outputs,
    instruction: Option<String>,
    generation: u64,
}

impl Worker {
    pub fn new(engine: Engine, shared: Arc<Shared>, outputs: Outputs) -> Self {
        let generation = shared.settings_generation.load(Ordering::SeqCst);
        Self {
            engine,
            shared,
            outputs,
            instruction: None,
            generation,
        }
    }

    fn next(&self) -> Option<Work> {
        let mut inbox = lock(&self.shared.inbox);
        loop {
            if inbox.shutdown {
                return None;
            }
            if inbox.frame.is_some() || inbox.instruction.is_some() || inbox.reset {
                return Some(Work {
                    frame: inbox.frame.take(),
                    instruction: inbox.instruction.take(),
                    reset: std::mem::take(&mut inbox.reset),
                });
            }
            inbox = self
                .shared
                .wake
                .wait(inbox)
                .unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Runs until [`Shared::shutdown`].
    pub fn run(mut self) {
        while let Some(work) = self.next() {
            if work.reset {
                self.engine.reset();
                tracing::info!("reset: the next frame starts a new episode");
            }
            if let Some(text) = work.instruction {
                if self.instruction.as_ref() != Some(&text) {
                    tracing::info!(instruction = %text, "new instruction: the next frame starts a new episode");
                    lock(&self.shared.status).instruction = Some(text.clone());
                    self.instruction = Some(text);
                }
            }
            let generation = self.shared.settings_generation.load(Ordering::SeqCst);
            if generation != self.generation {
                self.generation = generation;
                let cache = self.shared.settings().cache;
                if let Err(e) = self.engine.set_cache_config(cache) {
                    self.shared.fault(
                        Fault::Failed,
                        format!("cannot apply the cache settings: {e:#}"),
                    );
                }
            }
            if let Some((frame, received)) = work.frame {
                self.step(&frame, received);
            }
        }
        tracing::info!("worker stopped");
    }

    fn step(&mut self, frame: &Frame, received: Instant) {
        let settings = self.shared.settings();
        let header = frame.header().clone();
        let stale = |header: &Header| {
            let age = age(&header.stamp);
            (settings.stale_image_timeout > 0.0 && age > settings.stale_image_timeout)
                .then_some(age)
        };
        if let Some(age) = stale(&header) {
            let msg = format!(
                "frame {:.3} s old is past stale_image_timeout {} s",
                age, settings.stale_image_timeout
            );
            return self.shared.fault(Fault::Stale, msg);
        }
        let image = match frame.decode(settings.max_image_pixels) {
            Ok(image) => image,
            Err(e) => {
                return self
                    .shared
                    .fault(Fault::Rejected, format!("frame rejected: {e}"))
            }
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
        // A panic inside the engine must not end the worker: it becomes a counted fault, and
        // the episode restarts cold rather than trust state left half-written.
        let step =
            std::panic::catch_unwind(AssertUnwindSafe(|| self.engine.step(&image, instruction)));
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
        // The action goes out first; the diagnostics then carry any fault it met.
        match self.action(header.clone(), &report, &settings) {
            Ok(action) => {
                if let Err(e) = self.outputs.action.publish(action) {
                    tracing::warn!("cannot publish the action: {e:?}");
                }
                let node_ms = received.elapsed().as_secs_f64() * 1e3 - report.latency_ms.total;
                let mut status = lock(&self.shared.status);
                status.counters.actions_published += 1;
                status.overhead_ms = Some(node_ms);
            }
            Err((fault, msg)) => self.shared.fault(fault, msg),
        }
        let diagnostics = self.cache_diagnostics(&header, &report);
        if let Err(e) = self.outputs.diagnostics.publish(diagnostics.clone()) {
            tracing::warn!("cannot publish cache diagnostics: {e:?}");
        }
        lock(&self.shared.status).last_step = Some(diagnostics);
    }

    fn action(
        &self,
        header: Header,
        report: &StepReport,
        settings: &Settings,
    ) -> Result<msgs::Action, (Fault, String)> {
        let step = format!("episode {} step {}", report.episode, report.step);
        let mut action: [f64; 7] = report.action.as_slice().try_into().map_err(|_| {
            (
                Fault::Failed,
                format!(
                    "{step}: the model gives {} action dims, Action.msg carries 7",
                    report.action.len()
                ),
            )
        })?;
        // OpenVLA: the 7 tokens of the action. OpenVLA-OFT's discrete head: a chunk of 7 per
        // tick, the first 7 are the executed action's; its L1 head has none (zeros).
        let tokens = &report.token_ids;
        let token_ids: [u32; 7] = match tokens.len() {
            0 => [0; 7],
            n if n % 7 == 0 => tokens[..7].try_into().unwrap_or([0; 7]),
            n => {
                let msg = format!("{step}: {n} action tokens, not a multiple of Action.msg's 7");
                return Err((Fault::Failed, msg));
            }
        };
        if let Some(bad) = action.iter().find(|a| !a.is_finite()) {
            return Err((
                Fault::NonFinite,
                format!("{step}: action value {bad} is not finite; not published"),
            ));
        }
        if let Some(age) = (settings.stale_image_timeout > 0.0)
            .then(|| age(&header.stamp))
            .filter(|&age| age > settings.stale_image_timeout)
        {
            return Err((
                Fault::Stale,
                format!("{step}: frame was {age:.3} s old when inference ended; not published"),
            ));
        }
        settings.clip(&mut action);
        Ok(msgs::Action {
            header,
            action,
            token_ids,
            margin: report.margin,
            step: report.step,
            episode: report.episode,
        })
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
