//! `gvla`: tools around the policy (predict; bench; replay).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use clap::{Parser, Subcommand};
use image::RgbImage;

use gated_vla::demo;
use gated_vla::model::{Checkpoint, OpenVla};
use gated_vla::policy::{CacheConfig, CacheMode, Engine, EngineConfig};

#[derive(Parser)]
#[command(name = "gvla", version, about = "OpenVLA with gated VLA-Cache: tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Predict actions for consecutive frames of one episode; one JSON object per frame.
    Predict(PredictArgs),
    /// Replay a recorded bag with full inference, VLA-Cache and the gate at each θ_m, and
    /// report agreement with full, compute and gating (report.json/md, plots, an output bag).
    Replay(ReplayArgs),
}

#[derive(clap::Args)]
struct ModelArgs {
    /// Checkpoint directory (Hugging Face layout). Default: the embedded demo checkpoint.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Key of norm_stats used to un-normalize actions (default: the only key).
    #[arg(long)]
    unnorm_key: Option<String>,
    /// Compute dtype; bf16 weights are converted at load.
    #[arg(long, default_value = "f32", value_parser = parse_dtype)]
    dtype: DType,
    /// Center-crop 0.9 of the image area before resizing (the LIBERO convention).
    #[arg(long)]
    center_crop: bool,
}

#[derive(clap::Args)]
struct CacheArgs {
    /// full, vla_cache or gated.
    #[arg(long, default_value = "full")]
    mode: CacheMode,
    /// θ_m: the gate drops the cache when the previous step's margin is below it.
    #[arg(long, default_value_t = 0.65)]
    margin_threshold: f32,
    #[arg(long, default_value_t = 0.996)]
    similarity_threshold: f32,
    #[arg(long, default_value_t = 120)]
    max_reused_patches: usize,
    #[arg(long, default_value_t = 120)]
    task_relevant_patches: usize,
    /// LLM layer whose attention ranks task relevance (default: 15/32 of the depth).
    #[arg(long)]
    attention_layer: Option<usize>,
    /// Comma-separated layers where reuse applies (default: [2,6,9,11]/32 of the depth).
    #[arg(long, value_delimiter = ',')]
    reuse_layers: Option<Vec<usize>>,
    #[arg(long, default_value_t = 0.55)]
    growth_smoothing: f32,
}

impl CacheArgs {
    fn config(&self) -> CacheConfig {
        CacheConfig {
            mode: self.mode,
            margin_threshold: self.margin_threshold,
            similarity_threshold: self.similarity_threshold,
            max_reused_patches: self.max_reused_patches,
            task_relevant_patches: self.task_relevant_patches,
            attention_layer: self.attention_layer,
            reuse_layers: self.reuse_layers.clone(),
            growth_smoothing: self.growth_smoothing,
        }
    }
}

#[derive(clap::Args)]
struct PredictArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    cache: CacheArgs,
    /// The task (default with the demo checkpoint: its demo instruction).
    #[arg(long)]
    instruction: Option<String>,
    /// Consecutive frames of one episode (default with the demo checkpoint: its demo frames).
    images: Vec<PathBuf>,
}

#[derive(clap::Args)]
struct ReplayArgs {
    #[command(flatten)]
    model: ModelArgs,
    #[command(flatten)]
    cache: CacheArgs,
    /// A rosbag2 directory (metadata.yaml; MCAP or sqlite3 storage), or a bare .mcap or .db3 file.
    #[arg(long)]
    bag: PathBuf,
    /// Modes to compare; full always runs, as the reference.
    #[arg(long, value_delimiter = ',', default_value = "full,vla_cache,gated")]
    modes: Vec<CacheMode>,
    /// θ_m values for the gated runs.
    #[arg(long, value_delimiter = ',', default_value = "0.3,0.5,0.65,0.8,0.95")]
    thresholds: Vec<f32>,
    /// The gating trace shows the gated run with the θ_m nearest to this.
    #[arg(long, default_value_t = 0.65)]
    trace_threshold: f32,
    /// sensor_msgs Image or CompressedImage topic (default: the bag's only one).
    #[arg(long)]
    image_topic: Option<String>,
    /// std_msgs/String topic; each change of its text starts a new episode.
    #[arg(long, default_value = "/vla/instruction")]
    instruction_topic: String,
    /// Instruction for frames before the bag's first one (or for a bag without any).
    #[arg(long)]
    instruction: Option<String>,
    #[arg(long, default_value_t = 4096 * 4096)]
    max_image_pixels: u64,
    /// Output directory.
    #[arg(long, default_value = "replay-out")]
    out: PathBuf,
}

fn parse_dtype(s: &str) -> Result<DType, String> {
    match s {
        "f32" => Ok(DType::F32),
        "f16" => Ok(DType::F16),
        other => Err(format!("unsupported dtype {other:?} (expected f32 or f16)")),
    }
}

fn load_engine(model: &ModelArgs, cache: CacheConfig) -> Result<Engine> {
    let dir = match &model.checkpoint {
        Some(dir) => dir.clone(),
        None => demo::checkpoint_dir()?,
    };
    let ckpt = Checkpoint::open(&dir)?;
    let vla = OpenVla::load(&ckpt, model.dtype, &Device::Cpu)?;
    tracing::info!(checkpoint = %dir.display(), dtype = ?model.dtype, "loaded");
    Engine::new(
        vla,
        &ckpt,
        EngineConfig {
            cache,
            center_crop: model.center_crop,
            unnorm_key: model.unnorm_key.clone(),
        },
    )
}

fn read_image(path: &PathBuf) -> Result<RgbImage> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(img.to_rgb8())
}

fn predict(args: PredictArgs) -> Result<()> {
    let demo = args.model.checkpoint.is_none();
    let instruction = match (&args.instruction, demo) {
        (Some(text), _) => text.clone(),
        (None, true) => demo::DEMO_INSTRUCTION.to_string(),
        (None, false) => bail!("--instruction is required with --checkpoint"),
    };
    let frames = match (args.images.is_empty(), demo) {
        (false, _) => args.images.iter().map(read_image).collect::<Result<Vec<_>>>()?,
        (true, true) => demo::frames()?,
        (true, false) => bail!("no IMAGE given"),
    };
    let mut engine = load_engine(&args.model, args.cache.config())?;
    for frame in &frames {
        let report = engine.step(frame, &instruction)?;
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

fn replay(args: ReplayArgs) -> Result<()> {
    let mut engine = load_engine(&args.model, args.cache.config())?;
    let opts = gated_vla::replay::ReplayOptions {
        bag: args.bag,
        out: args.out,
        modes: args.modes,
        thresholds: args.thresholds,
        trace_threshold: args.trace_threshold,
        image_topic: args.image_topic,
        instruction_topic: args.instruction_topic,
        instruction: args.instruction,
        max_image_pixels: args.max_image_pixels,
        cache: args.cache.config(),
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
    eprintln!("wrote {} ({})", opts.out.join("report.md").display(), report.status);
    match outcome.fault {
        Some(fault) if report.frames_replayed == 0 => Err(anyhow::Error::new(fault).context(format!(
            "nothing could be replayed; the report saying so is in {}",
            opts.out.display()
        ))),
        Some(fault) => Err(anyhow::Error::new(fault).context(format!(
            "the bag stopped the replay after {} frames; the partial report is in {}",
            report.frames_replayed,
            opts.out.display()
        ))),
        None => Ok(()),
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Predict(args) => predict(args),
        Command::Replay(args) => replay(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
