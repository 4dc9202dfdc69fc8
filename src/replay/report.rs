//! The figures of a replay: per run (mode and θ_m) agreement with full inference, compute,
//! gating and margins; written as report.json, report.md and steps.jsonl (each step's line
//! as it ends: `steps_log`), all free of wall-clock times so that the same bag gives
//! byte-identical files. Latencies go to timing.json.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

mod markdown;
pub use crate::policy::RunSpec;
use crate::policy::{CacheMode, CacheState, GatedRun, Latency};
use crate::preprocess::ImagePipeline;
use crate::runtime::StepRecord;
pub use markdown::markdown;

/// One step of a run: the runtime's step record (without its latency, which goes to
/// timing.json) and where its frame sits in the bag. A resumed replay reads it back from
/// steps.jsonl.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ReplayStep {
    pub run: String,
    /// Index of the frame among the image topic's messages.
    pub frame: u64,
    pub log_time: u64,
    #[serde(flatten)]
    pub record: StepRecord,
}

/// A run's steps (their reports carry the measured latencies, which no file of
/// reproducible content shows).
#[derive(Debug, Clone)]
pub struct RunResult {
    pub spec: RunSpec,
    pub steps: Vec<ReplayStep>,
    pub wall_s: f64,
    pub inference_s: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeInfo {
    pub index: u64,
    pub instruction: String,
    pub first_frame: u64,
    pub steps: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FaultInfo {
    pub kind: String,
    pub message: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Compute {
    pub mean: f64,
    pub full_mean: f64,
    pub ratio_to_full: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MarginStats {
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub p10: f64,
    pub median: f64,
    pub max: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub name: String,
    pub mode: CacheMode,
    /// The fixed θ_m of a gated run.
    pub margin_threshold: Option<f32>,
    /// The gate of a gated run: previous, verify or quantile.
    pub gate: Option<GatedRun>,
    pub steps: usize,
    pub episodes: usize,
    /// Share of steps where the gate dropped the cache.
    pub gate_rate: f64,
    pub gate_events: usize,
    /// Share of steps that consulted the previous step's K/V.
    pub reuse_rate: f64,
    /// Verify mode: steps whose cached pass was recomputed in full.
    pub recomputed: usize,
    /// The mean θ_m in force (the quantile's moves).
    pub mean_margin_threshold: f64,
    /// Steps whose action the guard refused (non-finite, stale, wrong shape).
    pub refused: usize,
    /// Action values the guard's limits clipped.
    pub clipped: usize,
    pub mean_reused_patches: f64,
    /// Over the run's steps: patches reused i + 1 steps in a row at bin i (the last bin:
    /// 8 or more), as CacheDiagnostics carries it per step; empty when nothing was reused.
    pub reused_age_histogram: Vec<u64>,
    /// VLA-Cache convention (LLM prefill).
    pub tflops: Compute,
    /// Everything a step runs (vision, projector, prefill, decode).
    pub tflops_complete: Compute,
    /// Share of steps whose action tokens all equal full inference's on the same frame.
    pub token_agreement: f64,
    pub steps_agreeing: usize,
    /// Mean |action - full's action| per dimension (x, y, z, roll, pitch, yaw, gripper).
    pub action_mad: Vec<f64>,
    pub margin: MarginStats,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub bag: String,
    /// "complete", "partial" (a fault stopped the replay; figures cover what came before)
    /// or "failed" (nothing could be replayed).
    pub status: &'static str,
    pub fault: Option<FaultInfo>,
    pub image_topic: Option<String>,
    pub image_type: Option<String>,
    pub instruction_topic: Option<String>,
    /// OpenVLA-OFT checkpoints: the wrist camera and proprio topics read.
    pub wrist_topic: Option<String>,
    pub proprio_topic: Option<String>,
    pub frames_in_bag: u64,
    pub frames_replayed: u64,
    pub frames_without_instruction: u64,
    /// Frames left out: no wrist image or proprio yet, or one stamped out of sync.
    pub frames_incomplete: u64,
    /// Frames older than `stale_image_timeout` when they came (the node steps none of them).
    #[serde(skip_serializing_if = "is_zero")]
    pub frames_stale: u64,
    pub empty_instructions_refused: u64,
    /// How the frames were prepared (the node's image_pipeline and center_crop).
    pub image_pipeline: ImagePipeline,
    pub center_crop: bool,
    pub episodes: Vec<EpisodeInfo>,
    pub runs: Vec<RunSummary>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

/// Nearest-rank quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

fn margin_stats(steps: &[ReplayStep]) -> MarginStats {
    let mut xs: Vec<f64> = steps
        .iter()
        .map(|s| s.record.report.margin as f64)
        .collect();
    xs.sort_by(f64::total_cmp);
    let m = mean(xs.iter().copied());
    MarginStats {
        mean: m,
        std: mean(xs.iter().map(|x| (x - m) * (x - m))).sqrt(),
        min: xs.first().copied().unwrap_or(0.0),
        p10: quantile(&xs, 0.1),
        median: quantile(&xs, 0.5),
        max: xs.last().copied().unwrap_or(0.0),
    }
}

fn compute(this: impl Iterator<Item = f64>, full: impl Iterator<Item = f64>) -> Compute {
    let (m, f) = (mean(this), mean(full));
    Compute {
        mean: m,
        full_mean: f,
        ratio_to_full: if f > 0.0 { m / f } else { 0.0 },
    }
}

/// Summarizes `run` against the full run (`reference`) on the same frames.
pub fn summarize(run: &RunResult, reference: &RunResult) -> RunSummary {
    let steps: Vec<&StepRecord> = run.steps.iter().map(|s| &s.record).collect();
    let n = steps.len();
    let share = |k: usize| if n == 0 { 0.0 } else { k as f64 / n as f64 };
    let pairs = || {
        run.steps
            .iter()
            .zip(&reference.steps)
            .filter(|(a, b)| a.frame == b.frame)
            .map(|(a, b)| (&a.record, &b.record))
    };
    let agreeing = pairs()
        .filter(|(a, b)| a.report.token_ids == b.report.token_ids)
        .count();
    // What would have been published: steps the guard refused on either side do not count.
    let published = || pairs().filter_map(|(a, b)| a.action().zip(b.action()));
    let dims = steps
        .iter()
        .find_map(|s| s.action())
        .map_or(0, <[f64]>::len);
    let action_mad = (0..dims)
        .map(|d| mean(published().map(|(a, b)| (a[d] - b[d]).abs())))
        .collect();
    let count = |f: fn(&StepRecord) -> bool| steps.iter().filter(|s| f(s)).count();
    let gate_events = count(|s| s.report.gate_fired);
    let reused = count(|s| s.report.cache_state == CacheState::Reused);
    let stat = |f: fn(&StepRecord) -> f64| steps.iter().map(move |s| f(s));
    RunSummary {
        name: run.spec.name(),
        mode: run.spec.mode,
        margin_threshold: run.spec.margin_threshold(),
        gate: run.spec.gated,
        recomputed: count(|s| s.report.recomputed),
        mean_margin_threshold: mean(stat(|s| f64::from(s.report.margin_threshold))),
        steps: n,
        episodes: count(|s| s.report.step == 0),
        gate_rate: share(gate_events),
        gate_events,
        reuse_rate: share(reused),
        refused: count(|s| s.refusal.is_some()),
        clipped: steps.iter().map(|s| s.clipped).sum(),
        mean_reused_patches: mean(stat(|s| s.report.reused_patches as f64)),
        reused_age_histogram: summed_histogram(
            steps.iter().map(|s| &s.report.reused_age_histogram),
        ),
        tflops: compute(stat(|s| s.report.tflops), stat(|s| s.report.tflops_full)),
        tflops_complete: compute(
            stat(|s| s.report.tflops_complete),
            stat(|s| s.report.tflops_complete_full),
        ),
        token_agreement: share(agreeing),
        steps_agreeing: agreeing,
        action_mad,
        margin: margin_stats(&run.steps),
    }
}

/// Per-step histograms added bin by bin.
fn summed_histogram<'a>(steps: impl Iterator<Item = &'a Vec<u32>>) -> Vec<u64> {
    let mut sum: Vec<u64> = Vec::new();
    for h in steps {
        sum.resize(sum.len().max(h.len()), 0);
        for (s, &n) in sum.iter_mut().zip(h) {
            *s += u64::from(n);
        }
    }
    sum
}

/// Writes report.json and report.md (steps.jsonl is written as the steps end).
pub fn write(out: &Path, report: &Report) -> Result<()> {
    let json = serde_json::to_string_pretty(report)? + "\n";
    let path = out.join("report.json");
    std::fs::write(&path, json).with_context(|| format!("cannot write {}", path.display()))?;
    let path = out.join("report.md");
    std::fs::write(&path, markdown(report))
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

#[derive(Debug, Clone, Serialize)]
pub struct StageLatency {
    pub mean: f64,
    pub p50: f64,
    pub p95: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunTiming {
    pub name: String,
    pub frames: usize,
    pub wall_s: f64,
    pub inference_s: f64,
    /// Bag reading and CDR/image decoding.
    pub read_decode_s: f64,
    pub frames_per_s: f64,
    pub latency_ms_total: StageLatency,
    pub latency_ms_mean: Latency,
}

/// timing.json: what varies from run to run.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    pub total_s: f64,
    pub scan_s: f64,
    pub writing_s: f64,
    pub frames_replayed: usize,
    pub frames_per_s: f64,
    pub inference_s: f64,
    /// Bag reading, decoding and writing the outputs, as a share of the total.
    pub share_outside_inference: f64,
    pub runs: Vec<RunTiming>,
    /// `--overlays`: the overlay renderer's cost.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub overlays: Option<OverlayTiming>,
}

/// timing.json's overlay figures: how many were drawn, and the renderer's mean time (the
/// bag's writing apart).
#[derive(Debug, Clone, Serialize)]
pub struct OverlayTiming {
    pub overlays: usize,
    pub render_ms_mean: f64,
}

/// timing.json's figures for the runs one replay computed (a resumed one: not those it
/// read back, whose latencies are not kept).
pub fn timing(runs: &[&RunResult], scan_s: f64, writing_s: f64, total_s: f64) -> Timing {
    let frames: usize = runs.iter().map(|r| r.steps.len()).sum();
    let inference_s: f64 = runs.iter().map(|r| r.inference_s).sum();
    let per_s = |x: f64| if total_s > 0.0 { x / total_s } else { 0.0 };
    Timing {
        total_s,
        scan_s,
        writing_s,
        frames_replayed: frames,
        frames_per_s: per_s(frames as f64),
        inference_s,
        share_outside_inference: if total_s > 0.0 {
            1.0 - inference_s / total_s
        } else {
            0.0
        },
        runs: runs.iter().map(|r| run_timing(r)).collect(),
        overlays: None,
    }
}

fn run_timing(run: &RunResult) -> RunTiming {
    let l: Vec<&Latency> = run
        .steps
        .iter()
        .map(|s| &s.record.report.latency_ms)
        .collect();
    let mut totals: Vec<f64> = l.iter().map(|x| x.total).collect();
    totals.sort_by(f64::total_cmp);
    let stage = |f: fn(&Latency) -> f64| mean(l.iter().map(|x| f(x)));
    RunTiming {
        name: run.spec.name(),
        frames: run.steps.len(),
        wall_s: run.wall_s,
        inference_s: run.inference_s,
        read_decode_s: (run.wall_s - run.inference_s).max(0.0),
        frames_per_s: if run.wall_s > 0.0 {
            run.steps.len() as f64 / run.wall_s
        } else {
            0.0
        },
        latency_ms_total: StageLatency {
            mean: mean(totals.iter().copied()),
            p50: quantile(&totals, 0.5),
            p95: quantile(&totals, 0.95),
        },
        latency_ms_mean: Latency {
            queue: stage(|x| x.queue),
            preprocess: stage(|x| x.preprocess),
            vision: stage(|x| x.vision),
            selection: stage(|x| x.selection),
            prefill: stage(|x| x.prefill),
            decode: stage(|x| x.decode),
            total: stage(|x| x.total),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::StepReport;
    use crate::runtime::{FrameStamp, GuardedChunk};

    fn step(
        frame: u64,
        step: u64,
        tokens: [u32; 2],
        action: [f64; 2],
        margin: f32,
        state: CacheState,
    ) -> ReplayStep {
        let reused = state == CacheState::Reused;
        let report = StepReport {
            step,
            token_ids: tokens.to_vec(),
            action: action.to_vec(),
            action_chunk: vec![action.to_vec()],
            margin,
            gate_fired: state == CacheState::Invalidated,
            cache_state: state,
            reused_patches: if reused { 10 } else { 0 },
            tflops: if reused { 1.0 } else { 2.0 },
            tflops_full: 2.0,
            tflops_complete: 3.0,
            tflops_complete_full: 3.0,
            ..StepReport::default()
        };
        let published = Ok(GuardedChunk {
            rows: report.action_chunk.clone(),
            clipped: 0,
        });
        ReplayStep {
            run: String::new(),
            frame,
            log_time: frame,
            record: StepRecord::new(FrameStamp::default(), report, published),
        }
    }

    fn run(mode: CacheMode, steps: Vec<ReplayStep>) -> RunResult {
        RunResult {
            spec: RunSpec {
                mode,
                gated: (mode == CacheMode::Gated).then_some(GatedRun::Previous {
                    margin_threshold: 0.5,
                }),
            },
            steps,
            wall_s: 0.0,
            inference_s: 0.0,
        }
    }

    #[test]
    fn agreement_compute_and_margins() {
        use CacheState::*;
        let full = run(
            CacheMode::Full,
            vec![
                step(0, 0, [1, 2], [0.0, 0.0], 0.2, Disabled),
                step(1, 1, [1, 2], [0.0, 1.0], 0.4, Disabled),
                step(2, 2, [1, 2], [0.0, 1.0], 0.6, Disabled),
                step(3, 0, [1, 2], [0.0, 1.0], 0.8, Disabled),
            ],
        );
        let gated = run(
            CacheMode::Gated,
            vec![
                step(0, 0, [1, 2], [0.0, 0.0], 0.2, Cold),
                step(1, 1, [1, 3], [0.5, 1.0], 0.4, Invalidated),
                step(2, 2, [1, 2], [0.0, 1.0], 0.6, Reused),
                step(3, 0, [9, 2], [1.5, 1.0], 0.8, Cold),
            ],
        );
        let s = summarize(&gated, &full);
        assert_eq!((s.name.as_str(), s.steps, s.episodes), ("gated_0_5", 4, 2));
        assert_eq!((s.steps_agreeing, s.token_agreement), (2, 0.5));
        assert_eq!(s.action_mad, vec![0.5, 0.0]);
        assert_eq!((s.gate_events, s.gate_rate, s.reuse_rate), (1, 0.25, 0.25));
        assert_eq!(s.tflops.ratio_to_full, 7.0 / 8.0);
        assert_eq!(s.tflops_complete.ratio_to_full, 1.0);
        assert!((s.margin.mean - 0.5).abs() < 1e-6);
        assert_eq!((s.margin.min, s.margin.max), (0.2f32 as f64, 0.8f32 as f64));
        let own = summarize(&full, &full);
        assert_eq!((own.token_agreement, own.gate_rate), (1.0, 0.0));
        let partial = Report {
            bag: "b".into(),
            status: "partial",
            fault: Some(FaultInfo {
                kind: "corrupt_or_truncated".into(),
                message: "cut".into(),
            }),
            image_topic: None,
            image_type: None,
            instruction_topic: None,
            frames_in_bag: 4,
            frames_replayed: 4,
            frames_without_instruction: 0,
            frames_incomplete: 0,
            frames_stale: 0,
            wrist_topic: None,
            proprio_topic: None,
            empty_instructions_refused: 0,
            image_pipeline: ImagePipeline::TfEval,
            center_crop: true,
            episodes: vec![],
            runs: vec![own, s],
        };
        let text = markdown(&partial);
        assert!(text.contains("**Status: PARTIAL.**"));
        assert!(text.contains("frames prepared by `tf_eval`, center crop on"));
        let complete = Report {
            status: "complete",
            fault: None,
            center_crop: false,
            ..partial
        };
        assert!(markdown(&complete).contains("**Status: complete.**"));
        assert!(markdown(&complete).contains("center crop off"));
    }
}
