//! Offline replay of recorded bags: every configuration (full, VLA-Cache, gated at each θ_m)
//! runs over the same frames, and the report says what caching cost and what it changed
//! against full inference ("accuracy" here is token agreement with full on the same frame).
//! See `gvla replay --help`.
//!
//! Input: a rosbag2 directory (metadata.yaml) with MCAP or sqlite3 storage, or a bare
//! `.mcap` or `.db3` file (MCAP chunk compression, zstd or lz4, is read; rosbag2's own
//! file/message compression is refused). sensor_msgs Image and
//! CompressedImage and std_msgs String are decoded from CDR. A change of the instruction's
//! text starts a new episode, as in the node.
//!
//! Outputs in the output directory: report.json, report.md and steps.jsonl (byte-identical
//! for the same bag and settings: no wall-clock times), timing.json (latency and
//! throughput, which vary), the plots gating_trace, threshold_sensitivity and
//! accuracy_compute (PNG and SVG), and the output bag `bag/` (rosbag2, MCAP; its
//! CacheDiagnostics carry the measured latency, so it is not byte-identical).
//!
//! A bad bag (truncated or damaged file, no image topic, a wrong message type on a topic,
//! an image that does not decode, e.g. an unknown compression) or a step the engine refuses
//! (a JointState of the wrong length) stops the replay at the fault; everything is still
//! written for the frames before it, marked "partial", with the fault in the report.
//!
//! Frames go through the node's runtime: OpenVLA-OFT's companions are paired as the node
//! pairs them, and every action through the same guard (limits, finite values, staleness by
//! the frame's log time plus the step's latency), so the figures describe what the node
//! would publish.

pub mod bag;
pub mod calibrate;
pub mod out_bag;
pub mod plots;
pub mod report;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use image::RgbImage;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use thiserror::Error;

use self::bag::{choose_topics, for_each_event, Bag, BagError, Event, OftTopics, Topics};
use self::report::{EpisodeInfo, FaultInfo, ReplayStep, Report, RunResult, RunSpec, Timing};
use crate::policy::{CacheConfig, Engine, Sweep};
use crate::preprocess::Preprocessing;
use crate::runtime::{
    Companions, FrameStamp, GuardConfig, Skipped, Stamped, StepClock, StepController, StepError,
    StepInput,
};

/// What to replay and how.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub bag: PathBuf,
    pub out: PathBuf,
    /// The runs; full always runs first: it is the reference.
    pub sweep: Sweep,
    /// The gating trace shows the gated run with the θ_m nearest to this.
    pub trace_threshold: f32,
    pub image_topic: Option<String>,
    pub instruction_topic: String,
    /// OpenVLA-OFT checkpoints: the wrist camera and proprio (sensor_msgs/JointState).
    pub wrist_topic: String,
    pub proprio_topic: String,
    /// Seconds: a wrist image or proprio stamped further from its camera frame leaves the
    /// frame out, as the node does (0: no check).
    pub max_sync_skew: f64,
    /// Used until the bag's first instruction message, or throughout without one.
    pub instruction: Option<String>,
    pub max_image_pixels: u64,
    /// The other cache knobs, shared by all runs.
    pub cache: CacheConfig,
    /// The node's action guard.
    pub guard: GuardConfig,
}

impl ReplayOptions {
    /// full first (the reference), then the other modes in the order given, gated as its
    /// grid.
    pub fn runs(&self) -> Vec<RunSpec> {
        self.sweep.runs_after_full()
    }

    fn cache_config(&self, spec: &RunSpec) -> CacheConfig {
        spec.cache_config(&self.cache)
    }
}

/// What stopped a replay before the bag's end.
#[derive(Debug, Error)]
pub enum ReplayFault {
    #[error(transparent)]
    Bag(#[from] BagError),
    /// The engine refused a frame of the bag (e.g. proprio of the wrong length).
    #[error("run {run}: frame {frame} of the bag: {message}")]
    Step {
        run: String,
        frame: u64,
        message: String,
    },
}

impl ReplayFault {
    fn info(&self) -> FaultInfo {
        let kind = match self {
            Self::Bag(b) => b.kind(),
            Self::Step { .. } => "inference",
        };
        FaultInfo {
            kind: kind.to_string(),
            message: self.to_string(),
        }
    }
}

/// What a replay produced.
#[derive(Debug)]
pub struct Outcome {
    pub report: Report,
    /// None when the bag could not be replayed at all.
    pub timing: Option<Timing>,
    pub fault: Option<ReplayFault>,
    pub files: Vec<PathBuf>,
    /// Every run's steps, full first.
    pub runs: Vec<RunResult>,
}

/// Counts and episodes of a run, the same for every run over the same frames.
#[derive(Default)]
struct RunLog {
    episodes: Vec<EpisodeInfo>,
    frames_without_instruction: u64,
    frames_incomplete: u64,
    frames_stale: u64,
    empty_instructions_refused: u64,
}

/// One run's state while it streams the bag.
struct Run<'a> {
    engine: &'a mut Engine,
    controller: StepController,
    result: RunResult,
    log: RunLog,
    instruction: Option<String>,
    companions: Companions<RgbImage>,
}

impl Run<'_> {
    /// Takes one event; `Err` stops the run at a step the engine refused.
    fn event(&mut self, event: Event) -> Result<(), ReplayFault> {
        match event {
            Event::Instruction(text) if text.trim().is_empty() => {
                self.log.empty_instructions_refused += 1;
            }
            Event::Instruction(text) => self.instruction = Some(text),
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
            Event::Frame(frame) => self.frame(frame)?,
        }
        Ok(())
    }

    fn frame(&mut self, frame: bag::Frame) -> Result<(), ReplayFault> {
        let name = self.result.spec.name();
        let Some(text) = self.instruction.clone() else {
            self.log.frames_without_instruction += 1;
            return Ok(());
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
                return Ok(());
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
        self.result.steps.push(ReplayStep {
            run: name,
            frame: frame.index,
            log_time: frame.log_time,
            record,
        });
        Ok(())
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

/// One configuration over the whole bag (or up to its first fault).
fn run_one(
    engine: &mut Engine,
    bag: &Bag,
    topics: &Topics,
    opts: &ReplayOptions,
    spec: RunSpec,
    progress: &ProgressBar,
) -> Result<(RunResult, RunLog, Option<ReplayFault>)> {
    engine.set_cache_config(opts.cache_config(&spec))?;
    engine.restart();
    progress.set_message(spec.name());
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
    };
    let mut step_fault = None;
    let start = Instant::now();
    let streamed = for_each_event(bag, topics, opts.max_image_pixels, |event| {
        if matches!(event, Event::Frame(_)) {
            progress.inc(1);
        }
        match run.event(event) {
            Ok(()) => Ok(true),
            Err(fault) => {
                step_fault = Some(fault);
                Ok(false)
            }
        }
    });
    run.result.wall_s = start.elapsed().as_secs_f64();
    let fault = step_fault.or(streamed.err().map(ReplayFault::from));
    if let Some(f) = &fault {
        let (name, steps) = (run.result.spec.name(), run.result.steps.len());
        tracing::warn!(run = %name, steps, "stopped at a fault: {f}");
    }
    Ok((run.result, run.log, fault))
}

/// Removes a previous output bag (only the files a replay writes) so the new one can be made.
fn clear_output_bag(dir: &Path) -> Result<()> {
    if !dir.exists() {
        return Ok(());
    }
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))? {
        let path = entry?.path();
        let ours = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n == "metadata.yaml" || n.ends_with(".mcap"));
        if ours {
            std::fs::remove_file(&path)
                .with_context(|| format!("cannot remove {}", path.display()))?;
        }
    }
    std::fs::remove_dir(dir).with_context(|| {
        format!(
            "{} holds files a replay did not write; not replacing it",
            dir.display()
        )
    })
}

/// The report of a replay that stopped at `fault` (`None`: it did not) after `runs`.
fn report_of(
    opts: &ReplayOptions,
    preprocessing: Preprocessing,
    topics: Option<&Topics>,
    frames_in_bag: u64,
    log: RunLog,
    runs: &[RunResult],
    fault: Option<&ReplayFault>,
) -> Report {
    let summaries: Vec<_> = match runs.first() {
        Some(reference) => runs
            .iter()
            .map(|r| report::summarize(r, reference))
            .collect(),
        None => Vec::new(),
    };
    let frames_replayed = runs.first().map_or(0, |r| r.steps.len() as u64);
    Report {
        bag: opts.bag.display().to_string(),
        status: match (fault, frames_replayed) {
            (None, _) => "complete",
            (Some(_), 0) => "failed",
            (Some(_), _) => "partial",
        },
        fault: fault.map(ReplayFault::info),
        image_topic: topics.map(|t| t.image.clone()),
        image_type: topics.map(|t| t.image_type.clone()),
        instruction_topic: topics.and_then(|t| t.instruction.clone()),
        frames_in_bag,
        frames_replayed,
        frames_without_instruction: log.frames_without_instruction,
        frames_incomplete: log.frames_incomplete,
        frames_stale: log.frames_stale,
        wrist_topic: topics.and_then(|t| t.wrist.as_ref().map(|(w, _)| w.clone())),
        proprio_topic: topics.and_then(|t| t.proprio.clone()),
        empty_instructions_refused: log.empty_instructions_refused,
        image_pipeline: preprocessing.pipeline,
        center_crop: preprocessing.center_crop,
        episodes: log.episodes,
        runs: summaries,
    }
}

/// A replay that could not start: the report saying so.
fn failed(opts: &ReplayOptions, preprocessing: Preprocessing, fault: BagError) -> Result<Outcome> {
    tracing::error!("{fault}");
    let fault = ReplayFault::Bag(fault);
    let report = report_of(
        opts,
        preprocessing,
        None,
        0,
        RunLog::default(),
        &[],
        Some(&fault),
    );
    report::write(&opts.out, &report, &[])?;
    Ok(Outcome {
        report,
        timing: None,
        fault: Some(fault),
        files: vec![opts.out.join("report.json"), opts.out.join("report.md")],
        runs: Vec::new(),
    })
}

fn progress_bar(len: u64) -> Result<ProgressBar> {
    let progress = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
    progress.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg:>14} [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .context("progress bar template")?
        .progress_chars("=> "),
    );
    Ok(progress)
}

/// Every run over the bag. The first run's fault stops the replay's figures there; the
/// runs after it stop at the same frame, so all cover the same frames.
fn run_all(
    engine: &mut Engine,
    bag: &Bag,
    topics: &Topics,
    opts: &ReplayOptions,
    frames_in_bag: u64,
) -> Result<(Vec<RunResult>, RunLog, Option<ReplayFault>)> {
    let specs = opts.runs();
    let depth = engine.model().config.text_config.num_hidden_layers;
    // Every run's settings are checked before the first one spends time on the bag.
    for spec in &specs {
        opts.cache_config(spec)
            .validate(depth)
            .with_context(|| format!("run {}", spec.name()))?;
    }
    let progress = progress_bar(frames_in_bag * specs.len() as u64)?;
    let mut runs = Vec::new();
    let mut first = None;
    for spec in specs {
        let (run, log, fault) = run_one(engine, bag, topics, opts, spec, &progress)?;
        first.get_or_insert((log, fault));
        runs.push(run);
    }
    progress.finish_and_clear();
    let (log, fault) = first.unwrap_or_default();
    Ok((runs, log, fault))
}

/// Replays the bag with every configuration and writes the outputs into `opts.out`.
/// Faults do not make this fail: they come back in `Outcome::fault`, with the report
/// covering what came before them. Errors are for what replay itself could not do.
pub fn replay(engine: &mut Engine, opts: &ReplayOptions) -> Result<Outcome> {
    let started = Instant::now();
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let bag_dir = opts.out.join("bag");
    clear_output_bag(&bag_dir)?;
    let bag = match Bag::open(&opts.bag) {
        Ok(bag) => bag,
        Err(fault) => return failed(opts, engine.preprocessing(), fault),
    };
    let (topic_list, scan_fault) = bag.scan();
    let scan_s = started.elapsed().as_secs_f64();
    let oft = OftTopics {
        wrist: (engine.images_per_observation() > 1).then_some(opts.wrist_topic.as_str()),
        proprio: engine
            .needs_proprio()
            .then_some(opts.proprio_topic.as_str()),
    };
    let topics = match choose_topics(
        &topic_list,
        opts.image_topic.as_deref(),
        &opts.instruction_topic,
        opts.instruction.is_some(),
        oft,
    ) {
        Ok(t) => t,
        // A bag cut before its first image reads as one without the topic: say both.
        Err(fault) => return failed(opts, engine.preprocessing(), scan_fault.unwrap_or(fault)),
    };
    let frames_in_bag: u64 = topic_list
        .iter()
        .filter(|t| t.topic == topics.image && t.msgtype == topics.image_type)
        .map(|t| t.count)
        .sum();
    tracing::info!(
        bag = %opts.bag.display(),
        image_topic = %topics.image,
        image_type = %topics.image_type,
        instruction_topic = ?topics.instruction,
        wrist_topic = ?topics.wrist,
        proprio_topic = ?topics.proprio,
        frames = frames_in_bag,
        "replaying"
    );
    let (runs, log, fault) = run_all(engine, &bag, &topics, opts, frames_in_bag)?;
    let write_start = Instant::now();
    let report = report_of(
        opts,
        engine.preprocessing(),
        Some(&topics),
        frames_in_bag,
        log,
        &runs,
        fault.as_ref(),
    );
    let files = write_outputs(opts, &bag_dir, &report, &runs)?;
    let timing = report::timing(
        &runs,
        scan_s,
        write_start.elapsed().as_secs_f64(),
        started.elapsed().as_secs_f64(),
    );
    let path = opts.out.join("timing.json");
    std::fs::write(&path, serde_json::to_string_pretty(&timing)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    let mut files = files;
    files.push(path);
    Ok(Outcome {
        report,
        timing: Some(timing),
        fault,
        files,
        runs,
    })
}

/// report.json/md, steps.jsonl, the plots (when anything was replayed) and the output bag.
fn write_outputs(
    opts: &ReplayOptions,
    bag_dir: &Path,
    report: &Report,
    runs: &[RunResult],
) -> Result<Vec<PathBuf>> {
    report::write(&opts.out, report, runs)?;
    let mut files: Vec<PathBuf> = ["report.json", "report.md", "steps.jsonl"]
        .iter()
        .map(|f| opts.out.join(f))
        .collect();
    if report.frames_replayed > 0 {
        files.extend(plots::write(
            &opts.out,
            &report.episodes,
            runs,
            &report.runs,
            opts.trace_threshold,
        )?);
    }
    files.push(out_bag::write(bag_dir, runs)?);
    Ok(files)
}
