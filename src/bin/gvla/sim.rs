//! `gvla sim`: expert demos, rendered episodes, closed-loop evaluation.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use super::common::{load_engine, CacheKnobs, GateRunArgs, GuardArgs, ModelArgs};
use gated_vla::policy::{CacheConfig, CacheMode};
use gated_vla::sim::tasks::Suite;

/// The suites a command runs.
#[derive(clap::Args)]
struct SuiteArgs {
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "spatial,object,goal,long"
    )]
    suites: Vec<Suite>,
}

#[derive(clap::Args)]
pub struct SimDemosArgs {
    #[command(flatten)]
    suites: SuiteArgs,
    /// Episodes per suite.
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Episode i of each suite uses seed + i.
    #[arg(long, default_value_t = gated_vla::sim::TRAIN_SEEDS)]
    seed: u64,
    /// Share of steps on which the arm executes a noisy version of the expert's action
    /// (the label stays clean), so the demos show recoveries (DART).
    #[arg(long, default_value_t = 0.0)]
    perturb: f32,
    #[arg(long)]
    out: PathBuf,
}

#[derive(clap::Args)]
pub struct SimRenderArgs {
    #[arg(long, default_value = "object")]
    suite: Suite,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
}

#[derive(clap::Args)]
pub struct SimEvalArgs {
    /// The policy (--policy engine); default: the embedded checkpoint, trained on this
    /// simulator.
    #[command(flatten)]
    model: ModelArgs,
    /// The action guard's interlocks, as the node's parameters (scale, step limits).
    #[command(flatten)]
    guard: GuardArgs,
    /// engine (the checkpoint's policy, in this process), ros (a running gated_vla_node, over
    /// DDS) or expert (the scripted expert, to check the loop).
    #[arg(long, default_value = "engine")]
    policy: String,
    /// Same as --policy ros: publish the camera on /camera/image_raw and step on the node's
    /// /vla/action (one run, in the node's cache mode; --modes and --thresholds do not apply).
    #[arg(long)]
    ros: bool,
    /// The node to drive with --ros (its reset service is <node>/reset).
    #[arg(long, default_value = "/gated_vla_node")]
    node: String,
    /// Seconds to wait for the node to appear, and for each action.
    #[arg(long, default_value_t = 60.0)]
    ros_timeout: f64,
    #[command(flatten)]
    suites: SuiteArgs,
    /// Episodes per suite and run.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    #[arg(long, value_delimiter = ',', default_value = "full,vla_cache,gated")]
    modes: Vec<CacheMode>,
    /// θ_m values for the gated runs.
    #[arg(long, value_delimiter = ',', default_value = "0.3,0.4")]
    thresholds: Vec<f32>,
    #[command(flatten)]
    gates: GateRunArgs,
    /// Episode i of each suite uses seed + i, for every run.
    #[arg(long, default_value_t = gated_vla::sim::EVAL_SEEDS)]
    seed: u64,
    /// Overrides each suite's step limit.
    #[arg(long)]
    max_steps: Option<usize>,
    #[command(flatten)]
    cache: CacheKnobs,
    /// Episodes run in parallel, each on its own copy of the model (memory grows with it).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..))]
    jobs: u16,
    #[arg(long, default_value = "sim-eval")]
    out: PathBuf,
}

pub fn sim_demos(args: SimDemosArgs) -> Result<()> {
    use gated_vla::sim::dataset::{record_perturbed, DemoWriter};
    if !(0.0..=1.0).contains(&args.perturb) {
        anyhow::bail!(
            "--perturb is a share of steps, in [0, 1]; got {}",
            args.perturb
        );
    }
    let started = std::time::Instant::now();
    let mut writer = DemoWriter::create(&args.out)?;
    let bar = indicatif::ProgressBar::new((args.suites.suites.len() * args.episodes) as u64);
    let mut failed = 0;
    for &suite in &args.suites.suites {
        for i in 0..args.episodes {
            let demo = record_perturbed(suite, args.seed + i as u64, args.perturb);
            failed += usize::from(!demo.success);
            writer.push(&demo)?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let stats = writer.finish()?;
    eprintln!(
        "wrote {} episodes, {} frames to {} in {:.1} s ({failed} expert failures)",
        stats.num_trajectories,
        stats.num_transitions,
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

pub fn sim_render(args: SimRenderArgs) -> Result<()> {
    let demo = gated_vla::sim::dataset::record(args.suite, args.seed);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    for (i, (frame, phase)) in demo.frames.iter().zip(&demo.phases).enumerate() {
        frame.save(args.out.join(format!("frame_{i:03}_{}.png", phase.name())))?;
    }
    std::fs::write(
        args.out.join("task.json"),
        serde_json::to_string_pretty(&demo.task)?,
    )?;
    eprintln!(
        "\"{}\": {} frames ({}) in {}",
        demo.task.instruction,
        demo.frames.len(),
        if demo.success { "success" } else { "failure" },
        args.out.display()
    );
    Ok(())
}

pub fn sim_eval(args: Box<SimEvalArgs>) -> Result<()> {
    use gated_vla::sim::eval::{self, EvalOptions, Policy};
    use gated_vla::sim::ros::RosPolicy;
    let policy = if args.ros {
        "ros"
    } else {
        args.policy.as_str()
    };
    let mut engines = match policy {
        "expert" | "ros" => Vec::new(),
        "engine" => (0..args.jobs)
            .map(|_| load_engine(&args.model, &args.cache, CacheMode::Full))
            .collect::<Result<Vec<_>>>()?,
        other => bail!("unknown --policy {other:?} (expected engine, ros or expert)"),
    };
    let mut node = match policy {
        "ros" => Some(RosPolicy::connect(
            &args.node,
            std::time::Duration::from_secs_f64(args.ros_timeout.max(0.1)),
        )?),
        _ => None,
    };
    // The knobs resolved over the checkpoint family's defaults; each run sets mode and θ_m.
    let cache = engines
        .first()
        .map_or_else(CacheConfig::default, |e| e.cache_config().clone());
    let opts = EvalOptions {
        suites: args.suites.suites,
        episodes: args.episodes,
        sweep: args.gates.sweep(args.modes, args.thresholds),
        seed: args.seed,
        max_steps: args.max_steps,
        cache,
        guard: args.guard.config(),
        out: args.out,
        progress: true,
    };
    let mut policy = if !engines.is_empty() {
        Policy::Engine(&mut engines)
    } else if let Some(node) = node.as_mut() {
        Policy::Ros(node)
    } else {
        Policy::Expert
    };
    let outcome = eval::run(&mut policy, &opts)?;
    print!("{}", eval::markdown(&outcome.summaries));
    for file in &outcome.files {
        eprintln!("wrote {}", file.display());
    }
    Ok(())
}
