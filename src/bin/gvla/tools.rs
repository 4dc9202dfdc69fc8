//! `gvla bench`, `bench-frames`, `train`, `quantize` and `random-checkpoint`.

use std::path::PathBuf;

use anyhow::{Context, Result};

use super::common::{dtype_arg, CacheKnobs, LoadArgs};
use candle_core::DType;
use gated_vla::bench::{goldens, BenchOptions, PeerOptions};
use gated_vla::fixtures::random_checkpoint::{self, WeightStorage};
use gated_vla::model::{Checkpoint, LlmQuant};
use gated_vla::policy::CacheMode;
use gated_vla::runtime::embedded;
use gated_vla::runtime::ComputeDevice;

#[derive(clap::Args)]
pub struct CheckArgs {
    /// The fixtures directory (its OpenVLA fixtures and their PyTorch references).
    #[arg(long, default_value = "tests/fixtures")]
    fixtures: PathBuf,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: ComputeDevice,
    /// Comma-separated compute dtypes, each checked against its bounds.
    #[arg(long, value_delimiter = ',', default_value = "f32", value_parser = dtype_arg)]
    dtypes: Vec<DType>,
    /// Write the reports as JSON here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn check(args: CheckArgs) -> Result<()> {
    let reports = args
        .dtypes
        .iter()
        .map(|&dtype| goldens::check(&args.fixtures, args.device, dtype))
        .collect::<Result<Vec<_>>>()?;
    for report in &reports {
        println!("{}", goldens::markdown(report));
    }
    if let Some(out) = &args.out {
        std::fs::write(out, serde_json::to_string_pretty(&reports)?)
            .with_context(|| format!("cannot write {}", out.display()))?;
    }
    let failed: Vec<&str> = reports
        .iter()
        .filter(|r| !r.pass)
        .map(|r| r.dtype.as_str())
        .collect();
    anyhow::ensure!(failed.is_empty(), "goldens failed in {}", failed.join(", "));
    Ok(())
}

#[derive(clap::Args)]
pub struct BenchFramesArgs {
    /// Frames timed per pipeline, crop and size.
    #[arg(long, default_value_t = 200)]
    runs: usize,
}

#[derive(clap::Args)]
pub struct RandomCheckpointArgs {
    /// tiny, mid, oft-mid, openvla-7b-shape or openvla-oft-7b-shape (~15 GB of bf16 shards).
    #[arg(long)]
    preset: String,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 42)]
    seed: u64,
}

#[derive(clap::Args)]
pub struct QuantizeArgs {
    /// A float checkpoint directory (Hugging Face layout).
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// q8_0 (8.5 bits a weight; input widths a multiple of 32) or q4k (4.5 bits; of 256).
    #[arg(long = "type")]
    quant: LlmQuant,
}

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Dataset directory: demos.safetensors, episodes.json, dataset_statistics.json.
    #[arg(long)]
    dataset: PathBuf,
    /// The key of dataset_statistics.json to train on, kept as the checkpoint's norm_stats key
    /// (the node's unnorm_key); default: the file's only key.
    #[arg(long)]
    stats_key: Option<String>,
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
    /// Fine-tune: start from this trained checkpoint's weights and vocabulary (fresh optimizer
    /// moments, a schedule of --steps of its own); --out must be a new directory.
    #[arg(long, conflicts_with = "resume")]
    init_from: Option<PathBuf>,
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
    /// Augment with random square crops keeping this share of the area (OpenVLA's LIBERO
    /// fine-tunes: 0.9); held-out frames take the centre crop. Run the checkpoint with
    /// center_crop true.
    #[arg(long, value_parser = crop_area)]
    random_crop: Option<f32>,
    /// OpenVLA-OFT's architecture: parallel decoding of a chunk of this many actions
    /// (bidirectional, zeroed placeholders, its discrete head); writes oft_config.json.
    /// LIBERO's OFT runs 8 open loop
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=64))]
    oft_chunk: Option<u64>,
    /// With --oft-chunk: the dataset's proprio as a row after the patches (OFT's proprio projector)
    #[arg(long, requires = "oft_chunk")]
    proprio: bool,
}

fn crop_area(text: &str) -> Result<f32, String> {
    match text.parse::<f32>() {
        Ok(a) if a > 0.0 && a <= 1.0 => Ok(a),
        _ => Err(format!("{text:?}: the area kept, in (0, 1], e.g. 0.9")),
    }
}

#[derive(clap::Args)]
pub struct BenchArgs {
    /// Checkpoint directory; without it, a random-weight checkpoint of --preset is written.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Random-weight preset: tiny (the fixtures' shape), mid (LLM 8 x 1024, two 4-layer
    /// towers), oft-mid (mid as OpenVLA-OFT: two cameras, proprio, L1 head),
    /// openvla-7b-shape (OpenVLA-7B's shapes, bf16: ~15 GB on disk; on a CPU run it with
    /// --quantize q4k) or openvla-oft-7b-shape.
    #[arg(long, default_value = "mid")]
    preset: String,
    /// Where the preset's weights live: files (written once to the temp dir, then read) or
    /// in-memory (generated on the device as the model loads: no 15 GB file for a GPU run).
    #[arg(long, default_value = "files")]
    weights: BenchWeights,
    #[arg(long)]
    unnorm_key: Option<String>,
    #[command(flatten)]
    load: LoadArgs,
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
    /// Serve fleets of these sizes instead (e.g. 1,2,4): each robot its own engine and
    /// synthetic episode on one model, every step one batched forward, in the first of
    /// --modes; prints throughput and latency against the first size.
    #[arg(long, value_delimiter = ',')]
    robots: Vec<usize>,
}

/// What the benchmark asks of its random-weight checkpoints.
pub const BENCH_INSTRUCTION: &str = "Pick up the Red block and place it in the bowl";

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchWeights {
    Files,
    InMemory,
}

/// The seed of the bench's random weights.
const BENCH_SEED: u64 = 42;

/// The bench's checkpoint: the one given, or the preset's (its weights in files or generated).
fn bench_checkpoint(args: &BenchArgs) -> Result<Checkpoint> {
    if let Some(dir) = &args.checkpoint {
        anyhow::ensure!(
            args.weights == BenchWeights::Files,
            "--weights in-memory makes a preset's weights; it takes no --checkpoint"
        );
        return Checkpoint::open(dir);
    }
    let preset = random_checkpoint::preset(&args.preset)?;
    let (storage, tag) = match args.weights {
        BenchWeights::Files => (WeightStorage::Files, ""),
        BenchWeights::InMemory => (WeightStorage::InMemory, "-in-memory"),
    };
    // Named by preset and seed; bump the suffix when the generator changes.
    let dir = std::env::temp_dir().join(format!(
        "gated-vla-bench-{}-seed{BENCH_SEED}-v3{tag}",
        preset.name
    ));
    if !dir.join("config.json").is_file() {
        tracing::info!(dir = %dir.display(), "writing a random-weight {} checkpoint", preset.name);
        random_checkpoint::write_random_checkpoint(
            &dir,
            preset,
            embedded::TOKENIZER_JSON,
            BENCH_SEED,
            storage,
        )?;
    }
    match storage {
        WeightStorage::Files => Checkpoint::open(&dir),
        WeightStorage::InMemory => Checkpoint::open_with_generated_weights(
            &dir,
            Box::new(random_checkpoint::RandomWeights::new(preset, BENCH_SEED)?),
        ),
    }
}

pub fn bench(args: BenchArgs) -> Result<()> {
    let ckpt = bench_checkpoint(&args)?;
    let options = BenchOptions {
        frames: args.frames,
        modes: args.modes.clone(),
        cache: args.cache.overrides(None),
        load: args.load.options(),
        device: args.load.device,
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
    let json = if args.robots.is_empty() {
        let report = gated_vla::bench::run(ckpt, &options)?;
        print!("{}", gated_vla::bench::markdown(&report));
        serde_json::to_string_pretty(&report)?
    } else {
        let report = gated_vla::bench::fleet::run(&ckpt, &args.robots, &options)?;
        println!("CPU: {}", gated_vla::bench::rates::cpu_model());
        print!("{}", gated_vla::bench::fleet::markdown(&report));
        serde_json::to_string_pretty(&report)?
    };
    if let Some(out) = &args.out {
        std::fs::write(out, json).with_context(|| format!("cannot write {}", out.display()))?;
    }
    Ok(())
}

pub fn bench_frames(args: BenchFramesArgs) -> Result<()> {
    anyhow::ensure!(args.runs > 0, "--runs must be at least 1");
    let size = gated_vla::model::config::OPENVLA_IMAGE_SIZE as u32;
    let costs = gated_vla::bench::frames::run(args.runs, size)?;
    println!("CPU: {}", gated_vla::bench::rates::cpu_model());
    print!("{}", gated_vla::bench::frames::markdown(&costs));
    Ok(())
}

pub fn random_checkpoint_cmd(args: RandomCheckpointArgs) -> Result<()> {
    let started = std::time::Instant::now();
    let preset = random_checkpoint::preset(&args.preset)?;
    random_checkpoint::write_random_checkpoint(
        &args.out,
        preset,
        embedded::TOKENIZER_JSON,
        args.seed,
        WeightStorage::Files,
    )?;
    eprintln!(
        "{}: random {} checkpoint in {:.1} s",
        args.out.display(),
        preset.name,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

pub fn quantize(args: QuantizeArgs) -> Result<()> {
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

pub fn train(args: TrainArgs) -> Result<()> {
    let opts = gated_vla::train::TrainOptions {
        dataset: args.dataset,
        stats_key: args.stats_key,
        out: args.out,
        preset: args.preset,
        steps: args.steps,
        batch: args.batch,
        lr: args.lr,
        warmup: args.warmup,
        weight_decay: args.weight_decay,
        seed: args.seed,
        resume: args.resume,
        init_from: args.init_from,
        stop_at: args.stop_at,
        save_every: args.save_every,
        eval_every: args.eval_every,
        holdout: args.holdout,
        random_crop: args.random_crop,
        oft_chunk: args.oft_chunk.map(|k| k as usize),
        proprio: args.proprio,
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
