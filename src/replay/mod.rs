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
//! accuracy_compute (PNG and SVG), the output bag `bag/` (rosbag2, MCAP; its
//! CacheDiagnostics carry the measured latency, so it is not byte-identical; a resumed
//! replay's shows 0 for the steps it read back, whose latency is not kept), and
//! replay-state.json (what a resume needs); with `--overlays` ([`overlays`]), each step's
//! cache overlay in the output bag and a contact sheet per run.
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
//!
//! A replay keeps what it computed when it is stopped: each step's line goes to steps.jsonl
//! as the step ends, a report marked partial ("interrupted") is on disk before the first
//! step, SIGINT stops after the step under way with the partial report of what was done,
//! and `replay-state.json` lets [`replay_with`] resume it to the same files as a replay
//! never stopped (see [`resume`]).

pub mod bag;
pub mod calibrate;
pub mod out_bag;
mod outputs;
pub mod overlays;
pub mod plots;
pub mod report;
pub mod resume;
mod run;
mod steps_log;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use thiserror::Error;

use self::bag::{choose_topics, Bag, BagError, OftTopics, Topics};
use self::overlays::{OverlayOptions, Overlays};
use self::report::{FaultInfo, Report, RunResult, RunSpec, Timing};
use self::resume::{EndedRun, Session, Start, State};
pub use self::run::RunLog;
use self::run::{run_one, Inputs};
use self::steps_log::StepsLog;
use crate::policy::{CacheConfig, Engine, Sweep};
use crate::preprocess::Preprocessing;
use crate::runtime::GuardConfig;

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
    /// Every instruction message starts a new episode (a bag the LIBERO bridge writes:
    /// consecutive episodes of a task share their text); otherwise only a changed text
    /// does, as in the node, which a re-published instruction does not reset.
    pub episode_per_instruction: bool,
    pub max_image_pixels: u64,
    /// The other cache knobs, shared by all runs.
    pub cache: CacheConfig,
    /// The node's action guard.
    pub guard: GuardConfig,
    /// Each step's cache overlay into the output bag, and a contact sheet per run.
    pub overlays: Option<OverlayOptions>,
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
    /// Stopped on request (SIGINT) after `steps` steps of run `run`.
    #[error(
        "interrupted after {steps} steps of run {run}: the replay did not finish; \
         `gvla replay --resume OUT` continues it"
    )]
    Interrupted { run: String, steps: usize },
    /// What the report says until the replay ends: one still saying it was killed.
    #[error(
        "interrupted: the replay did not finish (killed, or still running); \
         `gvla replay --resume OUT` continues it"
    )]
    Unfinished,
    /// The fault of a run a resumed replay read back.
    #[error("{}", .0.message)]
    Recorded(FaultInfo),
}

impl ReplayFault {
    fn info(&self) -> FaultInfo {
        let kind = match self {
            Self::Bag(b) => b.kind(),
            Self::Step { .. } => "inference",
            Self::Interrupted { .. } | Self::Unfinished => "interrupted",
            Self::Recorded(info) => return info.clone(),
        };
        FaultInfo {
            kind: kind.to_string(),
            message: self.to_string(),
        }
    }

    fn interrupted(&self) -> bool {
        matches!(self, Self::Interrupted { .. } | Self::Unfinished)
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
            (Some(f), _) if f.interrupted() => "partial",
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

/// A replay that could not start: the report saying so, and the state saying it ended.
fn failed(
    opts: &ReplayOptions,
    preprocessing: Preprocessing,
    fault: BagError,
    state: &mut State,
) -> Result<Outcome> {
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
    report::write(&opts.out, &report)?;
    state.ended = Some(report.status.to_string());
    state.write(&opts.out)?;
    Ok(Outcome {
        report,
        timing: None,
        fault: Some(fault),
        files: ["report.json", "report.md", "steps.jsonl"]
            .iter()
            .map(|f| opts.out.join(f))
            .collect(),
        runs: Vec::new(),
    })
}

/// Before the first step: the state (a fresh one, or the one resumed), steps.jsonl (new,
/// or what is on disk) and a report that says the replay did not finish, which stays if it
/// is killed.
fn begin(
    opts: &ReplayOptions,
    preprocessing: Preprocessing,
    session: &Session,
) -> Result<(State, StepsLog)> {
    let state = match &session.start {
        Start::Fresh { command } => State::new(command.clone(), &opts.bag),
        Start::Resume(state) => {
            state.check_bag(&opts.bag)?;
            State::clone(state)
        }
    };
    // The new state first: a kill before steps.jsonl is emptied leaves nothing to mistake.
    state.write(&opts.out)?;
    let steps = match session.start {
        Start::Fresh { .. } => StepsLog::create(&opts.out)?,
        Start::Resume(_) => StepsLog::reopen(&opts.out)?,
    };
    let unfinished = report_of(
        opts,
        preprocessing,
        None,
        0,
        RunLog::default(),
        &[],
        Some(&ReplayFault::Unfinished),
    );
    report::write(&opts.out, &unfinished)?;
    Ok((state, steps))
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

/// Every run's steps, the first run's counts, the fault that stopped the figures, and which
/// runs this process computed (the others were read back: no timings).
#[derive(Default)]
struct Replayed {
    runs: Vec<RunResult>,
    log: RunLog,
    fault: Option<ReplayFault>,
    computed: Vec<bool>,
}

/// Run `index` as it ended before a resume, read back from steps.jsonl; `None` when it
/// did not end or steps.jsonl does not hold it whole.
fn read_back(
    state: &State,
    steps: &mut StepsLog,
    index: usize,
    spec: &RunSpec,
) -> Result<Option<(RunResult, RunLog, Option<ReplayFault>)>> {
    let name = spec.name();
    let Some(ended) = state.ended_run(index, &name) else {
        return Ok(None);
    };
    let Some(read) = steps.read_back(&name, ended.steps)? else {
        return Ok(None);
    };
    tracing::info!(run = %name, steps = read.len(), "read back from steps.jsonl");
    let run = RunResult {
        spec: *spec,
        steps: read,
        wall_s: 0.0,
        inference_s: 0.0,
    };
    let fault = ended.fault.clone().map(ReplayFault::Recorded);
    Ok(Some((run, ended.log.clone(), fault)))
}

/// Notes in the state that run `index` ended, for a resume to read it back.
fn record_ended(
    state: &mut State,
    out: &Path,
    index: usize,
    (run, log, fault): (&RunResult, &RunLog, Option<&ReplayFault>),
) -> Result<()> {
    let ended = EndedRun {
        name: run.spec.name(),
        steps: run.steps.len(),
        log: log.clone(),
        fault: fault.map(ReplayFault::info),
    };
    // In place when the run had ended before but could not be read back.
    match state.runs.get_mut(index) {
        Some(slot) => *slot = ended,
        None => state.runs.push(ended),
    }
    state.write(out)
}

/// Every run over the bag. The first run's fault stops the replay's figures there; the
/// runs after it stop at the same frame, so all cover the same frames. A stop asked for
/// ends the replay after the step under way.
fn run_all(
    engine: &mut Engine,
    inputs: &Inputs,
    frames_in_bag: u64,
    (state, steps): (&mut State, &mut StepsLog),
    mut overlays: Option<&mut Overlays>,
) -> Result<Replayed> {
    let specs = inputs.opts.runs();
    let depth = engine.model().config.text_config.num_hidden_layers;
    // Every run's settings are checked before the first one spends time on the bag.
    for spec in &specs {
        inputs
            .opts
            .cache_config(spec)
            .validate(depth)
            .with_context(|| format!("run {}", spec.name()))?;
    }
    let mut done = Replayed::default();
    let (mut first, mut stopped) = (None, None);
    for (index, spec) in specs.into_iter().enumerate() {
        if inputs.session.stopping() {
            let run = spec.name();
            stopped = Some(ReplayFault::Interrupted { run, steps: 0 });
            break;
        }
        let (run, log, fault, computed) = match read_back(state, steps, index, &spec)? {
            Some((run, log, fault)) => {
                inputs.progress.inc(frames_in_bag);
                if overlays.is_some() {
                    tracing::warn!(run = %spec.name(), "read back: no overlays (no frames)");
                }
                (run, log, fault, false)
            }
            None => {
                let drawn = overlays.as_deref_mut().map(|o| (o, done.runs.first()));
                let (run, log, fault) = run_one(engine, inputs, spec, steps, drawn)?;
                (run, log, fault, true)
            }
        };
        let interrupted = fault.as_ref().is_some_and(ReplayFault::interrupted);
        if computed && !interrupted {
            record_ended(state, &inputs.opts.out, index, (&run, &log, fault.as_ref()))?;
        }
        let (fault, stop) = if interrupted {
            (None, fault)
        } else {
            (fault, None)
        };
        first.get_or_insert((log, fault));
        done.runs.push(run);
        done.computed.push(computed);
        if stop.is_some() {
            stopped = stop;
            break;
        }
    }
    let (log, fault) = first.unwrap_or_default();
    (done.log, done.fault) = (log, stopped.or(fault));
    Ok(done)
}

/// Replays the bag with every configuration and writes the outputs into `opts.out`.
/// Faults do not make this fail: they come back in `Outcome::fault`, with the report
/// covering what came before them. Errors are for what replay itself could not do.
pub fn replay(engine: &mut Engine, opts: &ReplayOptions) -> Result<Outcome> {
    replay_with(engine, opts, &Session::default())
}

/// [`replay`], started fresh with the command to record for a resume, or resumed from the
/// state a replay left; the session's stop flag ends it after the step under way
/// (`Outcome::fault`: [`ReplayFault::Interrupted`]).
pub fn replay_with(
    engine: &mut Engine,
    opts: &ReplayOptions,
    session: &Session,
) -> Result<Outcome> {
    let started = Instant::now();
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let bag_dir = opts.out.join("bag");
    out_bag::clear(&bag_dir)?;
    let (mut state, mut steps) = begin(opts, engine.preprocessing(), session)?;
    let bag = match Bag::open(&opts.bag) {
        Ok(bag) => bag,
        Err(fault) => return failed(opts, engine.preprocessing(), fault, &mut state),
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
        Err(fault) => {
            let fault = scan_fault.unwrap_or(fault);
            return failed(opts, engine.preprocessing(), fault, &mut state);
        }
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
    let progress = progress_bar(frames_in_bag * opts.runs().len() as u64)?;
    let inputs = Inputs {
        bag: &bag,
        topics: &topics,
        opts,
        progress: &progress,
        session,
    };
    let mut overlays = match opts.overlays {
        Some(o) => Some(Overlays::new(o, &bag_dir, engine.model().patch_size())?),
        None => None,
    };
    let logs = (&mut state, &mut steps);
    let done = run_all(engine, &inputs, frames_in_bag, logs, overlays.as_mut())?;
    progress.finish_and_clear();
    let write_start = Instant::now();
    let report = report_of(
        opts,
        engine.preprocessing(),
        Some(&topics),
        frames_in_bag,
        done.log,
        &done.runs,
        done.fault.as_ref(),
    );
    let (mut files, overlay_timing) =
        outputs::write(opts, &bag_dir, &report, &done.runs, overlays)?;
    let computed: Vec<&RunResult> = done
        .runs
        .iter()
        .zip(&done.computed)
        .filter_map(|(run, &computed)| computed.then_some(run))
        .collect();
    let mut timing = report::timing(
        &computed,
        scan_s,
        write_start.elapsed().as_secs_f64(),
        started.elapsed().as_secs_f64(),
    );
    timing.overlays = overlay_timing;
    files.push(outputs::write_timing(&opts.out, &timing)?);
    if !done.fault.as_ref().is_some_and(ReplayFault::interrupted) {
        state.ended = Some(report.status.to_string());
        state.write(&opts.out)?;
    }
    Ok(Outcome {
        report,
        timing: Some(timing),
        fault: done.fault,
        files,
        runs: done.runs,
    })
}
