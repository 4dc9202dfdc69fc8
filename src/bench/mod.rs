//! `gvla bench`: every mode on the same synthetic episode, interleaved frame by frame so that
//! the ratios to full are measured under the same machine load, and, with a PyTorch peer,
//! alternated with the same checkpoint in PyTorch eager.

pub mod fleet;
pub mod frames;
pub mod goldens;
pub mod peer;
pub mod rates;
mod table;

pub use table::markdown;

use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::Device;
use image::RgbImage;
use serde::Serialize;

use crate::model::checkpoint::WeightSource;
use crate::model::{Checkpoint, LlmQuant, LoadOptions, PromptTokenizer};
use crate::policy::engine::Observation;
use crate::policy::static_patches::static_patches;
use crate::policy::{CacheMode, CacheOverrides, Engine, StepReport};
use crate::preprocess::prepare_frame;
use crate::runtime::{ComputeDevice, EngineSpec};
use crate::synthetic::SyntheticEpisode;
use peer::{PeerModel, TorchPeer};
use rates::MachineRates;

/// The PyTorch peer to alternate with: its interpreter and script.
pub struct PeerOptions {
    pub python: PathBuf,
    pub script: PathBuf,
}

pub struct BenchOptions {
    pub frames: usize,
    pub modes: Vec<CacheMode>,
    /// The cache knobs set; the rest are the checkpoint family's defaults.
    pub cache: CacheOverrides,
    pub load: LoadOptions,
    pub device: ComputeDevice,
    /// With quantized weights: also run full in float, alternated on the same frames, and
    /// report each mode's token agreement with it.
    pub float_baseline: bool,
    pub unnorm_key: Option<String>,
    pub instruction: String,
    pub memory_steps: usize,
    pub peer: Option<PeerOptions>,
}

#[derive(Debug, Serialize)]
pub struct ModeResult {
    pub mode: CacheMode,
    pub steps: usize,
    pub median_step_ms: f64,
    pub median_vision_ms: f64,
    pub median_prefill_ms: f64,
    pub median_decode_ms: f64,
    pub median_selection_ms: f64,
    /// Selection (stages 1-3 and the gate) as a share of the median step.
    pub selection_share: f64,
    pub tflops: f64,
    pub tflops_complete: f64,
    pub gate_rate: f64,
    pub mean_reused_patches: f64,
    pub token_agreement_with_full: f64,
    /// Share of frames whose tokens equal float full's (a quantized run's baseline).
    pub token_agreement_with_float: Option<f64>,
    /// Share of action tokens equal to float full's, position by position.
    pub tokens_equal_to_float: Option<f64>,
    /// Ratios to full: times as the median of per-frame ratios, TFLOPs as ratios of means.
    pub step_time_ratio: f64,
    pub prefill_time_ratio: f64,
    pub tflops_ratio: f64,
    pub tflops_complete_ratio: f64,
}

#[derive(Debug, Serialize)]
pub struct MemoryCheck {
    pub steps: usize,
    pub rss_mb_after_10_percent: f64,
    pub rss_mb_at_end: f64,
    pub kv_store_mb: f64,
}

/// The peer's medians and ours over the same frames, alternated.
#[derive(Debug, Serialize)]
pub struct PeerResult {
    pub torch: String,
    pub threads: usize,
    pub median_step_ms: f64,
    pub median_vision_ms: f64,
    pub median_prefill_ms: f64,
    pub median_decode_ms: f64,
    /// Median over frames of our full step over the peer's step on the same frame.
    pub step_time_ratio: f64,
}

/// Full steps against the machine's own rates.
#[derive(Debug, Serialize)]
pub struct Bounds {
    pub prefill_rows: usize,
    pub prefill_gflop: f64,
    pub prefill_gflops: f64,
    /// Prefill GFLOP/s over the same-run GEMM rate at the prefill's shapes.
    pub prefill_share_of_gemm: f64,
    pub decode_ms_per_token: f64,
    pub decode_weight_mb: f64,
    /// Weights read per token over the measured bandwidth.
    pub decode_bound_ms: f64,
}

#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub checkpoint: String,
    /// `files`, or `in-memory` (generated on the device).
    pub weights: &'static str,
    pub device: String,
    pub dtype: String,
    /// The LLM's block format, if quantized.
    pub quantization: Option<LlmQuant>,
    pub threads: usize,
    /// The CPU's GEMM and memory rates (CPU runs only).
    pub rates: Option<MachineRates>,
    pub bounds: Option<Bounds>,
    pub peer: Option<PeerResult>,
    pub frames: usize,
    pub margin_threshold: f32,
    /// Share of patches whose cosine similarity to the previous frame is >= the threshold.
    pub mean_static_share: f64,
    pub modes: Vec<ModeResult>,
    /// Full in float beside quantized modes (`float_baseline`).
    pub float_full: Option<ModeResult>,
    /// Peak RSS from loading the engines on (the bench's own buffers before it left out).
    pub peak_rss_mb: f64,
    /// One engine's weights as loaded.
    pub weights_mb: f64,
    /// Engines loaded (one per mode), each with its own weights.
    pub engines: usize,
    pub memory: Option<MemoryCheck>,
}

/// A smooth 8-D joint trajectory for checkpoints that take proprio.
fn synthetic_proprio(t: usize) -> Vec<f64> {
    (0..8)
        .map(|j| (0.05 * t as f64 + j as f64).sin() * 0.5)
        .collect()
}

/// `VmRSS` and `VmHWM` of this process, in MB.
pub fn rss_mb() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|kb| kb.parse::<f64>().ok())
            .map_or(f64::NAN, |kb| kb / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values.get(values.len() / 2).copied().unwrap_or(f64::NAN)
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    sum / n.max(1) as f64
}

/// Restarts the peak-RSS count (`VmHWM`), so that it covers what follows only.
fn reset_peak_rss() {
    // Linux: writing 5 to clear_refs resets the high-water mark; elsewhere the peak stays whole.
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn bench_engine(
    ckpt: &Checkpoint,
    device: &Device,
    load: &LoadOptions,
    mode: CacheMode,
    options: &BenchOptions,
) -> Result<Engine> {
    let spec = EngineSpec {
        checkpoint: None,
        load: *load,
        device: options.device,
        cache: CacheOverrides {
            mode: Some(mode),
            ..options.cache.clone()
        },
        preprocessing: Default::default(),
        unnorm_key: options.unnorm_key.clone(),
    };
    spec.build_from(ckpt, device)
}

/// The bench's observations: a synthetic scene, OpenVLA-OFT's wrist view of its own moving
/// scene, and a smooth proprio trajectory.
struct BenchEpisode {
    scene: SyntheticEpisode,
    wrist: SyntheticEpisode,
}

impl BenchEpisode {
    fn new(frames: usize) -> Self {
        Self::with_seeds(frames, 7, 11)
    }

    fn with_seeds(frames: usize, scene: u64, wrist: u64) -> Self {
        Self {
            scene: SyntheticEpisode::new(320, 240, frames, scene),
            wrist: SyntheticEpisode::new(320, 240, frames, wrist),
        }
    }

    fn images(&self, t: usize) -> [RgbImage; 2] {
        [self.scene.frame(t), self.wrist.frame(t)]
    }

    fn step(&self, engine: &mut Engine, t: usize, instruction: &str) -> Result<StepReport> {
        let images = self.images(t);
        let proprio = synthetic_proprio(t);
        let observation = Observation {
            images: &images[..engine.images_per_observation()],
            proprio: engine.needs_proprio().then_some(proprio.as_slice()),
        };
        engine.step_observation(&observation, instruction)
    }
}

pub fn run(ckpt: Checkpoint, options: &BenchOptions) -> Result<BenchReport> {
    let full_index = options.modes.iter().position(|&m| m == CacheMode::Full);
    if options.peer.is_some() && full_index.is_none() {
        anyhow::bail!("--peer compares with full: add full to --modes");
    }
    let device = options.device.open()?;
    if options.float_baseline && ckpt.quantized_llm.is_some() {
        anyhow::bail!(
            "{} is quantized: the float baseline needs the float checkpoint (and --quantize)",
            ckpt.dir.display()
        );
    }
    let prompt_ids =
        PromptTokenizer::from_file(&ckpt.tokenizer_file)?.encode(&options.instruction)?;
    // OpenVLA's prompt: BOS, the patches, the rest of the text.
    let prefill_rows = ckpt.config.vision_towers()?[0].num_patches() + prompt_ids.len();
    let episode = BenchEpisode::new(options.frames);
    // The CPU's own GEMM and memory rates bound its steps; first, so that their buffers stay
    // out of the model's peak RSS. A GPU's are not measured here.
    let rates = options
        .device
        .is_cpu()
        .then(|| rates::measure(&ckpt.config.text_config, prefill_rows))
        .transpose()?;
    reset_peak_rss();
    let mut engines = options
        .modes
        .iter()
        .map(|&mode| bench_engine(&ckpt, &device, &options.load, mode, options))
        .collect::<Result<Vec<_>>>()?;
    let mut float_engine = (options.float_baseline && options.load.quantize.is_some())
        .then(|| {
            let load = LoadOptions::float(options.load.dtype);
            bench_engine(&ckpt, &device, &load, CacheMode::Full, options)
        })
        .transpose()?;
    let mut peer = spawn_peer(&ckpt, options, &engines[0], &prompt_ids)?;
    let timed = run_frames(
        &episode,
        &mut engines,
        float_engine.as_mut(),
        peer.as_mut(),
        options,
    )?;
    let float_tokens: Option<Vec<Vec<u32>>> = timed
        .float
        .as_ref()
        .map(|steps| steps.iter().map(|r| r.token_ids.clone()).collect());
    let full = full_index.map(|i| &timed.reports[i][..]);
    let summaries: Vec<ModeResult> = options
        .modes
        .iter()
        .zip(&timed.reports)
        .map(|(&mode, steps)| summarize(mode, steps, full, float_tokens.as_deref()))
        .collect();
    let peer = peer
        .take()
        .zip(full)
        .map(|(p, full)| peer_result(p.info.clone(), &timed.peer, full));
    let bounds = full_index
        .filter(|_| engines[0].model().oft.is_none())
        .zip(rates.as_ref())
        .map(|(i, rates)| model_bounds(&summaries[i], rates, &engines[i], prefill_rows, options));
    let memory = if options.memory_steps > 0 {
        let engine = engines.last_mut().context("no engine")?;
        Some(memory_check(engine, &episode.scene, options)?)
    } else {
        None
    };
    Ok(BenchReport {
        checkpoint: ckpt.dir.display().to_string(),
        weights: match ckpt.weights {
            WeightSource::Files(_) => "files",
            WeightSource::Generated(_) => "in-memory",
        },
        device: options.device.to_string(),
        dtype: format!("{:?}", options.load.dtype).to_lowercase(),
        quantization: engines[0].model().quantization,
        threads: candle_core::utils::get_num_threads(),
        rates,
        bounds,
        peer,
        frames: options.frames,
        margin_threshold: engines[0].cache_config().margin_threshold,
        mean_static_share: mean(timed.static_shares.into_iter()),
        modes: summaries,
        float_full: timed
            .float
            .as_ref()
            .map(|steps| summarize(CacheMode::Full, steps, full, float_tokens.as_deref())),
        peak_rss_mb: rss_mb().1,
        weights_mb: engines[0].model().weight_bytes as f64 / 1e6,
        engines: engines.len() + usize::from(timed.float.is_some()),
        memory,
    })
}

/// The PyTorch peer on the same checkpoint, device and dtype, if asked for.
fn spawn_peer(
    ckpt: &Checkpoint,
    options: &BenchOptions,
    engine: &Engine,
    prompt_ids: &[u32],
) -> Result<Option<TorchPeer>> {
    let Some(p) = &options.peer else {
        return Ok(None);
    };
    if engine.model().oft.is_some() {
        anyhow::bail!("the PyTorch peer runs OpenVLA checkpoints, not OpenVLA-OFT");
    }
    let model = PeerModel {
        checkpoint: &ckpt.dir,
        random_weights: matches!(ckpt.weights, WeightSource::Generated(_)),
        device: options.device,
        dtype: options.load.dtype,
    };
    let threads = candle_core::utils::get_num_threads();
    let peer = TorchPeer::spawn(
        &p.python,
        &p.script,
        &model,
        threads,
        prompt_ids,
        engine.action_dim(),
    )?;
    Ok(Some(peer))
}

/// Every engine's steps over the episode, frame by frame (so that they share the machine's
/// load), with the float baseline's and the peer's.
struct Timed {
    reports: Vec<Vec<StepReport>>,
    float: Option<Vec<StepReport>>,
    peer: Vec<peer::PeerStep>,
    /// Share of each frame's patches static against the frame before.
    static_shares: Vec<f64>,
}

fn run_frames(
    episode: &BenchEpisode,
    engines: &mut [Engine],
    mut float_engine: Option<&mut Engine>,
    mut peer: Option<&mut TorchPeer>,
    options: &BenchOptions,
) -> Result<Timed> {
    let progress = indicatif::ProgressBar::new((options.frames * engines.len()) as u64);
    let mut timed = Timed {
        reports: vec![Vec::new(); engines.len()],
        float: float_engine.as_ref().map(|_| Vec::new()),
        peer: Vec::new(),
        static_shares: Vec::new(),
    };
    let mut previous = None;
    for t in 0..options.frames {
        let prepared = prepare_frame(
            &episode.images(t)[0],
            engines[0].model().image_size(),
            Default::default(),
        )?;
        if let Some(prev) = &previous {
            timed
                .static_shares
                .push(static_share(prev, &prepared, &engines[0]));
        }
        previous = Some(prepared);
        for (engine, out) in engines.iter_mut().zip(timed.reports.iter_mut()) {
            out.push(episode.step(engine, t, &options.instruction)?);
            progress.inc(1);
        }
        if let (Some(engine), Some(steps)) = (float_engine.as_deref_mut(), &mut timed.float) {
            steps.push(episode.step(engine, t, &options.instruction)?);
        }
        if let Some(peer) = peer.as_deref_mut() {
            timed.peer.push(peer.step()?);
        }
    }
    progress.finish_and_clear();
    Ok(timed)
}

/// Share of a frame's patches whose similarity to the previous frame passes stage 1.
fn static_share(previous: &RgbImage, frame: &RgbImage, engine: &Engine) -> f64 {
    let model = engine.model();
    let similarity = engine.cache_config().similarity_threshold;
    let n = static_patches(previous, frame, model.patch_size(), similarity, usize::MAX).len();
    n as f64 / model.num_patches() as f64
}

/// The full steps' prefill and decode against the machine's rates, in the model's own
/// weight format (a `gvla quantize` checkpoint is quantized unasked).
fn model_bounds(
    full: &ModeResult,
    rates: &MachineRates,
    engine: &Engine,
    prefill_rows: usize,
    options: &BenchOptions,
) -> Bounds {
    let bytes_per_weight = engine
        .model()
        .quantization
        .map_or(options.load.dtype.size_in_bytes() as f64, |q| {
            q.bytes_per_weight()
        });
    bounds(
        full,
        rates,
        &engine.model().config.text_config,
        prefill_rows,
        engine.action_dim(),
        bytes_per_weight,
    )
}

fn peer_result(info: peer::PeerInfo, peer: &[peer::PeerStep], full: &[StepReport]) -> PeerResult {
    let med = |f: fn(&peer::PeerStep) -> f64| median(peer.iter().map(f).collect());
    PeerResult {
        torch: info.torch,
        threads: info.threads,
        median_step_ms: med(|s| s.step_ms),
        median_vision_ms: med(|s| s.vision_ms),
        median_prefill_ms: med(|s| s.prefill_ms),
        median_decode_ms: med(|s| s.decode_ms),
        step_time_ratio: median(
            full.iter()
                .zip(peer)
                .map(|(ours, theirs)| ours.latency_ms.total / theirs.step_ms)
                .collect(),
        ),
    }
}

fn bounds(
    full: &ModeResult,
    rates: &MachineRates,
    text: &crate::model::config::TextConfig,
    prefill_rows: usize,
    action_dim: usize,
    bytes_per_weight: f64,
) -> Bounds {
    let prefill_gflop = rates::prefill_flops(text, prefill_rows) / 1e9;
    let prefill_gflops = prefill_gflop / (full.median_prefill_ms / 1e3);
    let weight_bytes = rates::decode_weights(text) as f64 * bytes_per_weight;
    Bounds {
        prefill_rows,
        prefill_gflop,
        prefill_gflops,
        prefill_share_of_gemm: prefill_gflops / rates.gemm_gflops,
        decode_ms_per_token: full.median_decode_ms / action_dim.saturating_sub(1).max(1) as f64,
        decode_weight_mb: weight_bytes / 1e6,
        decode_bound_ms: weight_bytes / (rates.memory_gbs * 1e9) * 1e3,
    }
}

fn summarize(
    mode: CacheMode,
    steps: &[StepReport],
    full: Option<&[StepReport]>,
    float_tokens: Option<&[Vec<u32>]>,
) -> ModeResult {
    let step_ms = median(steps.iter().map(|r| r.latency_ms.total).collect());
    let vision_ms = median(steps.iter().map(|r| r.latency_ms.vision).collect());
    let prefill_ms = median(steps.iter().map(|r| r.latency_ms.prefill).collect());
    let decode_ms = median(steps.iter().map(|r| r.latency_ms.decode).collect());
    let selection_ms = median(steps.iter().map(|r| r.latency_ms.selection).collect());
    let tflops = mean(steps.iter().map(|r| r.tflops));
    let tflops_complete = mean(steps.iter().map(|r| r.tflops_complete));
    let ratio =
        |ours: f64, f: &dyn Fn(&[StepReport]) -> f64| full.map_or(f64::NAN, |full| ours / f(full));
    let agreement = full.map_or(f64::NAN, |full| {
        frames_agreeing(steps, full.iter().map(|r| r.token_ids.as_slice()))
    });
    ModeResult {
        mode,
        steps: steps.len(),
        median_step_ms: step_ms,
        median_vision_ms: vision_ms,
        median_prefill_ms: prefill_ms,
        median_decode_ms: decode_ms,
        median_selection_ms: selection_ms,
        selection_share: selection_ms / step_ms,
        tflops,
        tflops_complete,
        gate_rate: mean(steps.iter().map(|r| f64::from(u8::from(r.gate_fired)))),
        mean_reused_patches: mean(steps.iter().map(|r| r.reused_patches as f64)),
        token_agreement_with_full: agreement,
        token_agreement_with_float: float_tokens
            .map(|float| frames_agreeing(steps, float.iter().map(Vec::as_slice))),
        tokens_equal_to_float: float_tokens.map(|float| {
            mean(steps.iter().zip(float).flat_map(|(a, b)| {
                a.token_ids
                    .iter()
                    .zip(b)
                    .map(|(x, y)| f64::from(u8::from(x == y)))
            }))
        }),
        step_time_ratio: paired_ratio(steps, full, |r| r.latency_ms.total),
        prefill_time_ratio: paired_ratio(steps, full, |r| r.latency_ms.prefill),
        tflops_ratio: ratio(tflops, &|f| mean(f.iter().map(|r| r.tflops))),
        tflops_complete_ratio: ratio(tflops_complete, &|f| {
            mean(f.iter().map(|r| r.tflops_complete))
        }),
    }
}

/// Share of frames whose action tokens all equal the other run's on the same frame.
fn frames_agreeing<'a>(steps: &[StepReport], other: impl Iterator<Item = &'a [u32]>) -> f64 {
    mean(
        steps
            .iter()
            .zip(other)
            .map(|(a, b)| f64::from(u8::from(a.token_ids == b))),
    )
}

/// Median over frames of this mode's time over full's on the same frame: the modes ran
/// back to back on each frame, so load that comes and goes touches both sides of a ratio.
fn paired_ratio(
    steps: &[StepReport],
    full: Option<&[StepReport]>,
    time: impl Fn(&StepReport) -> f64,
) -> f64 {
    full.map_or(f64::NAN, |full| {
        median(
            steps
                .iter()
                .zip(full)
                .map(|(a, b)| time(a) / time(b))
                .collect(),
        )
    })
}

fn memory_check(
    engine: &mut Engine,
    episode: &SyntheticEpisode,
    options: &BenchOptions,
) -> Result<MemoryCheck> {
    let progress = indicatif::ProgressBar::new(options.memory_steps as u64);
    let mut early = f64::NAN;
    let images = engine.images_per_observation();
    for i in 0..options.memory_steps {
        let t = i % episode.frames;
        let observed = [episode.frame(t), episode.frame((t + 1) % episode.frames)];
        let proprio = synthetic_proprio(t);
        let observation = Observation {
            images: &observed[..images],
            proprio: engine.needs_proprio().then_some(proprio.as_slice()),
        };
        engine.step_observation(&observation, &options.instruction)?;
        if i + 1 == options.memory_steps / 10 {
            early = rss_mb().0;
        }
        progress.inc(1);
    }
    progress.finish_and_clear();
    Ok(MemoryCheck {
        steps: options.memory_steps,
        rss_mb_after_10_percent: early,
        rss_mb_at_end: rss_mb().0,
        kv_store_mb: engine.kv_store_bytes() as f64 / 1e6,
    })
}
