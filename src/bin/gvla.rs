//! `gvla`: tools around the policy (predict; bench; replay).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use clap::{Parser, Subcommand};
use image::RgbImage;

use gated_vla::bench::{BenchOptions, PeerOptions};
use gated_vla::demo;
use gated_vla::model::random_checkpoint;
use gated_vla::model::{Checkpoint, LlmQuant, LoadOptions, OpenVla};
use gated_vla::policy::engine::Observation;
use gated_vla::policy::{CacheConfig, CacheMode, Engine, EngineConfig};
use gated_vla::sim::tasks::Suite;

#[derive(Parser)]
#[command(name = "gvla", version, about = "OpenVLA with gated VLA-Cache: tools")]
struct Cli {
    /// Inference threads (default: RAYON_NUM_THREADS, else every core). Leave cores to the
    /// rest of the machine (DDS, a simulator) by giving fewer.
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Predict actions for consecutive frames of one episode; one JSON object per frame.
    Predict(PredictArgs),
    /// Benchmark full, vla_cache and gated on a synthetic episode; prints a table, writes JSON.
    Bench(BenchArgs),
    /// Replay a recorded bag with full inference, VLA-Cache and the gate at each θ_m, and
    /// report agreement with full, compute and gating (report.json/md, plots, an output bag).
    Replay(ReplayArgs),
    /// The simulated tabletop: expert demos, rendered episodes, closed-loop evaluation.
    #[command(subcommand)]
    Sim(SimCommand),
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

#[derive(clap::Args)]
struct RandomCheckpointArgs {
    /// tiny, mid, oft-mid or openvla-7b-shape (~15 GB of bf16 shards).
    #[arg(long)]
    preset: String,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 42)]
    seed: u64,
}

#[derive(clap::Args)]
struct QuantizeArgs {
    /// A float checkpoint directory (Hugging Face layout).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// q8_0 (8.5 bits a weight; input widths a multiple of 32) or q4k (4.5 bits; of 256).
    #[arg(long = "type")]
    quant: LlmQuant,
}

#[derive(Subcommand)]
enum SimCommand {
    /// Run the scripted expert and write a demo dataset (demos.safetensors, episodes.json,
    /// dataset_statistics.json). Training seeds start at 0, eval seeds at 1000000.
    Demos(SimDemosArgs),
    /// Write the expert's frames of one episode as PNGs.
    Render(SimRenderArgs),
    /// Closed-loop evaluation of the policy per suite and mode (table.md/json, plots).
    Eval(Box<SimEvalArgs>),
}

#[derive(clap::Args)]
struct SimDemosArgs {
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "spatial,object,goal,long"
    )]
    suites: Vec<Suite>,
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
struct SimRenderArgs {
    #[arg(long, default_value = "object")]
    suite: Suite,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
}

#[derive(clap::Args)]
struct SimEvalArgs {
    /// Checkpoint directory (default: the embedded checkpoint, trained on this simulator).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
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
    #[arg(long)]
    unnorm_key: Option<String>,
    #[arg(long, default_value = "f32", value_parser = parse_dtype)]
    dtype: DType,
    /// Quantize the LLM's linear layers and lm_head as they load: q8_0 or q4k (f32 only;
    /// towers and projector stay in float). A `gvla quantize` checkpoint needs none.
    #[arg(long)]
    quantize: Option<LlmQuant>,
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "spatial,object,goal,long"
    )]
    suites: Vec<Suite>,
    /// Episodes per suite and run.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    #[arg(long, value_delimiter = ',', default_value = "full,vla_cache,gated")]
    modes: Vec<CacheMode>,
    /// θ_m values for the gated runs.
    #[arg(long, value_delimiter = ',', default_value = "0.3,0.4")]
    thresholds: Vec<f32>,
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

#[derive(clap::Args)]
struct TrainArgs {
    /// Dataset directory: demos.safetensors, episodes.json, dataset_statistics.json.
    #[arg(long)]
    dataset: PathBuf,
    /// Checkpoint directory written every --save-every steps and at the end.
    #[arg(long)]
    out: PathBuf,
    /// Model shape: sim-tiny (towers 48 x 3, LLM 3 x 96, 28-pixel patches) or micro (the tests' size).
    #[arg(long, default_value = "sim-tiny")]
    preset: String,
    #[arg(long, default_value_t = 2000)]
    steps: usize,
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Peak learning rate (linear warmup, cosine decay to a tenth).
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 100)]
    warmup: usize,
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue from the model, optimizer moments and step count in --out.
    #[arg(long)]
    resume: bool,
    /// Stop at this step with a checkpoint (the schedule still spans --steps); --resume goes on.
    #[arg(long)]
    stop_at: Option<usize>,
    #[arg(long, default_value_t = 250)]
    save_every: usize,
    #[arg(long, default_value_t = 250)]
    eval_every: usize,
    /// Share of the episodes held out for the token-accuracy evaluation.
    #[arg(long, default_value_t = 0.05)]
    holdout: f64,
}

#[derive(clap::Args)]
struct BenchArgs {
    /// Checkpoint directory; without it, a random-weight checkpoint of --preset is written.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Random-weight preset: tiny (the fixtures' shape), mid (LLM 8 x 1024, two 4-layer
    /// towers), oft-mid (mid as OpenVLA-OFT: two cameras, proprio, L1 head) or
    /// openvla-7b-shape (OpenVLA-7B's shapes, bf16: ~15 GB on disk; run it with --quantize q4k).
    #[arg(long, default_value = "mid")]
    preset: String,
    #[arg(long)]
    unnorm_key: Option<String>,
    #[arg(long, default_value = "f32", value_parser = parse_dtype)]
    dtype: DType,
    /// Quantize the LLM's linear layers and lm_head as they load: q8_0 or q4k (f32 only;
    /// towers and projector stay in float). A `gvla quantize` checkpoint needs none.
    #[arg(long)]
    quantize: Option<LlmQuant>,
    #[arg(long, default_value_t = 60)]
    frames: usize,
    /// Modes to compare (full is the baseline of the ratios).
    #[arg(long, value_delimiter = ',', default_value = "full,vla_cache,gated")]
    modes: Vec<CacheMode>,
    #[command(flatten)]
    cache: CacheKnobs,
    /// After the timed episode, run this many more vla_cache/gated steps and compare RSS.
    #[arg(long, default_value_t = 0)]
    memory_steps: usize,
    /// Write the table as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Alternate every frame with the same checkpoint in PyTorch eager, run by this Python
    /// (a venv with torch, timm, transformers, safetensors), and print the ratio.
    #[arg(long)]
    peer: Option<PathBuf>,
    /// The peer script (default: tests/reference/torch_peer.py of this source tree).
    #[arg(long)]
    peer_script: Option<PathBuf>,
    /// With --quantize: first run full in float on the same frames and report each mode's
    /// token agreement with it.
    #[arg(long)]
    float_baseline: bool,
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
    /// Quantize the LLM's linear layers and lm_head as they load: q8_0 or q4k (f32 only;
    /// towers and projector stay in float). A `gvla quantize` checkpoint needs none.
    #[arg(long)]
    quantize: Option<LlmQuant>,
    /// Center-crop 0.9 of the image area before resizing (the LIBERO convention).
    #[arg(long)]
    center_crop: bool,
}

#[derive(clap::Args)]
struct CacheKnobs {
    /// θ_m: the gate drops the cache when the previous step's margin is below it
    /// (default 0.65; 0.50 for OpenVLA-OFT checkpoints).
    #[arg(long)]
    margin_threshold: Option<f32>,
    #[arg(long, default_value_t = 0.996)]
    similarity_threshold: f32,
    /// Static patches reused at most, per image (default 120; 150 for OpenVLA-OFT; both of
    /// 256 patches, scaled to the model's patch grid).
    #[arg(long)]
    max_reused_patches: Option<usize>,
    /// Task-relevant patches kept computed, per image (default 120; 100 for OpenVLA-OFT;
    /// scaled likewise).
    #[arg(long)]
    task_relevant_patches: Option<usize>,
    /// LLM layer whose attention ranks task relevance (default: 15/32 of the depth).
    #[arg(long)]
    attention_layer: Option<usize>,
    /// Comma-separated layers where reuse applies (default: [2,6,9,11]/32 of the depth).
    #[arg(long, value_delimiter = ',')]
    reuse_layers: Option<Vec<usize>>,
    #[arg(long, default_value_t = 0.55)]
    growth_smoothing: f32,
}

impl CacheKnobs {
    /// The knobs given, over the defaults of the model family and patch grid.
    fn config(&self, mode: CacheMode, oft: bool, patches_per_image: usize) -> CacheConfig {
        let defaults = CacheConfig::for_model(oft, patches_per_image);
        CacheConfig {
            mode,
            margin_threshold: self.margin_threshold.unwrap_or(defaults.margin_threshold),
            similarity_threshold: self.similarity_threshold,
            max_reused_patches: self
                .max_reused_patches
                .unwrap_or(defaults.max_reused_patches),
            task_relevant_patches: self
                .task_relevant_patches
                .unwrap_or(defaults.task_relevant_patches),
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
    /// full, vla_cache or gated.
    #[arg(long, default_value = "full")]
    mode: CacheMode,
    #[command(flatten)]
    cache: CacheKnobs,
    /// The task (default with the demo checkpoint: its demo instruction).
    #[arg(long)]
    instruction: Option<String>,
    /// OpenVLA-OFT: the wrist image of each frame, in order (repeat the flag).
    #[arg(long)]
    wrist: Vec<PathBuf>,
    /// OpenVLA-OFT: raw proprio of each frame as comma-separated numbers (repeat the flag,
    /// or give it once for every frame).
    #[arg(long, allow_hyphen_values = true)]
    proprio: Vec<String>,
    /// Consecutive frames of one episode (default with the demo checkpoint: its demo frames).
    images: Vec<PathBuf>,
}

#[derive(clap::Args)]
struct ReplayArgs {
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
    /// OpenVLA-OFT: the wrist camera's Image or CompressedImage topic.
    #[arg(long, default_value = "/camera/wrist/image_raw")]
    wrist_topic: String,
    /// OpenVLA-OFT: the sensor_msgs/JointState proprio topic (its `position`).
    #[arg(long, default_value = "/vla/proprio")]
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

fn load_engine(model: &ModelArgs, knobs: &CacheKnobs, mode: CacheMode) -> Result<Engine> {
    let dir = match &model.checkpoint {
        Some(dir) => dir.clone(),
        None => demo::checkpoint_dir()?,
    };
    let ckpt = Checkpoint::open(&dir)?;
    let patches = ckpt.config.vision_towers()?[0].num_patches();
    let cache = knobs.config(mode, ckpt.oft.is_some(), patches);
    let load = LoadOptions {
        dtype: model.dtype,
        quantize: model.quantize,
    };
    let vla = OpenVla::load(&ckpt, &load, &Device::Cpu)?;
    tracing::info!(checkpoint = %dir.display(), dtype = ?model.dtype, quantization = ?vla.quantization, "loaded");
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

/// What the benchmark asks of its random-weight checkpoints.
const BENCH_INSTRUCTION: &str = "Pick up the Red block and place it in the bowl";

fn read_image(path: &PathBuf) -> Result<RgbImage> {
    let img = image::open(path).with_context(|| format!("cannot read image {}", path.display()))?;
    Ok(img.to_rgb8())
}

fn predict(args: PredictArgs) -> Result<()> {
    // The embedded checkpoint's demo episode fills in what is not given.
    let demo = args.model.checkpoint.is_none().then(demo::episode);
    let instruction = match (&args.instruction, &demo) {
        (Some(text), _) => text.clone(),
        (None, Some(demo)) => demo.instruction.clone(),
        (None, None) => bail!("--instruction is required with --checkpoint"),
    };
    let frames = match (args.images.is_empty(), demo) {
        (false, _) => args
            .images
            .iter()
            .map(read_image)
            .collect::<Result<Vec<_>>>()?,
        (true, Some(demo)) => demo.frames,
        (true, None) => bail!("no IMAGE given"),
    };
    let mut engine = load_engine(&args.model, &args.cache, args.mode)?;
    let wrists = args
        .wrist
        .iter()
        .map(read_image)
        .collect::<Result<Vec<_>>>()?;
    let proprio = args
        .proprio
        .iter()
        .map(|csv| parse_numbers(csv))
        .collect::<Result<Vec<_>>>()?;
    if !wrists.is_empty() && wrists.len() != frames.len() {
        bail!(
            "{} --wrist images for {} frames",
            wrists.len(),
            frames.len()
        );
    }
    if proprio.len() > 1 && proprio.len() != frames.len() {
        bail!(
            "{} --proprio vectors for {} frames (give one, or one per frame)",
            proprio.len(),
            frames.len()
        );
    }
    for (i, frame) in frames.iter().enumerate() {
        let mut images = vec![frame.clone()];
        images.extend(wrists.get(i).cloned());
        let observation = Observation {
            images: &images,
            proprio: proprio.get(i).or(proprio.first()).map(Vec::as_slice),
        };
        let report = engine.step_observation(&observation, &instruction)?;
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}

fn parse_numbers(csv: &str) -> Result<Vec<f64>> {
    csv.split(',')
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .with_context(|| format!("--proprio: {v:?} is not a number"))
        })
        .collect()
}

fn bench(args: BenchArgs) -> Result<()> {
    let dir = match &args.checkpoint {
        Some(dir) => dir.clone(),
        None => {
            let preset = random_checkpoint::preset(&args.preset)?;
            // Named by preset and seed; bump the suffix when the generator changes.
            let dir =
                std::env::temp_dir().join(format!("gated-vla-bench-{}-seed42-v3", preset.name));
            if !dir.join("config.json").is_file() {
                tracing::info!(dir = %dir.display(), "writing a random-weight {} checkpoint", preset.name);
                random_checkpoint::write_random_checkpoint(&dir, preset, demo::TOKENIZER_JSON, 42)?;
            }
            dir
        }
    };
    let options = BenchOptions {
        frames: args.frames,
        modes: args.modes.clone(),
        cache: {
            let ckpt = Checkpoint::open(&dir)?;
            let patches = ckpt.config.vision_towers()?[0].num_patches();
            args.cache
                .config(CacheMode::Full, ckpt.oft.is_some(), patches)
        },
        load: LoadOptions {
            dtype: args.dtype,
            quantize: args.quantize,
        },
        float_baseline: args.float_baseline,
        unnorm_key: args.unnorm_key.clone(),
        instruction: BENCH_INSTRUCTION.to_string(),
        memory_steps: args.memory_steps,
        peer: args.peer.clone().map(|python| PeerOptions {
            python,
            script: args
                .peer_script
                .clone()
                .unwrap_or_else(gated_vla::bench::peer::default_script),
        }),
    };
    let report = gated_vla::bench::run(&dir, &options)?;
    print!("{}", gated_vla::bench::markdown(&report));
    if let Some(out) = &args.out {
        std::fs::write(out, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    Ok(())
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

fn replay(args: ReplayArgs) -> Result<()> {
    let mut engine = load_engine(&args.model, &args.cache, CacheMode::Full)?;
    let opts = gated_vla::replay::ReplayOptions {
        bag: args.bag,
        out: args.out,
        modes: args.modes,
        thresholds: args.thresholds,
        trace_threshold: args.trace_threshold,
        image_topic: args.image_topic,
        instruction_topic: args.instruction_topic,
        wrist_topic: args.wrist_topic,
        proprio_topic: args.proprio_topic,
        max_sync_skew: args.max_sync_skew,
        instruction: args.instruction,
        max_image_pixels: args.max_image_pixels,
        cache: args.cache.config(
            CacheMode::Full,
            engine.model().oft.is_some(),
            engine.model().num_patches(),
        ),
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

fn sim_demos(args: SimDemosArgs) -> Result<()> {
    use gated_vla::sim::dataset::{record_perturbed, DemoWriter};
    if !(0.0..=1.0).contains(&args.perturb) {
        anyhow::bail!(
            "--perturb is a share of steps, in [0, 1]; got {}",
            args.perturb
        );
    }
    let started = std::time::Instant::now();
    let mut writer = DemoWriter::create(&args.out)?;
    let bar = indicatif::ProgressBar::new((args.suites.len() * args.episodes) as u64);
    let mut failed = 0;
    for &suite in &args.suites {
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

fn random_checkpoint_cmd(args: RandomCheckpointArgs) -> Result<()> {
    let started = std::time::Instant::now();
    let preset = random_checkpoint::preset(&args.preset)?;
    random_checkpoint::write_random_checkpoint(&args.out, preset, demo::TOKENIZER_JSON, args.seed)?;
    eprintln!(
        "{}: random {} checkpoint in {:.1} s",
        args.out.display(),
        preset.name,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn quantize(args: QuantizeArgs) -> Result<()> {
    let started = std::time::Instant::now();
    let ckpt = Checkpoint::open(&args.checkpoint)?;
    let written =
        gated_vla::model::quant::write_quantized_checkpoint(&ckpt, &args.out, args.quant)?;
    eprintln!(
        "{}: {} tensors in {} blocks ({:.1} MB), {} tensors as they were ({:.1} MB), in {:.1} s",
        args.out.display(),
        written.quantized_tensors,
        args.quant,
        written.block_bytes as f64 / 1e6,
        written.float_tensors,
        written.float_bytes as f64 / 1e6,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn sim_render(args: SimRenderArgs) -> Result<()> {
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

fn sim_eval(args: Box<SimEvalArgs>) -> Result<()> {
    use gated_vla::sim::eval::{self, EvalOptions, Policy};
    use gated_vla::sim::ros::RosPolicy;
    let policy = if args.ros {
        "ros"
    } else {
        args.policy.as_str()
    };
    let mut engines = match policy {
        "expert" | "ros" => Vec::new(),
        "engine" => {
            let model = ModelArgs {
                checkpoint: args.checkpoint.clone(),
                unnorm_key: args.unnorm_key.clone(),
                dtype: args.dtype,
                quantize: args.quantize,
                center_crop: false,
            };
            (0..args.jobs)
                .map(|_| load_engine(&model, &args.cache, CacheMode::Full))
                .collect::<Result<Vec<_>>>()?
        }
        other => bail!("unknown --policy {other:?} (expected engine, ros or expert)"),
    };
    let mut node = match policy {
        "ros" => Some(RosPolicy::connect(
            &args.node,
            std::time::Duration::from_secs_f64(args.ros_timeout.max(0.1)),
        )?),
        _ => None,
    };
    let (oft, patches) = engines.first().map_or((false, 256), |e| {
        (e.model().oft.is_some(), e.model().num_patches())
    });
    let opts = EvalOptions {
        suites: args.suites,
        episodes: args.episodes,
        modes: args.modes,
        thresholds: args.thresholds,
        seed: args.seed,
        max_steps: args.max_steps,
        cache: args.cache.config(CacheMode::Full, oft, patches),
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

fn train(args: TrainArgs) -> Result<()> {
    let opts = gated_vla::train::TrainOptions {
        dataset: args.dataset,
        out: args.out,
        preset: args.preset,
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        warmup: args.warmup,
        weight_decay: args.weight_decay,
        seed: args.seed,
        resume: args.resume,
        stop_at: args.stop_at,
        save_every: args.save_every,
        eval_every: args.eval_every,
        holdout: args.holdout,
        ..Default::default()
    };
    let state = gated_vla::train::train(&opts)?;
    let last = state.log.last();
    eprintln!(
        "trained {} steps ({:.1} samples/s); last loss {:.4}, token accuracy {:.3}; held-out: {}",
        state.step,
        state.samples_per_s,
        last.map_or(f64::NAN, |l| l.loss),
        last.map_or(f64::NAN, |l| l.token_accuracy),
        state.eval.last().map_or("none".into(), |e| format!(
            "token accuracy {:.3}, action accuracy {:.3}",
            e.token_accuracy, e.action_accuracy
        ))
    );
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            // rustdds reports its own teardown (sim --ros) as errors.
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,ros2_client=warn,rustdds=off".into()),
        )
        .init();
    let cli = Cli::parse();
    if let Some(n) = cli.threads {
        if let Err(e) = gated_vla::threads::set_num_threads(n) {
            eprintln!("error: {}", one_line(&e));
            return ExitCode::FAILURE;
        }
    }
    let result = match cli.command {
        Command::Predict(args) => predict(args),
        Command::Bench(args) => bench(args),
        Command::Replay(args) => replay(args),
        Command::Sim(SimCommand::Demos(args)) => sim_demos(args),
        Command::Sim(SimCommand::Render(args)) => sim_render(args),
        Command::Sim(SimCommand::Eval(args)) => sim_eval(args),
        Command::Train(args) => train(args),
        Command::Quantize(args) => quantize(args),
        Command::RandomCheckpoint(args) => random_checkpoint_cmd(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}
