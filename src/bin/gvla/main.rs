//! `gvla`: tools around the policy (predict; bench; replay; the simulator; training).

mod calibrate;
mod common;
mod libero;
mod predict;
mod replay;
mod sim;
mod tools;

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use gated_vla::runtime::DeviceError;

use calibrate::{calibrate_cmd, CalibrateArgs};
use libero::{libero_plots, LiberoPlotsArgs};
use predict::{predict, PredictArgs};
use replay::{replay, ReplayArgs};
use sim::{sim_demos, sim_eval, sim_render, SimDemosArgs, SimEvalArgs, SimRenderArgs};
use tools::{
    bench, bench_frames, check, quantize, random_checkpoint_cmd, train, BenchArgs, BenchFramesArgs,
    CheckArgs, QuantizeArgs, RandomCheckpointArgs, TrainArgs,
};

#[derive(Parser)]
#[command(name = "gvla", version, about = "OpenVLA with gated VLA-Cache: tools")]
pub struct Cli {
    /// Inference threads (default: RAYON_NUM_THREADS, else one per physical core). Leave cores to the
    /// rest of the machine (DDS, a simulator) by giving fewer.
    #[arg(long, global = true)]
    threads: Option<usize>,
    /// native: our CPU kernels where they apply; portable: candle's ops everywhere, the code a
    /// GPU runs, here on the CPU (to check the device path without a GPU).
    #[arg(long, global = true, default_value = "native")]
    kernels: KernelSet,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum KernelSet {
    Native,
    Portable,
}

#[derive(Subcommand)]
pub enum Command {
    /// Predict actions for consecutive frames of one episode; one JSON object per frame.
    Predict(PredictArgs),
    /// Benchmark full, vla_cache and gated on a synthetic episode; prints a table, writes JSON.
    Bench(Box<BenchArgs>),
    /// The golden fixtures on a device: full inference against the PyTorch reference per
    /// dtype, and VLA-Cache against full on a repeated frame; prints tables, writes JSON.
    Check(CheckArgs),
    /// Time each image pipeline (hf_processor, tf_eval; center crop off and on) per frame at
    /// 224x224, 256x256 and 640x480; prints a table.
    BenchFrames(BenchFramesArgs),
    /// Replay a recorded bag with full inference, VLA-Cache and the gate at each θ_m, and
    /// report agreement with full, compute and gating (report.json/md, plots, an output bag).
    Replay(Box<ReplayArgs>),
    /// Calibrate θ_m on a bag or on the simulator's expert episodes: full inference and the
    /// gate at every θ_m of a grid, the one that meets the target, its curve, a plot and a
    /// params file for the node.
    Calibrate(Box<CalibrateArgs>),
    /// The simulated tabletop: expert demos, rendered episodes, closed-loop evaluation.
    #[command(subcommand)]
    Sim(SimCommand),
    /// The pictures of LIBERO evaluations (launch_scripts/libero_eval.sh's folders): success
    /// against compute with 95% intervals, and the gating trace of a gated episode against
    /// full from the same start state.
    LiberoPlots(LiberoPlotsArgs),
    /// Train a small OpenVLA on a simulator demo dataset; writes a checkpoint in the published
    /// layout (config.json, model.safetensors, tokenizer.json) plus the state to resume from.
    Train(TrainArgs),
    /// Write a checkpoint whose LLM linear layers and lm_head are in ggml blocks (llm.gguf)
    /// beside the other tensors as they were (model.safetensors); it loads without
    /// re-quantizing.
    Quantize(QuantizeArgs),
    /// Write a random-weight checkpoint of a preset in the published layout (what `bench`
    /// writes for itself when given no checkpoint).
    RandomCheckpoint(RandomCheckpointArgs),
}

#[derive(Subcommand)]
pub enum SimCommand {
    /// Run the scripted expert and write a demo dataset (demos.safetensors, episodes.json,
    /// dataset_statistics.json). Training seeds start at 0, eval seeds at 1000000.
    Demos(SimDemosArgs),
    /// Write the expert's frames of one episode as PNGs.
    Render(SimRenderArgs),
    /// Closed-loop evaluation of the policy per suite and mode (table.md/json, plots).
    Eval(Box<SimEvalArgs>),
}

/// The error chain on one line; candle appends a backtrace to some messages, which is dropped.
fn one_line(error: &anyhow::Error) -> String {
    error
        .chain()
        .map(|cause| {
            cause
                .to_string()
                .lines()
                .next()
                .unwrap_or_default()
                .to_string()
        })
        .collect::<Vec<_>>()
        .join(": ")
}

/// 2 for a request this binary cannot serve at all (a GPU from a CPU-only build), as for a
/// usage error; 1 for everything else.
fn exit_code(error: &anyhow::Error) -> ExitCode {
    let not_built = error.chain().any(|cause| {
        matches!(
            cause.downcast_ref::<DeviceError>(),
            Some(DeviceError::NotBuilt(_))
        )
    });
    if not_built {
        ExitCode::from(2)
    } else {
        ExitCode::FAILURE
    }
}

/// A closed pipe (`gvla ... | head`) ends the process quietly, as it does a C tool, instead
/// of making the next print panic.
fn end_quietly_on_a_closed_pipe() {
    // SAFETY: restores the default disposition of one signal before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    end_quietly_on_a_closed_pipe();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(gated_vla::node::ros::logging::colour_stderr())
        .with_env_filter(
            // rustdds reports its own teardown (sim --ros) as errors.
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,ros2_client=warn,rustdds=off".into()),
        )
        .init();
    let cli = Cli::parse();
    if cli.kernels == KernelSet::Portable {
        gated_vla::kernels::use_portable_kernels();
    }
    // `sim eval --ros` speaks DDS through ros2-client, which wants ROS_DISTRO.
    gated_vla::node::ros::logging::settle_ros_distro(false);
    if let Err(e) = gated_vla::threads::configure(cli.threads) {
        eprintln!("error: {}", one_line(&e));
        return ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Predict(args) => predict(args),
        Command::Bench(args) => bench(*args),
        Command::BenchFrames(args) => bench_frames(args),
        Command::Check(args) => check(args),
        Command::Replay(args) => replay(*args),
        Command::Calibrate(args) => calibrate_cmd(*args),
        Command::Sim(SimCommand::Demos(args)) => sim_demos(args),
        Command::Sim(SimCommand::Render(args)) => sim_render(args),
        Command::Sim(SimCommand::Eval(args)) => sim_eval(args),
        Command::LiberoPlots(args) => libero_plots(args),
        Command::Train(args) => train(args),
        Command::Quantize(args) => quantize(args),
        Command::RandomCheckpoint(args) => random_checkpoint_cmd(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            exit_code(&e)
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    #[test]
    fn every_command_line_is_well_formed() {
        super::Cli::command().debug_assert();
    }
}
