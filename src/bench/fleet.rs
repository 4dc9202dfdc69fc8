//! `gvla bench --robots N,..`: one model serving N robots, each on its own synthetic episode
//! with its own engine (episode, K/V store, gate), every control step one batched forward.
//! The fleet sizes take turns step by step, so that they share the machine's load.

use anyhow::{Context, Result};
use serde::Serialize;

use super::{median, BenchEpisode, BenchOptions};
use crate::model::Checkpoint;
use crate::policy::engine::{step_batch, Observation, StepRequest};
use crate::policy::{CacheMode, Engine, EngineConfig, StepReport};

/// One fleet size's figures over the timed steps.
#[derive(Debug, Serialize)]
pub struct FleetRow {
    pub robots: usize,
    pub steps: usize,
    /// Wall time of one batched control step: every robot's frame in, every action out.
    pub median_batch_ms: f64,
    /// Robot steps per second, all robots together.
    pub steps_per_s: f64,
    /// Each robot's latency, its frame to its action (all frames arrive at the step's
    /// start, so this is the batch's wall time as each robot sees it).
    pub p50_robot_ms: f64,
    pub p99_robot_ms: f64,
    /// The batch's stages: towers and projector (all robots' frames), prefill, decoding.
    pub median_vision_ms: f64,
    pub median_prefill_ms: f64,
    pub median_decode_ms: f64,
    /// Tokens the decoding passes produce per second, all robots together (all but each
    /// action's first token, which the prefill gives).
    pub decode_tokens_per_s: f64,
    /// Over one robot's (the first row's), measured in the same run.
    pub throughput_vs_one: f64,
    pub decode_throughput_vs_one: f64,
    /// Share of robot 0's steps whose tokens equal the smallest fleet's robot 0 on the same
    /// frames (the same episode): batching must not change what a robot decides.
    pub robot0_tokens_equal: f64,
    pub robot0_max_margin_diff: f64,
}

#[derive(Debug, Serialize)]
pub struct FleetReport {
    pub checkpoint: String,
    pub device: String,
    pub dtype: String,
    pub threads: usize,
    pub mode: CacheMode,
    pub frames: usize,
    pub rows: Vec<FleetRow>,
}

/// Robot `r`'s episode: its own scene and wrist view, robot 0's those of `gvla bench`.
fn robot_episode(frames: usize, robot: usize) -> BenchEpisode {
    BenchEpisode::with_seeds(frames, 7 + 13 * robot as u64, 11 + 13 * robot as u64)
}

/// One batched step of a fleet at frame `t`.
fn fleet_step(
    engines: &mut [Engine],
    episodes: &[BenchEpisode],
    t: usize,
    instruction: &str,
) -> Result<Vec<StepReport>> {
    let images: Vec<_> = episodes.iter().map(|e| e.images(t)).collect();
    let proprio = super::synthetic_proprio(t);
    let mut batch: Vec<(&mut Engine, StepRequest)> = engines
        .iter_mut()
        .zip(&images)
        .map(|(engine, images)| {
            let observation = Observation {
                images: &images[..engine.images_per_observation()],
                proprio: engine.needs_proprio().then_some(proprio.as_slice()),
            };
            (
                engine,
                StepRequest {
                    observation,
                    instruction,
                },
            )
        })
        .collect();
    step_batch(&mut batch).into_iter().collect()
}

pub fn run(ckpt: &Checkpoint, robots: &[usize], options: &BenchOptions) -> Result<FleetReport> {
    anyhow::ensure!(
        !robots.is_empty() && robots.iter().all(|&n| n > 0),
        "--robots takes fleet sizes of 1 or more"
    );
    let mode = *options.modes.first().context("--modes is empty")?;
    let device = options.device.open()?;
    let first = super::bench_engine(ckpt, &device, &options.load, mode, options)?;
    let config = EngineConfig {
        cache: first.cache_config().clone(),
        preprocessing: first.preprocessing(),
        unnorm_key: options.unnorm_key.clone(),
    };
    let model = first.shared_model();
    let largest = robots.iter().copied().max().unwrap_or(1);
    let episodes: Vec<BenchEpisode> = (0..largest)
        .map(|r| robot_episode(options.frames, r))
        .collect();
    // Every fleet its own engines (episodes, K/V stores) on the one model.
    let mut fleets = robots
        .iter()
        .map(|&n| {
            (0..n)
                .map(|_| Engine::new(model.clone(), ckpt, config.clone()))
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<Vec<_>>>()?;
    drop(first);
    let progress = indicatif::ProgressBar::new((options.frames * robots.len()) as u64);
    let mut steps: Vec<Vec<Vec<StepReport>>> = robots.iter().map(|_| Vec::new()).collect();
    let mut walls: Vec<Vec<f64>> = robots.iter().map(|_| Vec::new()).collect();
    for t in 0..options.frames {
        for (f, engines) in fleets.iter_mut().enumerate() {
            let started = std::time::Instant::now();
            let robots = &episodes[..engines.len()];
            let reports = fleet_step(engines, robots, t, &options.instruction)?;
            walls[f].push(started.elapsed().as_secs_f64() * 1e3);
            steps[f].push(reports);
            progress.inc(1);
        }
    }
    progress.finish_and_clear();
    let action_dim = fleets[0][0].action_dim();
    let mut rows: Vec<FleetRow> = robots
        .iter()
        .zip(&steps)
        .zip(&walls)
        .map(|((&n, steps), walls)| fleet_row(n, steps, walls, action_dim))
        .collect();
    let reference = steps_of_robot0(&steps[0]);
    for (row, steps) in rows.iter_mut().zip(&steps) {
        let (equal, diff) = agreement(&steps_of_robot0(steps), &reference);
        row.robot0_tokens_equal = equal;
        row.robot0_max_margin_diff = diff;
    }
    let (one_steps, one_decode) = (rows[0].steps_per_s, rows[0].decode_tokens_per_s);
    for row in &mut rows {
        row.throughput_vs_one = row.steps_per_s / one_steps;
        row.decode_throughput_vs_one = row.decode_tokens_per_s / one_decode;
    }
    Ok(FleetReport {
        checkpoint: ckpt.dir.display().to_string(),
        device: options.device.to_string(),
        dtype: format!("{:?}", options.load.dtype).to_lowercase(),
        threads: candle_core::utils::get_num_threads(),
        mode,
        frames: options.frames,
        rows,
    })
}

fn steps_of_robot0(steps: &[Vec<StepReport>]) -> Vec<StepReport> {
    steps.iter().map(|batch| batch[0].clone()).collect()
}

/// Share of steps with equal tokens, and the largest margin difference among them.
fn agreement(steps: &[StepReport], reference: &[StepReport]) -> (f64, f64) {
    let mut equal = 0;
    let mut diff = 0f64;
    for (a, b) in steps.iter().zip(reference) {
        if a.token_ids == b.token_ids {
            equal += 1;
            for (x, y) in a.token_margins.iter().zip(&b.token_margins) {
                diff = diff.max(f64::from((x - y).abs()));
            }
        }
    }
    (equal as f64 / steps.len().max(1) as f64, diff)
}

fn fleet_row(
    robots: usize,
    steps: &[Vec<StepReport>],
    walls: &[f64],
    action_dim: usize,
) -> FleetRow {
    let batch_ms = median(walls.to_vec());
    let stage = |f: fn(&StepReport) -> f64| median(steps.iter().map(|b| f(&b[0])).collect());
    let decode_ms = stage(|r| r.latency_ms.decode);
    let mut robot_ms: Vec<f64> = walls
        .iter()
        .flat_map(|&w| std::iter::repeat_n(w, robots))
        .collect();
    robot_ms.sort_by(f64::total_cmp);
    let p99 = robot_ms[((robot_ms.len() as f64 * 0.99).ceil() as usize).saturating_sub(1)];
    FleetRow {
        robots,
        steps: steps.len(),
        median_batch_ms: batch_ms,
        steps_per_s: robots as f64 / (batch_ms / 1e3),
        p50_robot_ms: median(robot_ms.clone()),
        p99_robot_ms: p99,
        median_vision_ms: stage(|r| r.latency_ms.vision),
        median_prefill_ms: stage(|r| r.latency_ms.prefill),
        median_decode_ms: decode_ms,
        decode_tokens_per_s: (robots * action_dim.saturating_sub(1)) as f64 / (decode_ms / 1e3),
        throughput_vs_one: f64::NAN,
        decode_throughput_vs_one: f64::NAN,
        robot0_tokens_equal: f64::NAN,
        robot0_max_margin_diff: f64::NAN,
    }
}

/// One markdown row per fleet size.
pub fn markdown(report: &FleetReport) -> String {
    let mut out = format!(
        "{} robots' steps batched, mode {}, {} frames, {} threads, {} {}\n\n",
        report
            .rows
            .iter()
            .map(|r| r.robots.to_string())
            .collect::<Vec<_>>()
            .join("/"),
        report.mode.as_str(),
        report.frames,
        report.threads,
        report.device,
        report.dtype
    );
    out += "| robots | batch step ms | robot steps/s | vs 1 | robot p50 / p99 ms | vision / prefill / decode ms | decode tok/s | vs 1 | robot 0 tokens equal | max margin diff |\n";
    out += "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
    for r in &report.rows {
        out += &format!(
            "| {} | {:.1} | {:.2} | {:.2}x | {:.1} / {:.1} | {:.1} / {:.1} / {:.1} | {:.1} | {:.2}x | {:.0}% | {:.1e} |\n",
            r.robots,
            r.median_batch_ms,
            r.steps_per_s,
            r.throughput_vs_one,
            r.p50_robot_ms,
            r.p99_robot_ms,
            r.median_vision_ms,
            r.median_prefill_ms,
            r.median_decode_ms,
            r.decode_tokens_per_s,
            r.decode_throughput_vs_one,
            r.robot0_tokens_equal * 100.0,
            r.robot0_max_margin_diff
        );
    }
    out
}
