//! Closed-loop evaluation: per suite, mode (gated once per θ_m) and episode, the policy sees
//! the camera frame, its action steps the scene, until success or the step limit. Every run
//! sees the same seeds.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use super::expert::Expert;
use super::plots;
use super::render::Renderer;
pub use super::results::{EpisodeResult, EvalRun, RunSummary, StepTrace, SuiteScore};
use super::ros::RosPolicy;
use super::scene::Scene;
use super::tasks::{Suite, Task};
use crate::action::{ACTION_DIM, GRIPPER};
use crate::policy::{CacheConfig, CacheMode, Engine, RunSpec, Sweep};
use crate::runtime::{
    Clock, Companions, FrameStamp, GuardConfig, Needs, StepClock, StepController, StepInput,
};

/// What chooses the actions.
pub enum Policy<'a> {
    /// Engines on one checkpoint: each runs its own episodes, in parallel.
    Engine(&'a mut [Engine]),
    /// The scripted expert in the loop: checks the plumbing without a trained model.
    Expert,
    /// A running node, over DDS: one run, in whatever mode the node's parameters set.
    Ros(&'a mut RosPolicy),
}

pub struct EvalOptions {
    pub suites: Vec<Suite>,
    pub episodes: usize,
    /// The runs, each over every suite's episodes.
    pub sweep: Sweep,
    /// Episode `i` of every suite and run uses seed `seed + i`.
    pub seed: u64,
    /// Overrides each suite's step limit.
    pub max_steps: Option<usize>,
    /// The knobs of VLA-Cache; `mode` and `margin_threshold` are set per run.
    pub cache: CacheConfig,
    /// The node's action guard, applied to every step the engine takes.
    pub guard: GuardConfig,
    pub out: PathBuf,
    pub progress: bool,
}

/// The guard's default for the simulator: the action's size and finite values, no limits.
pub fn default_guard() -> GuardConfig {
    GuardConfig {
        action_dim: ACTION_DIM,
        ..GuardConfig::default()
    }
}

pub struct EvalOutcome {
    pub summaries: Vec<RunSummary>,
    pub episodes: Vec<EpisodeResult>,
    pub files: Vec<PathBuf>,
}

fn specs(opts: &EvalOptions, policy: &Policy) -> Vec<EvalRun> {
    match policy {
        Policy::Expert => vec![EvalRun::single("expert")],
        Policy::Ros(_) => vec![EvalRun::single("node over DDS")],
        Policy::Engine(_) => opts.sweep.runs().into_iter().map(EvalRun::of).collect(),
    }
}

/// What a rollout's state shows, for the gating trace.
pub fn state_phase(task: &Task, scene: &Scene) -> &'static str {
    let g = &scene.gripper;
    if !scene.ready() {
        return "waiting";
    }
    if g.holding.is_some() {
        return "holding";
    }
    if g.closed {
        return "closed";
    }
    let b = &scene.blocks[task.current_goal(scene).block];
    if (b.pos[0] - g.pos[0]).hypot(b.pos[1] - g.pos[1]) < 0.04 {
        "near target"
    } else {
        "open"
    }
}

/// One episode's actor: an engine of `Policy::Engine`, or the policy itself.
enum Worker<'b> {
    Engine(&'b mut Engine),
    Ros(&'b mut RosPolicy),
    Expert,
}

/// What the arm does when the guard lets no action out: it stays, the gripper as it is.
fn hold(scene: &Scene) -> Vec<f64> {
    let mut action = vec![0.0; ACTION_DIM];
    action[GRIPPER] = f64::from(u8::from(scene.gripper.closed));
    action
}

fn episode(
    policy: &mut Worker,
    spec: &EvalRun,
    suite: Suite,
    seed: u64,
    opts: &EvalOptions,
) -> Result<EpisodeResult> {
    let max_steps = opts.max_steps;
    // The simulator renders one camera and no proprio.
    let controller = StepController::new(Needs::default(), opts.guard.clone(), 0.0);
    let no_companions = Companions::default();
    let task = suite.task(seed);
    let mut scene = task.scene.clone();
    let mut renderer = Renderer::new(&scene, seed);
    let mut expert = Expert::new(seed);
    match policy {
        Worker::Engine(engine) => engine.reset(),
        Worker::Ros(node) => node.start_episode(&task.instruction)?,
        Worker::Expert => {}
    }
    let mut steps = Vec::new();
    let mut success = false;
    while !success && !task.failed(&scene) && steps.len() < max_steps.unwrap_or(task.max_steps) {
        let frame = renderer.render(&scene);
        let phase = state_phase(&task, &scene).to_string();
        let trace = match policy {
            Worker::Engine(engine) => {
                // Stamped as rendered: its age at the guard is the step's latency.
                let input = StepInput {
                    source: FrameStamp {
                        stamp_ns: Clock::System.now_ns().unwrap_or(0),
                        frame_id: String::new(),
                    },
                    camera: frame,
                    companions: &no_companions,
                    instruction: &task.instruction,
                    ee_position: Some(scene.gripper.pos.map(f64::from)),
                };
                let record = controller.step(engine, input, &StepClock::Live(Clock::System))?;
                match record.action() {
                    Some(action) => scene.step(action),
                    None => scene.step(&hold(&scene)),
                }
                StepTrace::of(&record.diagnostics_msg(None), phase)
            }
            Worker::Ros(node) => {
                let (action, diagnostics) = node.step(&frame)?;
                scene.step(&action.action);
                StepTrace::of(&diagnostics, phase)
            }
            Worker::Expert => {
                let (action, phase) = expert.act(&task, &scene);
                scene.step(&action);
                StepTrace {
                    margin: None,
                    gate_fired: false,
                    margin_threshold: None,
                    recomputed: false,
                    tflops: 0.0,
                    tflops_full: 0.0,
                    phase: phase.name().to_string(),
                }
            }
        };
        steps.push(trace);
        success = task.success(&scene);
    }
    Ok(EpisodeResult {
        run: spec.name.clone(),
        suite,
        seed,
        instruction: task.instruction,
        success,
        steps,
    })
}

fn summarize(spec: &EvalRun, suites: &[Suite], episodes: &[EpisodeResult]) -> RunSummary {
    let mine: Vec<&EpisodeResult> = episodes.iter().filter(|e| e.run == spec.name).collect();
    let scores: Vec<SuiteScore> = suites
        .iter()
        .map(|&suite| {
            let of: Vec<_> = mine.iter().filter(|e| e.suite == suite).collect();
            let n = of.len().max(1) as f64;
            SuiteScore {
                suite,
                episodes: of.len(),
                success_rate: of.iter().filter(|e| e.success).count() as f64 / n,
                mean_steps: of.iter().map(|e| e.steps.len()).sum::<usize>() as f64 / n,
            }
        })
        .collect();
    let steps: Vec<&StepTrace> = mine.iter().flat_map(|e| &e.steps).collect();
    let n = steps.len().max(1) as f64;
    let tflops: f64 = steps.iter().map(|s| s.tflops).sum();
    let full: f64 = steps.iter().map(|s| s.tflops_full).sum();
    RunSummary {
        spec: spec.clone(),
        average_success: scores.iter().map(|s| s.success_rate).sum::<f64>()
            / scores.len().max(1) as f64,
        suites: scores,
        tflops: tflops / n,
        ratio_to_full: if full > 0.0 { tflops / full } else { 1.0 },
        gate_rate: steps.iter().filter(|s| s.gate_fired).count() as f64 / n,
    }
}

/// Three significant digits, also for the tiny test models.
fn tflops(t: f64) -> String {
    if t >= 0.01 || t == 0.0 {
        format!("{t:.3}")
    } else {
        format!("{t:.2e}")
    }
}

/// Table I of the VLA-Cache paper: success per suite, average, compute.
pub fn markdown(summaries: &[RunSummary]) -> String {
    let Some(first) = summaries.first() else {
        return "No runs.\n".into();
    };
    let mut head = "| Method |".to_string();
    let mut rule = "|---|".to_string();
    for s in &first.suites {
        head += &format!(" {} |", s.suite.as_str());
        rule += "---:|";
    }
    head += " Average | TFLOPs/step | ratio to full | gate rate |\n";
    rule += "---:|---:|---:|---:|\n";
    let mut out = format!(
        "Closed-loop success (%) on the simulated tabletop, {} episodes per suite.\n\n{head}{rule}",
        first.suites.first().map_or(0, |s| s.episodes)
    );
    for r in summaries {
        out += &format!("| {} |", r.spec.name);
        for s in &r.suites {
            out += &format!(" {:.1} |", 100.0 * s.success_rate);
        }
        out += &format!(
            " {:.1} | {} | {:.3} | {:.1}% |\n",
            100.0 * r.average_success,
            tflops(r.tflops),
            r.ratio_to_full,
            100.0 * r.gate_rate
        );
    }
    out
}

/// Runs the jobs on the engines, each engine taking the next job when it is free; results
/// in job order, so the tables do not depend on the number of engines (every episode resets
/// its engine).
fn in_parallel<J: Sync, R: Send>(
    engines: &mut [Engine],
    jobs: &[J],
    run: impl Fn(&mut Worker, &J) -> Result<R> + Sync,
) -> Result<Vec<R>> {
    let next = AtomicUsize::new(0);
    let mut done: Vec<(usize, Result<R>)> = std::thread::scope(|scope| {
        let workers: Vec<_> = engines
            .iter_mut()
            .map(|engine| {
                let (next, run) = (&next, &run);
                scope.spawn(move || {
                    let mut worker = Worker::Engine(engine);
                    let mut out = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(job) = jobs.get(i) else { break };
                        let result = run(&mut worker, job);
                        let failed = result.is_err();
                        out.push((i, result));
                        if failed {
                            // The others stop at their next job.
                            next.store(jobs.len(), Ordering::Relaxed);
                            break;
                        }
                    }
                    out
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().expect("an evaluation worker panicked"))
            .collect()
    });
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, r)| r).collect()
}

pub fn run(policy: &mut Policy, opts: &EvalOptions) -> Result<EvalOutcome> {
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let specs = specs(opts, policy);
    let total = (specs.len() * opts.suites.len() * opts.episodes) as u64;
    let bar = if opts.progress {
        ProgressBar::new(total)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{msg:>24} [{bar:30}] {pos}/{len} episodes, eta {eta}")
            .context("progress template")?
            .progress_chars("=> "),
    );
    let mut episodes = Vec::new();
    for spec in &specs {
        let jobs: Vec<(Suite, u64)> = opts
            .suites
            .iter()
            .flat_map(|&suite| (0..opts.episodes).map(move |i| (suite, opts.seed + i as u64)))
            .collect();
        bar.set_message(spec.name.clone());
        let run = |worker: &mut Worker, &(suite, seed): &(Suite, u64)| {
            let result = episode(worker, spec, suite, seed, opts);
            bar.inc(1);
            result
        };
        match policy {
            Policy::Engine(engines) => {
                for engine in engines.iter_mut() {
                    let run = spec.spec().unwrap_or(RunSpec::ungated(CacheMode::Full));
                    engine.set_cache_config(run.cache_config(&opts.cache))?;
                }
                episodes.extend(in_parallel(engines, &jobs, run)?);
            }
            Policy::Ros(node) => {
                let mut worker = Worker::Ros(node);
                for job in &jobs {
                    episodes.push(run(&mut worker, job)?);
                }
            }
            Policy::Expert => {
                for job in &jobs {
                    episodes.push(run(&mut Worker::Expert, job)?);
                }
            }
        }
    }
    bar.finish_and_clear();
    let summaries: Vec<RunSummary> = specs
        .iter()
        .map(|s| summarize(s, &opts.suites, &episodes))
        .collect();
    let md = opts.out.join("table.md");
    std::fs::write(&md, markdown(&summaries))?;
    let json = opts.out.join("table.json");
    let outcomes: Vec<serde_json::Value> = episodes
        .iter()
        .map(|e| {
            let margins: Vec<Option<f32>> = e.steps.iter().map(|s| s.margin).collect();
            serde_json::json!({"run": e.run, "suite": e.suite, "seed": e.seed,
                "instruction": e.instruction, "success": e.success, "steps": e.steps.len(),
                "margins": margins})
        })
        .collect();
    std::fs::write(
        &json,
        serde_json::to_string_pretty(&serde_json::json!({
            "runs": summaries, "episodes": outcomes,
        }))?,
    )?;
    let mut files = vec![md, json];
    files.extend(plots::write(&opts.out, &summaries, &episodes)?);
    Ok(EvalOutcome {
        summaries,
        episodes,
        files,
    })
}
