//! `gvla replay`: a recorded bag through full inference, VLA-Cache and the gate at each θ_m.

use gated_vla::ros::{INSTRUCTION_TOPIC, PROPRIO_TOPIC, WRIST_TOPIC};
use std::path::PathBuf;

use anyhow::Result;

use super::common::{load_engine, CacheKnobs, GateRunArgs, GuardArgs, ModelArgs};
use gated_vla::policy::CacheMode;

#[derive(clap::Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    cache: CacheKnobs,
    /// A rosbag2 directory (metadata.yaml; MCAP or sqlite3 storage), or a bare .mcap or .db3 file.
    #[arg(long)]
    bag: PathBuf,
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
    /// std_msgs/String topic; each change of its text starts a new episode.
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
    #[arg(long, default_value_t = 4096 * 4096)]
    max_image_pixels: u64,
    #[command(flatten)]
    guard: GuardArgs,
    /// Output directory.
    #[arg(long, default_value = "replay-out")]
    out: PathBuf,
}

pub fn replay(args: ReplayArgs) -> Result<()> {
    let mut engine = load_engine(&args.model, &args.cache, CacheMode::Full)?;
    // The cache knobs resolved over the checkpoint family's defaults; each run sets its
    // mode and θ_m.
    let opts = gated_vla::replay::ReplayOptions {
        bag: args.bag,
        out: args.out,
        sweep: args.gates.sweep(args.modes, args.thresholds),
        trace_threshold: args.trace_threshold,
        image_topic: args.image_topic,
        instruction_topic: args.instruction_topic,
        wrist_topic: args.wrist_topic,
        proprio_topic: args.proprio_topic,
        max_sync_skew: args.max_sync_skew,
        instruction: args.instruction,
        max_image_pixels: args.max_image_pixels,
        cache: engine.cache_config().clone(),
        guard: args.guard.config()?,
    };
    let outcome = gated_vla::replay::replay(&mut engine, &opts)?;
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
