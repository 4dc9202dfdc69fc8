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
//! an image that does not decode, e.g. an unknown compression) stops the replay at the
//! fault; everything is still written for the frames before it, marked "partial".

pub mod bag;
pub mod out_bag;
pub mod plots;
pub mod report;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use self::bag::{choose_topics, for_each_event, Bag, BagError, Event, OftTopics, Topics};
use self::report::{EpisodeInfo, FaultInfo, Report, RunResult, RunSpec, StepRecord, Timing};
use crate::policy::engine::Observation;
use crate::policy::{CacheConfig, CacheMode, Engine};

/// What to replay and how.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub bag: PathBuf,
    pub out: PathBuf,
    /// Modes besides full, which always runs: it is the reference.
    pub modes: Vec<CacheMode>,
    /// θ_m values; each gives one gated run.
    pub thresholds: Vec<f32>,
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
}

impl ReplayOptions {
    /// full first (the reference), then vla_cache, then gated at each θ_m, in the order given.
    pub fn runs(&self) -> Vec<RunSpec> {
        let mut runs = vec![RunSpec {
            mode: CacheMode::Full,
            margin_threshold: None,
        }];
        if self.modes.contains(&CacheMode::VlaCache) {
            runs.push(RunSpec {
                mode: CacheMode::VlaCache,
                margin_threshold: None,
            });
        }
        if self.modes.contains(&CacheMode::Gated) {
            runs.extend(self.thresholds.iter().map(|&t| RunSpec {
                mode: CacheMode::Gated,
                margin_threshold: Some(t),
            }));
        }
        runs
    }
}

/// What a replay produced.
#[derive(Debug)]
pub struct Outcome {
    pub report: Report,
    pub timing: Option<Timing>,
    /// The fault that stopped the replay early, if any; the report still covers what came
    /// before it.
    pub fault: Option<BagError>,
    pub files: Vec<PathBuf>,
}

/// Counts and episodes of a run, the same for every run over the same frames.
#[derive(Default)]
struct RunLog {
    episodes: Vec<EpisodeInfo>,
    frames_without_instruction: u64,
    frames_incomplete: u64,
    empty_instructions_refused: u64,
}

/// OpenVLA-OFT's inputs beside the camera: the latest of each in bag order.
#[derive(Default)]
struct Companions {
    wrist: Option<bag::Frame>,
    proprio: Option<crate::msgs::JointState>,
}

impl Companions {
    /// The wrist image and proprio that go with a camera frame, or why there are none.
    fn for_frame(
        &self,
        engine: &Engine,
        frame: &bag::Frame,
        max_sync_skew: f64,
    ) -> Result<(Option<&image::RgbImage>, Option<&[f64]>), String> {
        let in_sync = |what: &str, stamp: &crate::msgs::Time| {
            let skew = (stamp.as_nanos() - frame.header.stamp.as_nanos()).abs() as f64 * 1e-9;
            if max_sync_skew > 0.0 && skew > max_sync_skew {
                return Err(format!("{what} stamped {skew:.3} s from the frame"));
            }
            Ok(())
        };
        let wrist = if engine.images_per_observation() > 1 {
            let w = self.wrist.as_ref().ok_or("no wrist image yet")?;
            in_sync("wrist image", &w.header.stamp)?;
            Some(&w.image)
        } else {
            None
        };
        let proprio = if engine.needs_proprio() {
            let p = self.proprio.as_ref().ok_or("no proprio yet")?;
            in_sync("proprio", &p.header.stamp)?;
            Some(p.position.as_slice())
        } else {
            None
        };
        Ok((wrist, proprio))
    }
}

fn run_one(
    engine: &mut Engine,
    bag: &Bag,
    topics: &Topics,
    opts: &ReplayOptions,
    spec: RunSpec,
    progress: &ProgressBar,
) -> Result<(RunResult, RunLog, Option<BagError>)> {
    let mut cache = opts.cache.clone();
    cache.mode = spec.mode;
    if let Some(t) = spec.margin_threshold {
        cache.margin_threshold = t;
    }
    engine.set_cache_config(cache)?;
    engine.reset();
    let name = spec.name();
    progress.set_message(name.clone());
    let mut result = RunResult {
        spec,
        steps: Vec::new(),
        latencies: Vec::new(),
        wall_s: 0.0,
        inference_s: 0.0,
    };
    let mut log = RunLog::default();
    let mut instruction = opts.instruction.clone();
    let mut companions = Companions::default();
    let mut engine_error = None;
    let start = Instant::now();
    let streamed = for_each_event(bag, topics, opts.max_image_pixels, |event| {
        let frame = match event {
            Event::Instruction(text) if text.trim().is_empty() => {
                log.empty_instructions_refused += 1;
                return Ok(true);
            }
            Event::Instruction(text) => {
                instruction = Some(text);
                return Ok(true);
            }
            Event::Wrist(wrist) => {
                companions.wrist = Some(wrist);
                return Ok(true);
            }
            Event::Proprio(state) => {
                companions.proprio = Some(state);
                return Ok(true);
            }
            Event::Frame(frame) => frame,
        };
        progress.inc(1);
        let Some(text) = instruction.as_deref() else {
            log.frames_without_instruction += 1;
            return Ok(true);
        };
        let (wrist, proprio) = match companions.for_frame(engine, &frame, opts.max_sync_skew) {
            Ok(inputs) => inputs,
            Err(why) => {
                tracing::debug!(run = %name, frame = frame.index, "left out: {why}");
                log.frames_incomplete += 1;
                return Ok(true);
            }
        };
        let mut images = vec![frame.image];
        images.extend(wrist.cloned());
        let observation = Observation {
            images: &images,
            proprio,
        };
        let t = Instant::now();
        let step = match engine.step_observation(&observation, text) {
            Ok(step) => step,
            Err(e) => {
                engine_error =
                    Some(e.context(format!("run {name}: frame {} of the bag", frame.index)));
                return Ok(false);
            }
        };
        result.inference_s += t.elapsed().as_secs_f64();
        if step.step == 0 {
            log.episodes.push(EpisodeInfo {
                index: log.episodes.len() as u64,
                instruction: text.to_string(),
                first_frame: frame.index,
                steps: 0,
            });
        }
        let Some(episode) = log.episodes.last_mut() else {
            engine_error = Some(anyhow!(
                "run {name}: frame {} continues an episode that never started",
                frame.index
            ));
            return Ok(false);
        };
        episode.steps += 1;
        tracing::debug!(run = %name, frame = frame.index, episode = episode.index, step = step.step, margin = step.margin, gate_fired = step.gate_fired, "step");
        result.steps.push(StepRecord {
            run: name.clone(),
            frame: frame.index,
            log_time: frame.log_time,
            stamp: frame.header.stamp,
            frame_id: frame.header.frame_id,
            episode: episode.index,
            step: step.step,
            token_ids: step.token_ids,
            action: step.action,
            margin: step.margin,
            gate_fired: step.gate_fired,
            cache_state: step.cache_state,
            static_patches: step.static_patches,
            task_relevant_patches: step.task_relevant_patches,
            reused_patches: step.reused_patches,
            layer_reuse: step.layer_reuse,
            tflops: step.tflops,
            tflops_full: step.tflops_full,
            tflops_complete: step.tflops_complete,
            tflops_complete_full: step.tflops_complete_full,
        });
        result.latencies.push(step.latency_ms);
        Ok(true)
    });
    result.wall_s = start.elapsed().as_secs_f64();
    if let Some(e) = engine_error {
        return Err(e);
    }
    let fault = streamed.err();
    if let Some(f) = &fault {
        tracing::warn!(run = %name, steps = result.steps.len(), "stopped at a fault: {f}");
    }
    Ok((result, log, fault))
}

fn fault_info(f: &BagError) -> FaultInfo {
    FaultInfo {
        kind: f.kind().to_string(),
        message: f.to_string(),
    }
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

fn failed_report(
    opts: &ReplayOptions,
    fault: &BagError,
    topics: Option<&Topics>,
    frames_in_bag: u64,
) -> Report {
    Report {
        bag: opts.bag.display().to_string(),
        status: "failed",
        fault: Some(fault_info(fault)),
        image_topic: topics.map(|t| t.image.clone()),
        image_type: topics.map(|t| t.image_type.clone()),
        instruction_topic: topics.and_then(|t| t.instruction.clone()),
        frames_in_bag,
        frames_replayed: 0,
        frames_without_instruction: 0,
        frames_incomplete: 0,
        wrist_topic: topics.and_then(|t| t.wrist.as_ref().map(|(w, _)| w.clone())),
        proprio_topic: topics.and_then(|t| t.proprio.clone()),
        empty_instructions_refused: 0,
        episodes: Vec::new(),
        runs: Vec::new(),
    }
}

/// Replays the bag with every configuration and writes the outputs into `opts.out`.
/// Bag faults do not make this fail: they come back in `Outcome::fault`, with the report
/// covering what came before them. Errors are for what replay itself could not do.
pub fn replay(engine: &mut Engine, opts: &ReplayOptions) -> Result<Outcome> {
    let started = Instant::now();
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let bag_dir = opts.out.join("bag");
    clear_output_bag(&bag_dir)?;
    let finish_failed =
        |fault: BagError, topics: Option<&Topics>, frames: u64| -> Result<Outcome> {
            tracing::error!("{fault}");
            let report = failed_report(opts, &fault, topics, frames);
            report::write(&opts.out, &report, &[])?;
            Ok(Outcome {
                report,
                timing: None,
                fault: Some(fault),
                files: vec![opts.out.join("report.json"), opts.out.join("report.md")],
            })
        };
    let bag = match Bag::open(&opts.bag) {
        Ok(bag) => bag,
        Err(fault) => return finish_failed(fault, None, 0),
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
        Err(fault) => return finish_failed(scan_fault.unwrap_or(fault), None, 0),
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
    let specs = opts.runs();
    let progress = ProgressBar::with_draw_target(
        Some(frames_in_bag * specs.len() as u64),
        ProgressDrawTarget::stderr(),
    );
    progress.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg:>14} [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}",
        )
        .context("progress bar template")?
        .progress_chars("=> "),
    );
    let mut runs = Vec::new();
    let mut log = RunLog::default();
    let mut fault = None;
    for spec in specs {
        let (run, run_log, run_fault) = run_one(engine, &bag, &topics, opts, spec, &progress)?;
        if runs.is_empty() {
            log = run_log;
            fault = run_fault;
        }
        runs.push(run);
    }
    progress.finish_and_clear();
    let write_start = Instant::now();
    let reference = &runs[0];
    let summaries: Vec<_> = runs
        .iter()
        .map(|r| report::summarize(r, reference))
        .collect();
    let frames_replayed = reference.steps.len() as u64;
    let report = Report {
        bag: opts.bag.display().to_string(),
        status: match (&fault, frames_replayed) {
            (None, _) => "complete",
            (Some(_), 0) => "failed",
            (Some(_), _) => "partial",
        },
        fault: fault.as_ref().map(fault_info),
        image_topic: Some(topics.image.clone()),
        image_type: Some(topics.image_type.clone()),
        instruction_topic: topics.instruction.clone(),
        frames_in_bag,
        frames_replayed,
        frames_without_instruction: log.frames_without_instruction,
        frames_incomplete: log.frames_incomplete,
        wrist_topic: topics.wrist.as_ref().map(|(t, _)| t.clone()),
        proprio_topic: topics.proprio.clone(),
        empty_instructions_refused: log.empty_instructions_refused,
        episodes: log.episodes,
        runs: summaries,
    };
    report::write(&opts.out, &report, &runs)?;
    let mut files: Vec<PathBuf> = ["report.json", "report.md", "steps.jsonl"]
        .iter()
        .map(|f| opts.out.join(f))
        .collect();
    if frames_replayed > 0 {
        files.extend(plots::write(
            &opts.out,
            &report.episodes,
            &runs,
            &report.runs,
            opts.trace_threshold,
        )?);
    }
    files.push(out_bag::write(&bag_dir, &runs)?);
    let writing_s = write_start.elapsed().as_secs_f64();
    let total_s = started.elapsed().as_secs_f64();
    let frames: usize = runs.iter().map(|r| r.steps.len()).sum();
    let inference_s: f64 = runs.iter().map(|r| r.inference_s).sum();
    let timing = Timing {
        total_s,
        scan_s,
        writing_s,
        frames_replayed: frames,
        frames_per_s: if total_s > 0.0 {
            frames as f64 / total_s
        } else {
            0.0
        },
        inference_s,
        share_outside_inference: if total_s > 0.0 {
            1.0 - inference_s / total_s
        } else {
            0.0
        },
        runs: runs.iter().map(report::run_timing).collect(),
    };
    let path = opts.out.join("timing.json");
    std::fs::write(&path, serde_json::to_string_pretty(&timing)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    files.push(path);
    Ok(Outcome {
        report,
        timing: Some(timing),
        fault,
        files,
    })
}
