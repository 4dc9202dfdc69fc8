//! Training a small OpenVLA on the simulator's demos, written as a published checkpoint.
//!
//! Teacher forcing on `[BOS] + patches + prompt + 7 action tokens`, cross-entropy on the rows
//! that predict the action tokens (as OpenVLA's labels), AdamW with warmup and cosine decay.
//! Or OpenVLA-OFT's parallel decoding (`oft_chunk`): `[BOS] + patches (+ proprio) + prompt +
//! zeroed placeholders + stop`, bidirectional, a chunk of actions from one pass, its discrete
//! head (the same cross-entropy on every placeholder's row).

pub mod adamw;
pub mod data;
pub mod net;
mod samples;
pub mod vocab;
mod weights;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, D};
use candle_nn::{ParamsAdamW, VarMap};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::model::{OpenVlaConfig, PromptTokenizer};
use crate::synthetic::SplitMix;
use adamw::AdamW;
use data::{Dataset, ACTION_DIM};
use net::TrainModel;
pub use samples::ActionLayout;
use samples::{Crops, EpochOrder, Samples, Split};
use weights::{copy_trained, load_weights, save_weights};

const BINS: usize = 256;
/// Held-out frames evaluated at most (evenly spread), to bound the cost of an evaluation.
const MAX_EVAL_FRAMES: usize = 512;

#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub dataset: PathBuf,
    /// The dataset's statistics key (and the checkpoint's `norm_stats` key); `None`: its only one.
    pub stats_key: Option<String>,
    pub out: PathBuf,
    pub preset: String,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub warmup: usize,
    pub weight_decay: f64,
    pub max_grad_norm: f64,
    pub seed: u64,
    pub resume: bool,
    /// Start from this trained checkpoint's weights and vocabulary with fresh optimizer
    /// moments and a schedule of its own (fine-tuning; the moments of a published
    /// checkpoint are not kept with it).
    pub init_from: Option<PathBuf>,
    /// Stop at this step (with a checkpoint), as if interrupted: `resume` continues the same run.
    pub stop_at: Option<usize>,
    /// Write the checkpoint every this many steps (and at the end).
    pub save_every: usize,
    pub log_every: usize,
    pub eval_every: usize,
    /// Share of the episodes held out for evaluation.
    pub holdout: f64,
    /// Train on random square crops keeping this share of the area (OpenVLA's LIBERO
    /// fine-tunes: 0.9), evaluated on the centre crop; the node then runs with `center_crop`.
    pub random_crop: Option<f32>,
    /// OFT's parallel decoding of a chunk of this many actions (`None`: OpenVLA's
    /// autoregressive tokens); the checkpoint gets an `oft_config.json`.
    pub oft_chunk: Option<usize>,
    /// OFT: the dataset's proprio as a row after the patches (`proprio_projector.safetensors`).
    pub proprio: bool,
    pub progress: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            dataset: PathBuf::new(),
            stats_key: None,
            out: PathBuf::new(),
            preset: "sim-tiny".into(),
            steps: 2000,
            batch: 16,
            lr: 1e-3,
            warmup: 100,
            weight_decay: 0.01,
            max_grad_norm: 1.0,
            seed: 0,
            resume: false,
            init_from: None,
            stop_at: None,
            save_every: 250,
            log_every: 10,
            eval_every: 250,
            holdout: 0.05,
            random_crop: None,
            oft_chunk: None,
            proprio: false,
            progress: true,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LogEntry {
    pub step: usize,
    /// Mean over the steps since the previous entry.
    pub loss: f64,
    pub token_accuracy: f64,
    pub lr: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalEntry {
    pub step: usize,
    pub loss: f64,
    pub token_accuracy: f64,
    /// Share of held-out actions (7 tokens; a chunk has several a frame) all right.
    pub action_accuracy: f64,
    pub frames: usize,
}

/// `train_state.json`, and the body of `training_log.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TrainState {
    pub step: usize,
    /// Seconds spent training, over every run that led here.
    pub wall_s: f64,
    pub samples_per_s: f64,
    pub log: Vec<LogEntry>,
    pub eval: Vec<EvalEntry>,
}

#[derive(Serialize)]
struct TrainingLog<'a> {
    preset: &'a str,
    dataset: &'a Path,
    batch: usize,
    lr: f64,
    /// The random crops' area: such a checkpoint runs with `center_crop` true.
    random_crop: Option<f32>,
    train_frames: usize,
    eval_episodes: &'a [usize],
    #[serde(flatten)]
    state: &'a TrainState,
}

/// Mean cross-entropy and the number of right argmax tokens of one batch's logits.
fn loss_and_hits(logits: &Tensor, targets: &Tensor) -> Result<(Tensor, Vec<bool>)> {
    let loss = candle_nn::loss::cross_entropy(logits, targets)?;
    let predicted = logits.argmax(D::Minus1)?.to_vec1::<u32>()?;
    let hits = predicted
        .iter()
        .zip(targets.to_vec1::<u32>()?)
        .map(|(p, t)| *p == t)
        .collect();
    Ok((loss, hits))
}

fn learning_rate(opts: &TrainOptions, step: usize) -> f64 {
    if step < opts.warmup {
        return opts.lr * (step + 1) as f64 / opts.warmup as f64;
    }
    let span = opts.steps.saturating_sub(opts.warmup).max(1) as f64;
    let progress = ((step - opts.warmup) as f64 / span).min(1.0);
    let floor = 0.1 * opts.lr;
    floor + 0.5 * (opts.lr - floor) * (1.0 + (std::f64::consts::PI * progress).cos())
}

/// Step `step`'s crop shifts, drawn from the seed and the step (a resumed run draws the same).
fn crop_shifts(opts: &TrainOptions, step: usize) -> Crops {
    let mut rng = SplitMix::new(opts.seed ^ (step as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03));
    Crops::Shifted(
        (0..opts.batch)
            .map(|_| (rng.uniform(), rng.uniform()))
            .collect(),
    )
}

/// A permutation of `0..n` drawn from `seed`.
fn permutation(n: usize, seed: u64) -> Vec<usize> {
    let mut rng = SplitMix::new(seed);
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    order
}

/// The base vocabulary of the checkpoint in `out`, after checking that resuming on `dataset`
/// keeps what its weights were trained on: every instruction word a piece of its tokenizer,
/// and the same action normalization (else every action token would move).
fn resumable_vocabulary(out: &Path, dataset_dir: &Path, dataset: &Dataset) -> Result<usize> {
    let path = out.join("config.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let config = OpenVlaConfig::from_json(&text)
        .with_context(|| format!("cannot parse {}", path.display()))?;
    let key = &dataset.stats_key;
    let trained = &config
        .norm_stats
        .get(key)
        .with_context(|| format!("{}: config.json has no norm_stats.{key}", out.display()))?
        .action;
    let new = &dataset.stats;
    if (
        trained.q01.as_slice(),
        trained.q99.as_slice(),
        &trained.mask,
    ) != (new.q01.as_slice(), new.q99.as_slice(), &new.mask)
    {
        bail!(
            "cannot resume {} on {}: its action statistics (q01 {:?}, q99 {:?}) differ from \
             the checkpoint's (q01 {:?}, q99 {:?}), so every action token would change meaning",
            out.display(),
            dataset_dir.display(),
            new.q01,
            new.q99,
            trained.q01,
            trained.q99
        );
    }
    let instructions = dataset.episodes.iter().map(|e| e.instruction.as_str());
    if let Some(word) = vocab::missing_word(&out.join("tokenizer.json"), instructions)? {
        bail!(
            "cannot resume {} on {}: the word {word:?} is not in the checkpoint's vocabulary",
            out.display(),
            dataset_dir.display()
        );
    }
    Ok(config.base_vocab_size())
}

/// The checkpoint's tokenizer and config: kept from the checkpoint when resuming (its
/// embeddings and action bins belong to its ids), else built from the dataset.
fn write_vocabulary_and_config(
    opts: &TrainOptions,
    dataset: &Dataset,
    preset: &net::Preset,
    resuming: bool,
) -> Result<(OpenVlaConfig, usize)> {
    let base_vocab = if resuming {
        resumable_vocabulary(&opts.out, &opts.dataset, dataset)?
    } else {
        let built = vocab::build_tokenizer(
            dataset.episodes.iter().map(|e| e.instruction.as_str()),
            BINS,
        )?;
        std::fs::write(opts.out.join("tokenizer.json"), &built.json)?;
        built.base_vocab
    };
    let config = net::config_json(preset, base_vocab, &dataset.stats_key, &dataset.stats_json);
    let config_text = serde_json::to_string_pretty(&config)?;
    std::fs::write(opts.out.join("config.json"), &config_text)?;
    Ok((OpenVlaConfig::from_json(&config_text)?, base_vocab))
}

/// Loss and token hits since the last log entry.
#[derive(Default)]
struct Window {
    loss: f64,
    hits: usize,
    tokens: usize,
    steps: usize,
}

impl Window {
    fn add(&mut self, loss: f64, hits: &[bool]) {
        self.loss += loss;
        self.hits += hits.iter().filter(|&&x| x).count();
        self.tokens += hits.len();
        self.steps += 1;
    }

    fn take(&mut self, step: usize, lr: f64) -> LogEntry {
        let w = std::mem::take(self);
        LogEntry {
            step,
            loss: w.loss / w.steps as f64,
            token_accuracy: w.hits as f64 / w.tokens as f64,
            lr,
        }
    }
}

/// Held-out loss, token accuracy and whole-action accuracy.
fn evaluate(
    model: &TrainModel,
    samples: &Samples,
    frames: &[usize],
    batch: usize,
    step: usize,
) -> Result<Option<EvalEntry>> {
    if frames.is_empty() {
        return Ok(None);
    }
    let (mut loss, mut hits, mut all_right) = (0f64, 0usize, 0usize);
    let (mut tokens, mut actions) = (0usize, 0usize);
    for chunk in frames.chunks(batch.max(1)) {
        let batch = samples.batch(chunk, &Crops::Centre, &Device::Cpu)?;
        let (l, h) = loss_and_hits(&model.forward(&batch)?, &batch.targets)?;
        loss += l.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        hits += h.iter().filter(|&&x| x).count();
        tokens += h.len();
        for action in h.chunks(ACTION_DIM) {
            all_right += usize::from(action.iter().all(|&x| x));
            actions += 1;
        }
    }
    let n = frames.len();
    Ok(Some(EvalEntry {
        step,
        loss: loss / n as f64,
        token_accuracy: hits as f64 / tokens as f64,
        action_accuracy: all_right as f64 / actions as f64,
        frames: n,
    }))
}

/// The state to continue from: the saved one (weights and optimizer moments loaded), or a
/// fresh one.
fn start_state(
    opts: &TrainOptions,
    resuming: bool,
    varmap: &VarMap,
    optimizer: &mut AdamW,
) -> Result<TrainState> {
    let state_file = opts.out.join("train_state.json");
    if opts.init_from.is_some() {
        let fresh = load_weights(varmap, &opts.out)?;
        if !fresh.is_empty() {
            tracing::info!(
                "the trained checkpoint has no {}: it starts from its initialization",
                fresh.join(", ")
            );
        }
        tracing::info!("fine-tuning from the trained weights, optimizer moments fresh");
        return Ok(TrainState::default());
    }
    if !resuming {
        if opts.resume {
            // A resumable script passes --resume every time: its first run starts here.
            tracing::info!(
                "nothing to resume in {}: starting afresh",
                opts.out.display()
            );
        }
        return Ok(TrainState::default());
    }
    let state: TrainState = serde_json::from_str(&std::fs::read_to_string(&state_file)?)
        .with_context(|| format!("cannot parse {}", state_file.display()))?;
    let fresh = load_weights(varmap, &opts.out)?;
    if !fresh.is_empty() {
        bail!("{}: no {} to resume", opts.out.display(), fresh.join(", "));
    }
    optimizer.load(&opts.out.join("train_state.safetensors"), state.step)?;
    tracing::info!(step = state.step, "resumed");
    Ok(state)
}

/// Writes the weights, the optimizer's moments, train_state.json and training_log.json.
fn save(
    opts: &TrainOptions,
    preset: &str,
    split: &Split,
    varmap: &VarMap,
    optimizer: &AdamW,
    state: &TrainState,
) -> Result<()> {
    save_weights(varmap, &opts.out)?;
    optimizer.save(&opts.out.join("train_state.safetensors"))?;
    std::fs::write(
        opts.out.join("train_state.json"),
        serde_json::to_string_pretty(state)?,
    )?;
    let log = TrainingLog {
        preset,
        dataset: &opts.dataset,
        batch: opts.batch,
        lr: opts.lr,
        random_crop: opts.random_crop,
        train_frames: split.train_frames.len(),
        eval_episodes: &split.eval_episodes,
        state,
    };
    std::fs::write(
        opts.out.join("training_log.json"),
        serde_json::to_string_pretty(&log)?,
    )?;
    Ok(())
}

fn progress_bar(opts: &TrainOptions, at: usize) -> Result<ProgressBar> {
    let bar = if opts.progress {
        ProgressBar::new(opts.steps as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(ProgressStyle::with_template(
        "{bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]",
    )?);
    bar.set_position(at as u64);
    Ok(bar)
}

/// Trains (or resumes) and writes the checkpoint; returns the final state.
/// A held-out evaluation's line, above the progress bar (or in the log without a terminal).
fn say_eval(bar: &indicatif::ProgressBar, entry: &EvalEntry) {
    let line = format!(
        "step {}: held-out loss {:.3}, token accuracy {:.3}, action accuracy {:.3}",
        entry.step, entry.loss, entry.token_accuracy, entry.action_accuracy
    );
    // A hidden bar (no terminal) prints nothing: the log still gets the line.
    if bar.is_hidden() {
        tracing::info!("{line}");
    } else {
        bar.println(line);
    }
}

/// The sequence the options ask for, and the proprio's width; writes OFT's
/// `oft_config.json` (or removes a stale one).
fn action_layout(opts: &TrainOptions, dataset: &Dataset) -> Result<(ActionLayout, Option<usize>)> {
    let oft_file = opts.out.join("oft_config.json");
    let Some(chunk) = opts.oft_chunk else {
        if opts.proprio {
            bail!("proprio is an input of OFT's parallel decoding: give a chunk size too");
        }
        if oft_file.is_file() {
            std::fs::remove_file(&oft_file)?;
        }
        return Ok((ActionLayout::Autoregressive, None));
    };
    if chunk == 0 {
        bail!("an OFT chunk holds at least one action");
    }
    let proprio_dim = if opts.proprio {
        let p = dataset
            .proprio
            .as_ref()
            .with_context(|| format!("{} has no proprio to train on", opts.dataset.display()))?;
        Some(p.stats.q01.len())
    } else {
        None
    };
    let config = net::oft_config_json(chunk, proprio_dim);
    std::fs::write(&oft_file, serde_json::to_string_pretty(&config)?)?;
    let layout = ActionLayout::Parallel {
        chunk,
        proprio: opts.proprio,
    };
    Ok((layout, proprio_dim))
}

pub fn train(opts: &TrainOptions) -> Result<TrainState> {
    let device = Device::Cpu;
    let dataset = Dataset::open(&opts.dataset, opts.stats_key.as_deref())?;
    if dataset.is_empty() {
        bail!("{}: the dataset has no frames", opts.dataset.display());
    }
    let preset = net::preset(&opts.preset)?;
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let resuming = opts.resume && opts.out.join("train_state.json").is_file();
    if let Some(from) = &opts.init_from {
        copy_trained(from, &opts.out)?;
    }
    let keep_vocabulary = resuming || opts.init_from.is_some();
    let (config, base_vocab) =
        write_vocabulary_and_config(opts, &dataset, preset, keep_vocabulary)?;
    let tokenizer = PromptTokenizer::from_file(&opts.out.join("tokenizer.json"))?;
    let (layout, proprio_dim) = action_layout(opts, &dataset)?;
    let samples = Samples::new(
        &dataset,
        &tokenizer,
        base_vocab,
        &config,
        layout,
        opts.random_crop,
    )?;
    let split = Split::new(&dataset, opts.holdout, opts.seed);

    let varmap = VarMap::new();
    let model = TrainModel::new(&config, proprio_dim, &varmap, &device)?;
    net::initialize(&varmap, opts.seed)?;
    let params = ParamsAdamW {
        lr: opts.lr,
        weight_decay: opts.weight_decay,
        ..Default::default()
    };
    let mut optimizer = AdamW::new(&varmap, params)?;
    let mut state = start_state(opts, resuming, &varmap, &mut optimizer)?;
    let save = |state: &TrainState, optimizer: &AdamW| {
        save(opts, preset.name, &split, &varmap, optimizer, state)
    };

    let bar = progress_bar(opts, state.step)?;
    let run_start = Instant::now();
    // Wall time over every run of this training, resumed ones included.
    let wall_before = state.wall_s;
    let (mut train_time, mut run_samples) = (0f64, 0usize);
    let mut window = Window::default();
    let mut order = EpochOrder::new(opts.seed);
    let end = opts.stop_at.unwrap_or(opts.steps).min(opts.steps);
    while state.step < end {
        let step_start = Instant::now();
        let picks: Vec<usize> = (0..opts.batch)
            .map(|j| order.frame(&split.train_frames, state.step * opts.batch + j))
            .collect();
        let batch = samples.batch(&picks, &crop_shifts(opts, state.step), &device)?;
        let lr = learning_rate(opts, state.step);
        optimizer.params.lr = lr;
        let (loss, hits) = loss_and_hits(&model.forward(&batch)?, &batch.targets)?;
        let grads = loss.backward()?;
        optimizer.step(&grads, opts.max_grad_norm)?;
        let loss = loss.to_scalar::<f32>()? as f64;
        if !loss.is_finite() {
            bail!("the loss diverged at step {}", state.step);
        }
        state.step += 1;
        train_time += step_start.elapsed().as_secs_f64();
        run_samples += picks.len();
        window.add(loss, &hits);
        let done = state.step == end;
        let due = |every: usize| state.step.is_multiple_of(every.max(1)) || done;
        if due(opts.log_every) {
            state.log.push(window.take(state.step, lr));
        }
        bar.set_position(state.step as u64);
        bar.set_message(format!(
            "loss {loss:.3} {:.2} step/s",
            run_samples as f64 / opts.batch as f64 / train_time
        ));
        if due(opts.eval_every) {
            if let Some(entry) =
                evaluate(&model, &samples, &split.eval_frames, opts.batch, state.step)?
            {
                say_eval(&bar, &entry);
                state.eval.push(entry);
            }
        }
        if due(opts.save_every) {
            state.samples_per_s = run_samples as f64 / train_time;
            state.wall_s = wall_before + run_start.elapsed().as_secs_f64();
            save(&state, &optimizer)?;
        }
    }
    bar.finish();
    state.wall_s = wall_before + run_start.elapsed().as_secs_f64();
    if run_samples > 0 {
        state.samples_per_s = run_samples as f64 / train_time;
    }
    save(&state, &optimizer)?;
    Ok(state)
}
