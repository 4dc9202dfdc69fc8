//! `gvla replay`: a recorded bag through full inference, VLA-Cache and the gate at each θ_m.

use gated_vla::ros::{INSTRUCTION_TOPIC, PROPRIO_TOPIC, WRIST_TOPIC};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::Parser;

use super::common::{load_engine, CacheKnobs, GateRunArgs, GuardArgs, ModelArgs};
use gated_vla::policy::CacheMode;
use gated_vla::replay::overlays::OverlayOptions;
use gated_vla::replay::resume::{Session, Start, State};
use gated_vla::replay::ReplayFault;

/// The exit status of a replay stopped by SIGINT (128 + 2, as the shell's).
const INTERRUPTED: i32 = 130;

#[derive(clap::Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    cache: CacheKnobs,
    /// A rosbag2 directory (metadata.yaml; MCAP or sqlite3 storage), or a bare .mcap or .db3 file.
    #[arg(long, required_unless_present = "resume")]
    bag: Option<PathBuf>,
    /// Modes to compare; full always runs, as the reference.
    #[arg(long, value_delimiter = ',', default_value = "full,vla_cache,gated")]
    modes: Vec<CacheMode>,
    /// θ_m values for runs of the paper's gate (the previous step's margin decides).
    #[arg(long, value_delimiter = ',', default_value = "0.3,0.5,0.65,0.8,0.95")]
    thresholds: Vec<f32>,
    #[command(flatten)]
    gates: GateRunArgs,
    /// The gating trace shows the gated run with the θ_m nearest to this.
    #[arg(long, default_value_t = 0.65)]
    trace_threshold: f32,
    /// sensor_msgs Image or CompressedImage topic (default: the bag's only one).
    #[arg(long)]
    image_topic: Option<String>,
    /// std_msgs/String topic; each change of its text starts a new episode (each message,
    /// with --episode-per-instruction).
    #[arg(long, default_value = INSTRUCTION_TOPIC)]
    instruction_topic: String,
    /// OpenVLA-OFT: the wrist camera's Image or CompressedImage topic.
    #[arg(long, default_value = WRIST_TOPIC)]
    wrist_topic: String,
    /// OpenVLA-OFT: the sensor_msgs/JointState proprio topic (its `position`).
    #[arg(long, default_value = PROPRIO_TOPIC)]
    proprio_topic: String,
    /// OpenVLA-OFT: seconds a wrist image or proprio may be stamped from its camera frame
    /// (0: no check); frames out of sync are left out and counted.
    #[arg(long, default_value_t = 0.1)]
    max_sync_skew: f64,
    /// Instruction for frames before the bag's first one (or for a bag without any).
    #[arg(long)]
    instruction: Option<String>,
    /// Every instruction message starts a new episode, even one repeating the text (the
    /// LIBERO bridge's bags: `libero_eval.sh --bag`); by default only a change does, as in
    /// the node.
    #[arg(long)]
    episode_per_instruction: bool,
    #[arg(long, default_value_t = 4096 * 4096)]
    max_image_pixels: u64,
    #[command(flatten)]
    guard: GuardArgs,
    /// Draw every step's cache overlay (the frame as the model saw it, reused patches
    /// tinted, task-relevant ones outlined, margin against θ_m, the gate's decision) into
    /// the output bag on /replay/<run>/overlay, and a contact sheet contact_<run>.png per
    /// run but full (where the gate fired or the tokens differed from full's). Off by
    /// default: it costs time and bag size.
    #[arg(long)]
    overlays: bool,
    /// With --overlays: each frame pixel drawn this many pixels wide.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=8))]
    overlay_scale: u32,
    /// Output directory.
    #[arg(long, default_value = "replay-out")]
    out: PathBuf,
    /// Continue the replay in this output directory where it stopped (SIGINT, or killed),
    /// with the options it was started with (no others may be given): the runs that ended
    /// are read back, the one cut is computed again from its start, checked against the
    /// steps on disk, and the files end as an uninterrupted replay's.
    #[arg(long, value_name = "OUT", conflicts_with = "bag")]
    resume: Option<PathBuf>,
}

pub fn replay(args: ReplayArgs) -> Result<()> {
    match &args.resume {
        Some(out) => resume(out),
        None => run(
            args,
            Start::Fresh {
                command: command_line(),
            },
        ),
    }
}

/// This process's arguments, without the program: what a resume parses again.
fn command_line() -> Vec<String> {
    std::env::args_os()
        .skip(1)
        .map(|a| a.to_string_lossy().into_owned())
        .collect()
}

/// `--resume OUT`: the replay in OUT under the command that started it, from its own
/// directory (its relative paths are from there).
fn resume(out: &Path) -> Result<()> {
    refuse_other_options()?;
    let out =
        std::path::absolute(out).with_context(|| format!("cannot resolve {}", out.display()))?;
    let state = State::read(&out)?;
    if let Some(status) = &state.ended {
        eprintln!(
            "the replay in {} has ended ({status}); nothing to resume",
            out.display()
        );
        return Ok(());
    }
    let mut args = original_args(&state, &out)?;
    std::env::set_current_dir(&state.cwd).with_context(|| {
        format!(
            "cannot go to {}, where the replay started",
            state.cwd.display()
        )
    })?;
    let bag = args
        .bag
        .as_deref()
        .context("the recorded command has no --bag")?;
    state.check_bag(bag)?;
    tracing::info!(out = %out.display(), runs_ended = state.runs.len(), "resuming");
    args.out = out;
    run(args, Start::Resume(Box::new(state)))
}

/// `gvla replay --resume OUT` takes its options from OUT: anything else on the command
/// line (bar the global --threads and --kernels, checked against the recorded ones) would
/// be silently ignored, so it is refused.
fn refuse_other_options() -> Result<()> {
    let args = command_line();
    let after = args.iter().position(|a| a == "replay").map_or(0, |i| i + 1);
    let mut rest = args[after..].iter();
    while let Some(arg) = rest.next() {
        let name = arg.split('=').next().unwrap_or_default();
        match name {
            "--resume" | "--threads" | "--kernels" => {
                if !arg.contains('=') {
                    rest.next();
                }
            }
            _ => bail!("--resume takes its options from the replay it resumes; {arg} cannot be given with it"),
        }
    }
    Ok(())
}

/// The recorded command's replay options; its global options must be this process's.
fn original_args(state: &State, out: &Path) -> Result<ReplayArgs> {
    if state.command.is_empty() {
        bail!(
            "the replay in {} was not started by `gvla replay` (no command recorded); it cannot be resumed",
            out.display()
        );
    }
    let program = std::iter::once("gvla".to_string());
    let recorded = super::Cli::try_parse_from(program.chain(state.command.iter().cloned()))
        .context("the command recorded in the replay's state no longer parses")?;
    let super::Command::Replay(args) = recorded.command else {
        bail!("the command recorded in {} is not a replay", out.display());
    };
    let now = super::Cli::try_parse_from(std::env::args_os())?;
    let same_as = format!(
        "resume it with the options it ran with: gvla {} replay --resume {}",
        global_options(recorded.threads, recorded.kernels),
        out.display()
    );
    if now.kernels != recorded.kernels {
        bail!("the replay ran with other --kernels; {same_as}");
    }
    gated_vla::threads::configure(recorded.threads)
        .with_context(|| format!("the replay ran with another thread count; {same_as}"))?;
    Ok(*args)
}

fn global_options(threads: Option<usize>, kernels: super::KernelSet) -> String {
    let mut options = Vec::new();
    if let Some(n) = threads {
        options.push(format!("--threads {n}"));
    }
    if kernels == super::KernelSet::Portable {
        options.push("--kernels portable".to_string());
    }
    options.join(" ")
}

/// SIGINT (or SIGTERM) stops the replay after the step under way; a second one at once.
fn stop_on_interrupt() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            eprintln!("interrupted again: quitting now (the steps done are in steps.jsonl)");
            std::process::exit(INTERRUPTED);
        }
        eprintln!("interrupted: stopping after the step under way (again to quit at once)");
    })
    .context("cannot install the Ctrl-C handler")?;
    Ok(stop)
}

fn run(args: ReplayArgs, start: Start) -> Result<()> {
    let stop = stop_on_interrupt()?;
    let mut engine = load_engine(&args.model, &args.cache, CacheMode::Full)?;
    // The cache knobs resolved over the checkpoint family's defaults; each run sets its
    // mode and θ_m.
    let opts = gated_vla::replay::ReplayOptions {
        bag: args.bag.context("--bag is required")?,
        out: args.out,
        sweep: args.gates.sweep(args.modes, args.thresholds),
        trace_threshold: args.trace_threshold,
        image_topic: args.image_topic,
        instruction_topic: args.instruction_topic,
        wrist_topic: args.wrist_topic,
        proprio_topic: args.proprio_topic,
        max_sync_skew: args.max_sync_skew,
        instruction: args.instruction,
        episode_per_instruction: args.episode_per_instruction,
        max_image_pixels: args.max_image_pixels,
        cache: engine.cache_config().clone(),
        guard: args.guard.config(),
        overlays: args.overlays.then_some(OverlayOptions {
            scale: args.overlay_scale,
        }),
    };
    let session = Session { start, stop };
    let outcome = gated_vla::replay::replay_with(&mut engine, &opts, &session)?;
    let report = &outcome.report;
    for run in &report.runs {
        eprintln!(
            "{:>14}: {} steps, token agreement {:.1}%, TFLOPs {:.3} of full (complete {:.3}), gate rate {:.1}%",
            run.name,
            run.steps,
            100.0 * run.token_agreement,
            run.tflops.ratio_to_full,
            run.tflops_complete.ratio_to_full,
            100.0 * run.gate_rate
        );
    }
    if let Some(t) = &outcome.timing {
        eprintln!(
            "{} frames in {:.2} s: {:.1} frames/s, {:.1}% of the time outside inference",
            t.frames_replayed,
            t.total_s,
            t.frames_per_s,
            100.0 * t.share_outside_inference
        );
    }
    eprintln!(
        "wrote {} ({})",
        opts.out.join("report.md").display(),
        report.status
    );
    match outcome.fault {
        Some(ReplayFault::Interrupted { run, steps }) => {
            let out = opts.out.display();
            eprintln!(
                "interrupted after {steps} steps of run {run}; the partial report is in {out}; \
                 `gvla replay --resume {out}` continues it"
            );
            std::process::exit(INTERRUPTED)
        }
        Some(fault) if report.frames_replayed == 0 => {
            Err(anyhow::Error::new(fault).context(format!(
                "nothing could be replayed; the report saying so is in {}",
                opts.out.display()
            )))
        }
        Some(fault) => Err(anyhow::Error::new(fault).context(format!(
            "the bag stopped the replay after {} frames; the partial report is in {}",
            report.frames_replayed,
            opts.out.display()
        ))),
        None => Ok(()),
    }
}
