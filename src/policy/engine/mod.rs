//! One control step: preprocess -> plan (stages 1-3 and the gate) -> partial prefill ->
//! greedy decode -> action, with the previous step's frame, margin and attention kept.

use std::sync::Arc;
use std::time::Instant;

mod batch;
mod forward;
mod plan;
mod report;

use anyhow::{bail, Context, Result};
use image::RgbImage;

use super::cache_config::{CacheConfig, CacheMode};
use super::flops::CostModel;
use super::layer_schedule::{layer_entropies, reuse_proportions};
use super::patch_anchors::PatchAnchors;
use super::step_report::StepReport;
use super::task_relevance::relevance_scores;
use super::threshold::MarginHistory;
use crate::action::ActionDecoder;
use crate::model::llama::LlamaOutput;
use crate::model::oft::OftConfig;
use crate::model::{Checkpoint, KvStore, OpenVla};
use crate::preprocess::Preprocessing;
pub use batch::{step_batch, StepRequest};
use plan::Plan;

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

    /// Action tokens decoded per step.
    pub fn action_dim(&self) -> usize {
        self.decoder.action_dim()
    }

    /// Images per observation: 1 for OpenVLA, OFT's `num_images_in_input`.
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
