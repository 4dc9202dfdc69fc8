//! One run (a mode and θ_m) over the bag: its events through the node's runtime, each
//! step into steps.jsonl as it ends.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use image::RgbImage;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};

use super::bag::{self, for_each_event, Bag, Event, Topics};
use super::overlays::Overlays;
use super::report::{EpisodeInfo, ReplayStep, RunResult, RunSpec};
use super::resume::Session;
use super::steps_log::StepsLog;
use super::{ReplayFault, ReplayOptions};
use crate::policy::Engine;
use crate::runtime::{
    Companions, FrameStamp, Skipped, Stamped, StepClock, StepController, StepError, StepInput,
};

/// Counts and episodes of a run, the same for every run over the same frames.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RunLog {
    pub episodes: Vec<EpisodeInfo>,
    pub frames_without_instruction: u64,
    pub frames_incomplete: u64,
    pub frames_stale: u64,
    pub empty_instructions_refused: u64,
}

/// What every run of one replay reads.
pub struct Inputs<'a> {
    pub bag: &'a Bag,
    pub topics: &'a Topics,
    pub opts: &'a ReplayOptions,
    pub progress: &'a ProgressBar,
    pub session: &'a Session,
}

/// One run's state while it streams the bag.
struct Run<'a> {
    engine: &'a mut Engine,
    controller: StepController,
    result: RunResult,
    log: RunLog,
    instruction: Option<String>,
    companions: Companions<RgbImage>,
    episode_per_instruction: bool,
}

impl Run<'_> {
    /// Takes one event, and gives the step a frame made; `Err` stops the run at a step the
    /// engine refused.
    fn event(&mut self, event: Event) -> Result<Option<ReplayStep>, ReplayFault> {
        match event {
            Event::Instruction(text) if text.trim().is_empty() => {
                self.log.empty_instructions_refused += 1;
            }
            Event::Instruction(text) => {
                if self.episode_per_instruction {
                    self.engine.reset();
                }
                self.instruction = Some(text);
            }
            Event::Wrist(wrist) => {
                self.companions.wrist = Some(Stamped {
                    stamp_ns: wrist.header.stamp.as_nanos(),
                    value: wrist.image,
                });
            }
            Event::Proprio(state) => {
                self.companions.proprio = Some(Stamped {
                    stamp_ns: state.header.stamp.as_nanos(),
                    value: Arc::from(state.position),
                });
            }
            Event::Frame(frame) => return self.frame(frame),
        }
        Ok(None)
    }

    fn frame(&mut self, frame: bag::Frame) -> Result<Option<ReplayStep>, ReplayFault> {
        let name = self.result.spec.name();
        let Some(text) = self.instruction.clone() else {
            self.log.frames_without_instruction += 1;
            return Ok(None);
        };
        let input = StepInput {
            source: FrameStamp::of(&frame.header),
            camera: frame.image,
            companions: &self.companions,
            instruction: &text,
            ee_position: None,
        };
        // The node judges a frame's age when it arrives and when its step ends.
        let clock = StepClock::Replayed {
            received_ns: frame.log_time as i64,
        };
        let t = Instant::now();
        let record = match self.controller.step(self.engine, input, &clock) {
            Ok(record) => record,
            Err(StepError::Skipped(why)) => {
                tracing::debug!(run = %name, frame = frame.index, "left out: {why}");
                match why {
                    Skipped::Stale(_) => self.log.frames_stale += 1,
                    Skipped::Incomplete(_) => self.log.frames_incomplete += 1,
                }
                return Ok(None);
            }
            Err(StepError::Failed(e)) => {
                return Err(ReplayFault::Step {
                    run: name,
                    frame: frame.index,
                    message: format!("{e:#}"),
                })
            }
        };
        self.result.inference_s += t.elapsed().as_secs_f64();
        self.count_episode(&text, frame.index, record.report.step);
        tracing::debug!(run = %name, frame = frame.index, step = record.report.step, margin = record.report.margin, gate_fired = record.report.gate_fired, "step");
        Ok(Some(ReplayStep {
            run: name,
            frame: frame.index,
            log_time: frame.log_time,
            record,
        }))
    }

    fn count_episode(&mut self, instruction: &str, frame: u64, step: u64) {
        if step == 0 || self.log.episodes.is_empty() {
            self.log.episodes.push(EpisodeInfo {
                index: self.log.episodes.len() as u64,
                instruction: instruction.to_string(),
                first_frame: frame,
                steps: 0,
            });
        }
        if let Some(episode) = self.log.episodes.last_mut() {
            episode.steps += 1;
        }
    }
}

/// One configuration over the whole bag (or up to its first fault, or a stop asked for),
/// each step checked against or appended to `steps`, and drawn into `overlays` (with full
/// inference's run to compare with, once it has run).
pub fn run_one(
    engine: &mut Engine,
    inputs: &Inputs,
    spec: RunSpec,
    steps: &mut StepsLog,
    overlays: Option<(&mut Overlays, Option<&RunResult>)>,
) -> Result<(RunResult, RunLog, Option<ReplayFault>)> {
    let opts = inputs.opts;
    let mut overlays = match overlays {
        Some((o, full)) => {
            o.begin_run(&spec, full)?;
            Some(o)
        }
        None => None,
    };
    engine.set_cache_config(opts.cache_config(&spec))?;
    engine.restart();
    inputs.progress.set_message(spec.name());
    let mut run = Run {
        controller: StepController::for_engine(engine, opts.guard.clone(), opts.max_sync_skew),
        engine,
        result: RunResult {
            spec,
            steps: Vec::new(),
            wall_s: 0.0,
            inference_s: 0.0,
        },
        log: RunLog::default(),
        instruction: opts.instruction.clone(),
        companions: Companions::default(),
        episode_per_instruction: opts.episode_per_instruction,
    };
    let mut step_fault = None;
    let mut log_error = None;
    let start = Instant::now();
    let streamed = for_each_event(inputs.bag, inputs.topics, opts.max_image_pixels, |event| {
        if matches!(event, Event::Frame(_)) {
            inputs.progress.inc(1);
        }
        match run.event(event) {
            Ok(None) => Ok(true),
            Ok(Some(step)) => {
                let recorded = steps
                    .record(&step)
                    .and_then(|()| match overlays.as_deref_mut() {
                        Some(o) => o.step(&step, run.engine.prepared_frames()),
                        None => Ok(()),
                    });
                if let Err(e) = recorded {
                    log_error = Some(e);
                    return Ok(false);
                }
                run.result.steps.push(step);
                if inputs.session.stopping() {
                    step_fault = Some(ReplayFault::Interrupted {
                        run: run.result.spec.name(),
                        steps: run.result.steps.len(),
                    });
                    return Ok(false);
                }
                Ok(true)
            }
            Err(fault) => {
                step_fault = Some(fault);
                Ok(false)
            }
        }
    });
    if let Some(e) = log_error {
        return Err(e);
    }
    if let Some(o) = overlays {
        o.end_run(&opts.out)?;
    }
    run.result.wall_s = start.elapsed().as_secs_f64();
    let fault = step_fault.or(streamed.err().map(ReplayFault::from));
    if let Some(f) = &fault {
        let (name, steps) = (run.result.spec.name(), run.result.steps.len());
        tracing::warn!(run = %name, steps, "stopped: {f}");
    }
    Ok((run.result, run.log, fault))
}
