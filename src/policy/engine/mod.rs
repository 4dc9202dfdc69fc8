//! One control step: preprocess -> plan (stages 1-3 and the gate) -> partial prefill ->
//! greedy decode -> action, with the previous step's frame, margin and attention kept.

use std::ops::Range;
use std::sync::Arc;
use std::time::Instant;

mod forward;
mod plan;
mod report;

use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use image::RgbImage;

use super::cache_config::{CacheConfig, CacheMode, GateMode};
use super::flops::CostModel;
use super::gate::MarginGate;
use super::layer_schedule::{layer_entropies, reuse_proportions};
use super::patch_anchors::PatchAnchors;
use super::step_report::{CacheState, Latency, StepReport};
use super::task_relevance::relevance_scores;
use super::threshold::MarginHistory;
use crate::action::ActionDecoder;
use crate::kernels::native_device;
use crate::model::llama::LlamaOutput;
use crate::model::oft::OftConfig;
use crate::model::{Checkpoint, KvStore, OpenVla};
use crate::preprocess::{prepare_frame, Preprocessing};
use plan::{layer_positions, Plan};

/// What the policy sees at one control step.
pub struct Observation<'a> {
    /// The camera images, in the checkpoint's order (OFT: third-person, then wrist).
    pub images: &'a [RgbImage],
    /// Raw proprioception (OFT checkpoints that use it).
    pub proprio: Option<&'a [f64]>,
}

#[derive(Debug, Clone, Default)]
pub struct EngineConfig {
    pub cache: CacheConfig,
    pub preprocessing: Preprocessing,
    pub unnorm_key: Option<String>,
}

/// What the next step needs from this one.
struct PreviousStep {
    frames: Vec<RgbImage>,
    /// What each patch's K/V were computed from, and how long ago.
    anchors: PatchAnchors,
    margin: f32,
    /// Stage 2 input, per image: text-to-patch attention at the attention layer.
    relevance: Vec<Vec<f32>>,
    /// Stage 3 input: per-layer reuse proportions.
    reuse: Vec<f32>,
}

/// Where each kind of row sits in the LLM sequence.
#[derive(Debug, Clone, Copy)]
struct SequenceLayout {
    images: usize,
    patches_per_image: usize,
    /// First text row (after BOS, the patches and OFT's proprio row).
    text_start: usize,
    /// One past the last prompt row.
    prompt_end: usize,
    /// OFT's action placeholder rows, starting at `prompt_end`.
    action_rows: usize,
    /// Rows of the sequence the prefill computes.
    len: usize,
}

impl SequenceLayout {
    fn patch_position(&self, image: usize, patch: usize) -> usize {
        1 + image * self.patches_per_image + patch
    }

    fn patch_of(&self, position: usize) -> Option<(usize, usize)> {
        let p = position.checked_sub(1)?;
        (p < self.images * self.patches_per_image)
            .then(|| (p / self.patches_per_image, p % self.patches_per_image))
    }
}

struct Episode {
    index: u64,
    step: u64,
    instruction: String,
    input_sizes: Vec<(u32, u32)>,
    prompt_ids: Vec<u32>,
    layout: SequenceLayout,
    previous: Option<PreviousStep>,
}

/// One prefill and decode, and what they cost.
struct Pass {
    plan: Plan,
    layer_positions: Vec<Vec<u32>>,
    prefill: LlamaOutput,
    decoded: Decoded,
    margin: f32,
    /// The batch's prefill and decode, which this pass shared with `batch_size - 1` others.
    prefill_ms: f64,
    decode_ms: f64,
    batch_size: usize,
    finished: Instant,
}

/// A step preprocessed, waiting for its towers.
struct Prepared {
    start: Instant,
    t_pre: Instant,
    frames: Vec<RgbImage>,
    proprio: Option<Vec<f64>>,
    previous: Option<PreviousStep>,
    prompt_ids: Vec<u32>,
    layout: SequenceLayout,
}

/// Each robot's images through the towers and projector of the model they share: on a GPU
/// all in one batch (each robot's alone if the batch fails), per robot `[patches, hidden]` a
/// image. On the CPU the towers are compute-bound and a batch of frames only grows their
/// activations past the cache (measured slower), so each frame goes through alone, as a
/// lone robot's does.
fn embed_patches(batch: &[(&Engine, &[RgbImage])]) -> Vec<Result<Vec<Tensor>>> {
    let alone = |(engine, frames): &(&Engine, &[RgbImage])| -> Result<Vec<Tensor>> {
        let patches = frames
            .iter()
            .map(|f| engine.model.patch_embeddings(f))
            .collect::<Result<Vec<_>>>()?;
        // A GPU runs ahead of the host: each stage's time is taken once its work is done.
        engine.model.device().synchronize()?;
        Ok(patches)
    };
    let Some((first, _)) = batch.first() else {
        return Vec::new();
    };
    let shared = batch
        .iter()
        .all(|(e, _)| Arc::ptr_eq(&e.model, &first.model));
    if batch.len() < 2 || !shared || native_device(first.model.device()) {
        return batch.iter().map(alone).collect();
    }
    let frames: Vec<&RgbImage> = batch.iter().flat_map(|(_, f)| f.iter()).collect();
    let all = first.model.patch_embeddings_batch(&frames).and_then(|p| {
        first.model.device().synchronize()?;
        Ok(p)
    });
    match all {
        Ok(all) => {
            let mut all = all.into_iter();
            batch
                .iter()
                .map(|(_, f)| Ok(all.by_ref().take(f.len()).collect()))
                .collect()
        }
        Err(_) => batch.iter().map(alone).collect(),
    }
}

/// A step planned and embedded, waiting for its forward.
struct Begun {
    start: Instant,
    t_pre: Instant,
    /// The batch's towers and projector.
    towers: Range<Instant>,
    t_plan: Instant,
    prepared: Vec<RgbImage>,
    previous: Option<PreviousStep>,
    embeddings: Tensor,
    plan: Plan,
    layout: SequenceLayout,
    theta: f32,
}

/// One robot's step in a batch: its observation and instruction.
pub struct StepRequest<'a> {
    pub observation: Observation<'a>,
    pub instruction: &'a str,
}

/// Runs one control step for each robot, each on its own engine (its episode, K/V store,
/// gate and knobs), through one forward of the model they share: the prefills as one
/// packed pass, then one pass a token for every robot still decoding. A robot whose
/// input fails fails alone; if the batched forward fails, each robot's is run alone, so
/// only the robot it fails for fails. One report per robot, in order.
pub fn step_batch(batch: &mut [(&mut Engine, StepRequest)]) -> Vec<Result<StepReport>> {
    let mut prepared: Vec<Option<Prepared>> = Vec::with_capacity(batch.len());
    let mut failed: Vec<Option<anyhow::Error>> = Vec::with_capacity(batch.len());
    for (engine, req) in batch.iter_mut() {
        match engine.prepare(&req.observation, req.instruction) {
            Ok(p) => {
                prepared.push(Some(p));
                failed.push(None);
            }
            Err(e) => {
                prepared.push(None);
                failed.push(Some(e));
            }
        }
    }
    let towers: Vec<(&Engine, &[RgbImage])> = batch
        .iter()
        .zip(&prepared)
        .filter_map(|((engine, _), p)| p.as_ref().map(|p| (&**engine, p.frames.as_slice())))
        .collect();
    let t_towers = Instant::now();
    let mut patches = embed_patches(&towers).into_iter();
    let towers = t_towers..Instant::now();
    let mut begun: Vec<Option<Result<Begun>>> = batch
        .iter()
        .zip(prepared.into_iter().zip(failed))
        .map(
            |((engine, _), (prepared, failed))| match (prepared, failed) {
                (Some(prepared), _) => Some(
                    patches
                        .next()
                        .expect("patches for each prepared robot")
                        .and_then(|patches| engine.begin(prepared, patches, towers.clone())),
                ),
                (None, failed) => Some(Err(failed.expect("a robot not prepared failed"))),
            },
        )
        .collect();
    let ready: Vec<usize> = (0..batch.len())
        .filter(|&r| matches!(begun[r], Some(Ok(_))))
        .collect();
    let mut outcomes: Vec<Option<Result<Pass>>> = batch.iter().map(|_| None).collect();
    {
        let inputs: Vec<(&Engine, &Tensor, &Plan, SequenceLayout)> = ready
            .iter()
            .map(|&r| {
                let b = begun[r]
                    .as_ref()
                    .and_then(|b| b.as_ref().ok())
                    .expect("ready");
                (&*batch[r].0, &b.embeddings, &b.plan, b.layout)
            })
            .collect();
        match passes(&inputs) {
            Ok(done) => {
                for (&r, pass) in ready.iter().zip(done) {
                    outcomes[r] = Some(Ok(pass));
                }
            }
            Err(_) if inputs.len() > 1 => {
                for (&r, input) in ready.iter().zip(&inputs) {
                    let alone = passes(std::slice::from_ref(input));
                    outcomes[r] = Some(alone.and_then(|mut p| p.pop().context("no pass")));
                }
            }
            Err(e) => outcomes[ready[0]] = Some(Err(e)),
        }
    }
    batch
        .iter_mut()
        .zip(begun.iter_mut().zip(outcomes))
        .map(|((engine, _), (begun, outcome))| {
            let begun = begun.take().expect("each robot began")?;
            let pass = outcome.expect("each ready robot has a pass")?;
            engine.finish(begun, pass)
        })
        .collect()
}

/// Prefill and decode of each robot's plan, all in one batched forward of the model the
/// robots share.
fn passes(batch: &[(&Engine, &Tensor, &Plan, SequenceLayout)]) -> Result<Vec<Pass>> {
    let Some((first, ..)) = batch.first() else {
        return Ok(Vec::new());
    };
    if let Some((other, ..)) = batch
        .iter()
        .find(|(e, ..)| !Arc::ptr_eq(&e.model, &first.model))
    {
        bail!(
            "robots batched together must share one model ({} and {} differ)",
            first.model.config.text_config.hidden_size,
            other.model.config.text_config.hidden_size
        );
    }
    let t0 = Instant::now();
    let layer_positions: Vec<Vec<Vec<u32>>> = batch
        .iter()
        .map(|(_, _, plan, layout)| layer_positions(plan, layout.len))
        .collect();
    let inputs: Vec<forward::SequenceInput> = batch
        .iter()
        .zip(&layer_positions)
        .map(
            |((engine, embeddings, _, layout), positions)| forward::SequenceInput {
                engine,
                embeddings,
                layout: *layout,
                layer_positions: positions,
            },
        )
        .collect();
    let prefills = forward::prefill(&inputs)?;
    first.model.device().synchronize()?;
    let t1 = Instant::now();
    let decoded = forward::decode(&inputs, &prefills)?;
    let finished = Instant::now();
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    Ok(batch
        .iter()
        .zip(layer_positions)
        .zip(prefills.into_iter().zip(decoded))
        .map(|(((_, _, plan, _), layer_positions), (prefill, decoded))| {
            let margin =
                decoded.token_margins.iter().sum::<f32>() / decoded.token_margins.len() as f32;
            Pass {
                plan: (*plan).clone(),
                layer_positions,
                prefill,
                decoded,
                margin,
                prefill_ms: ms(t0, t1),
                decode_ms: ms(t1, finished),
                batch_size: batch.len(),
                finished,
            }
        })
        .collect())
}

/// Tokens, margins and hidden states of the action positions.
struct Decoded {
    token_ids: Vec<u32>,
    token_margins: Vec<f32>,
    /// OFT's L1 head output, normalized, one row per chunk step.
    regressed: Option<Vec<Vec<f32>>>,
}

pub struct Engine {
    model: Arc<OpenVla>,
    decoder: ActionDecoder,
    /// OFT's proprio normalization: q01, q99 and mask.
    proprio_stats: Option<(Vec<f64>, Vec<f64>, Vec<bool>)>,
    cost: CostModel,
    cache: CacheConfig,
    attention_layer: usize,
    reuse_layers: Vec<usize>,
    preprocessing: Preprocessing,
    store: Option<KvStore>,
    episode: Option<Episode>,
    episodes_started: u64,
    /// The margins the quantile θ_m follows.
    margins: MarginHistory,
    /// Full mode's last prepared frames (moved, not copied), for an overlay.
    last_frames: Option<Vec<RgbImage>>,
}

impl Engine {
    /// An engine on `model`; robots served together share one model (weights loaded once),
    /// each with its own engine.
    pub fn new(
        model: impl Into<Arc<OpenVla>>,
        ckpt: &Checkpoint,
        config: EngineConfig,
    ) -> Result<Self> {
        let model = model.into();
        let decoder = ActionDecoder::new(
            &model.config,
            &ckpt.norm_stats,
            config.unnorm_key.as_deref(),
        )?;
        let oft = model.oft.as_ref().map(|o| &o.config);
        let decoder = if oft.is_some() {
            decoder.with_oft_epsilon()
        } else {
            decoder
        };
        let proprio_stats = match oft {
            Some(cfg) if cfg.use_proprio => {
                let stats = ckpt.norm_stats[&decoder.unnorm_key]
                    .proprio
                    .as_ref()
                    .with_context(|| {
                        format!(
                            "norm_stats[{:?}] has no proprio statistics",
                            decoder.unnorm_key
                        )
                    })?;
                let mask = stats
                    .mask
                    .clone()
                    .unwrap_or_else(|| vec![true; stats.q01.len()]);
                if stats.q99.len() != stats.q01.len() || mask.len() != stats.q01.len() {
                    bail!(
                        "norm_stats[{:?}].proprio: q01, q99 and mask differ in length",
                        decoder.unnorm_key
                    );
                }
                Some((stats.q01.clone(), stats.q99.clone(), mask))
            }
            _ => None,
        };
        let cost = CostModel {
            text: model.config.text_config.clone(),
            towers: model.tower_configs().into_iter().cloned().collect(),
            projector_macs_per_row: model.projector_macs_per_row(),
            num_patches: model.num_patches() * oft.map_or(1, |o| o.num_images_in_input),
        };
        let mut engine = Self {
            model,
            decoder,
            proprio_stats,
            cost,
            cache: CacheConfig::default(),
            attention_layer: 0,
            reuse_layers: Vec::new(),
            preprocessing: config.preprocessing,
            store: None,
            episode: None,
            episodes_started: 0,
            margins: MarginHistory::default(),
            last_frames: None,
        };
        engine.set_cache_config(config.cache)?;
        Ok(engine)
    }

    pub fn model(&self) -> &OpenVla {
        &self.model
    }

    /// The model, for another robot's engine.
    pub fn shared_model(&self) -> Arc<OpenVla> {
        Arc::clone(&self.model)
    }

    pub fn preprocessing(&self) -> Preprocessing {
        self.preprocessing
    }

    pub fn cache_config(&self) -> &CacheConfig {
        &self.cache
    }

    pub fn attention_layer(&self) -> usize {
        self.attention_layer
    }

    pub fn reuse_layers(&self) -> &[usize] {
        &self.reuse_layers
    }

    pub fn kv_store_bytes(&self) -> usize {
        self.store.as_ref().map_or(0, KvStore::size_in_bytes)
    }

    fn oft(&self) -> Option<&OftConfig> {
        self.model.oft.as_ref().map(|o| &o.config)
    }

    /// Images per observation: 1 for OpenVLA, OFT's `num_images_in_input`.
    /// Action tokens decoded per step.
    pub fn action_dim(&self) -> usize {
        self.decoder.action_dim()
    }

    pub fn images_per_observation(&self) -> usize {
        self.oft().map_or(1, |o| o.num_images_in_input)
    }

    /// Whether each observation must carry proprio (OFT checkpoints that use it).
    pub fn needs_proprio(&self) -> bool {
        self.proprio_stats.is_some()
    }

    /// Validates and applies new knobs; they take effect from the next step on.
    pub fn set_cache_config(&mut self, cache: CacheConfig) -> Result<()> {
        let layers = cache.validate(self.model.config.text_config.num_hidden_layers)?;
        // A mode without a cache leaves nothing the next cached step could trust.
        if cache.mode == CacheMode::Full {
            if let Some(ep) = self.episode.as_mut() {
                ep.previous = None;
            }
        }
        self.attention_layer = layers.attention_layer;
        self.reuse_layers = layers.reuse_layers;
        self.cache = cache;
        Ok(())
    }

    /// Starts a new episode at the next step: cold cache, step 0.
    pub fn reset(&mut self) {
        self.episode = None;
    }

    /// Forgets every episode and margin: the next step starts episode 0 (a replay run, from
    /// the top).
    pub fn restart(&mut self) {
        self.episode = None;
        self.episodes_started = 0;
        self.margins.clear();
    }

    /// Runs one control step of a single-camera policy.
    pub fn step(&mut self, frame: &RgbImage, instruction: &str) -> Result<StepReport> {
        let observation = Observation {
            images: std::slice::from_ref(frame),
            proprio: None,
        };
        self.step_observation(&observation, instruction)
    }

    /// Runs one control step on an observation of the current episode.
    pub fn step_observation(
        &mut self,
        observation: &Observation,
        instruction: &str,
    ) -> Result<StepReport> {
        let request = StepRequest {
            observation: Observation {
                images: observation.images,
                proprio: observation.proprio,
            },
            instruction,
        };
        let mut reports = step_batch(&mut [(self, request)]);
        reports.pop().context("no report")?
    }

    /// A step up to its towers: the episode and preprocessing.
    fn prepare(&mut self, observation: &Observation, instruction: &str) -> Result<Prepared> {
        let start = Instant::now();
        self.last_frames = None;
        self.check_observation(observation)?;
        let sizes = observation
            .images
            .iter()
            .map(RgbImage::dimensions)
            .collect();
        self.ensure_episode(instruction, sizes)?;
        let size = self.model.image_size();
        let frames = observation
            .images
            .iter()
            .map(|img| prepare_frame(img, size, self.preprocessing))
            .collect::<Result<Vec<_>>>()?;
        let ep = self.episode.as_mut().context("no episode")?;
        Ok(Prepared {
            start,
            t_pre: Instant::now(),
            frames,
            proprio: observation.proprio.map(<[f64]>::to_vec),
            // Taken now: if anything below fails, the next step starts cold rather than
            // trust a half-written K/V store.
            previous: ep.previous.take(),
            prompt_ids: ep.prompt_ids.clone(),
            layout: ep.layout,
        })
    }

    /// A step from its images' patch embeddings (made over `towers`, with the batch's other
    /// robots') to its plan.
    fn begin(
        &self,
        prepared: Prepared,
        patches: Vec<Tensor>,
        towers: Range<Instant>,
    ) -> Result<Begun> {
        let Prepared {
            start,
            t_pre,
            frames,
            proprio,
            previous,
            prompt_ids,
            layout,
        } = prepared;
        let embeddings =
            self.sequence_embeddings(patches, proprio.as_deref(), &prompt_ids, &layout)?;
        let theta = self.margins.threshold(&self.cache);
        let plan = self.plan(&frames, previous.as_ref(), &layout, theta);
        Ok(Begun {
            start,
            t_pre,
            towers,
            t_plan: Instant::now(),
            prepared: frames,
            previous,
            embeddings,
            plan,
            layout,
            theta,
        })
    }

    /// A step after its forward: verify mode's full pass, the gate's memory, what the next
    /// step needs, and the report.
    fn finish(&mut self, begun: Begun, mut pass: Pass) -> Result<StepReport> {
        let Begun {
            start,
            t_pre,
            towers,
            t_plan,
            prepared,
            previous,
            embeddings,
            layout,
            theta,
            ..
        } = begun;
        let mut first_pass = None;
        if self.verifies(&pass, theta) {
            // Verify mode: this cached step's own margin is below θ_m, so it runs again in
            // full, alone, before anything is published; its K/V refresh the cache.
            let full = self.full_plan(CacheState::Invalidated, true);
            let mut again = passes(&[(&*self, &embeddings, &full, layout)])?;
            let again = again.pop().context("no pass")?;
            first_pass = Some(std::mem::replace(&mut pass, again));
        }
        let t_decode = Instant::now();
        self.margins.observe(pass.margin, self.cache.margin_window);
        if self.cache.mode != CacheMode::Full {
            let anchors = self.anchors_after(previous, &prepared, &pass.plan, &layout);
            let next = self.summarize(prepared, anchors, pass.margin, &pass.prefill, &layout)?;
            self.episode.as_mut().context("no episode")?.previous = Some(next);
        } else {
            self.last_frames = Some(prepared);
        }
        let t_summary = Instant::now();
        let mut report = self.report(&pass, &layout, theta);
        if let Some(first) = &first_pass {
            self.add_verified_pass(&mut report, first, &layout);
        }
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let forward_ms = pass.prefill_ms + pass.decode_ms;
        report.latency_ms = Latency {
            queue: 0.0,
            preprocess: ms(start, t_pre),
            vision: ms(towers.start, towers.end),
            selection: ms(towers.end, t_plan) + ms(t_decode, t_summary),
            prefill: pass.prefill_ms + first_pass.as_ref().map_or(0.0, |p| p.prefill_ms),
            decode: pass.decode_ms + first_pass.as_ref().map_or(0.0, |p| p.decode_ms),
            // The batch's other robots ran their towers between this one's and the forward.
            total: ms(start, t_plan) + forward_ms + ms(pass.finished, Instant::now()),
        };
        report.batch_size = pass.batch_size;
        self.episode.as_mut().context("no episode")?.step += 1;
        Ok(report)
    }

    /// Whether verify mode recomputes this pass: a cached step less confident than θ_m.
    fn verifies(&self, pass: &Pass, theta: f32) -> bool {
        self.cache.mode == CacheMode::Gated
            && self.cache.gate_mode == GateMode::Verify
            && pass.plan.cache_state == CacheState::Reused
            && MarginGate { threshold: theta }.fires(pass.margin)
    }

    fn check_observation(&self, observation: &Observation) -> Result<()> {
        let images = self.images_per_observation();
        if observation.images.len() != images {
            bail!(
                "this checkpoint takes {images} image(s) per step, got {}",
                observation.images.len()
            );
        }
        if let Some((q01, _, _)) = &self.proprio_stats {
            match observation.proprio {
                Some(p) if p.len() == q01.len() => {}
                Some(p) => bail!(
                    "proprio has {} values, the checkpoint expects {}",
                    p.len(),
                    q01.len()
                ),
                None => bail!(
                    "this checkpoint needs a proprio vector of {} values",
                    q01.len()
                ),
            }
        }
        Ok(())
    }

    fn ensure_episode(&mut self, instruction: &str, input_sizes: Vec<(u32, u32)>) -> Result<()> {
        let same = self
            .episode
            .as_ref()
            .is_some_and(|ep| ep.instruction == instruction && ep.input_sizes == input_sizes);
        if same {
            return Ok(());
        }
        let prompt_ids = self.model.tokenizer.encode(instruction)?;
        let images = self.images_per_observation();
        let patches = self.model.num_patches();
        let text_start = 1 + images * patches + usize::from(self.proprio_stats.is_some());
        let prompt_end = text_start + prompt_ids.len() - 1;
        let action_rows = self.oft().map_or(0, OftConfig::action_positions);
        // OFT adds its placeholders and a stop token; OpenVLA decodes its tokens after the prompt.
        let len = prompt_end + if action_rows > 0 { action_rows + 1 } else { 0 };
        let layout = SequenceLayout {
            images,
            patches_per_image: patches,
            text_start,
            prompt_end,
            action_rows,
            len,
        };
        let capacity = len
            + if action_rows > 0 {
                0
            } else {
                self.decoder.action_dim()
            };
        if self.store.as_ref().is_none_or(|s| s.capacity() < capacity) {
            let cfg = &self.model.config.text_config;
            self.store = Some(KvStore::new(
                cfg,
                capacity,
                self.model.dtype(),
                self.model.device(),
            )?);
        }
        self.episodes_started += 1;
        if self.cache.margin_window_per_episode {
            self.margins.clear();
        }
        self.episode = Some(Episode {
            index: self.episodes_started - 1,
            step: 0,
            instruction: instruction.to_string(),
            input_sizes,
            prompt_ids,
            layout,
            previous: None,
        });
        Ok(())
    }

    /// Each patch's anchor and age once this step's plan ran: the patches it reused at some
    /// layer keep theirs.
    fn anchors_after(
        &self,
        previous: Option<PreviousStep>,
        frames: &[RgbImage],
        plan: &Plan,
        layout: &SequenceLayout,
    ) -> PatchAnchors {
        let Some(previous) = previous else {
            return PatchAnchors::fresh(frames, self.model.patch_size());
        };
        let mut reused = vec![Vec::new(); frames.len()];
        for (image, patch) in plan.reused.iter().filter_map(|&p| layout.patch_of(p)) {
            reused[image].push(patch);
        }
        previous.anchors.advance(frames, &reused)
    }

    /// Keeps what stages 1-3 of the next step need.
    fn summarize(
        &self,
        frames: Vec<RgbImage>,
        anchors: PatchAnchors,
        margin: f32,
        prefill: &LlamaOutput,
        layout: &SequenceLayout,
    ) -> Result<PreviousStep> {
        let attention = prefill
            .attention
            .get(self.attention_layer)
            .context("the prefill returned no attention")?;
        let relevance = (0..layout.images)
            .map(|image| {
                relevance_scores(
                    attention,
                    layout.patch_position(image, 0),
                    layout.patches_per_image,
                    layout.text_start..layout.prompt_end,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let entropies = layer_entropies(&prefill.attention)?;
        Ok(PreviousStep {
            frames,
            anchors,
            margin,
            relevance,
            reuse: reuse_proportions(&entropies, self.cache.growth_smoothing),
        })
    }
}
