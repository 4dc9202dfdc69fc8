//! One control step: preprocess -> plan (stages 1-3 and the gate) -> partial prefill ->
//! greedy decode -> action, with the previous step's frame, margin and attention kept.

use std::time::Instant;

use anyhow::{bail, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::flops::CostModel;
use super::gate::MarginGate;
use super::layer_schedule::{
    default_attention_layer, default_reuse_layers, dropped_per_layer, layer_entropies,
    reuse_proportions,
};
use super::static_patches::static_patches;
use super::task_relevance::{relevance_scores, task_relevant_patches};
use crate::action::ActionDecoder;
use crate::model::llama::{argmax, top2_margin, LlamaOutput};
use crate::model::{Checkpoint, KvStore, LlamaPass, OpenVla};
use crate::preprocess::prepare_frame;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CacheMode {
    /// Every step computes every token.
    Full,
    /// VLA-Cache: reuse whenever the previous step left a cache.
    VlaCache,
    /// VLA-Cache, but the margin gate drops the cache when confidence falls below θ_m.
    Gated,
}

impl CacheMode {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Full => "full",
            Self::VlaCache => "vla_cache",
            Self::Gated => "gated",
        }
    }
}

impl std::str::FromStr for CacheMode {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "full" => Ok(Self::Full),
            "vla_cache" => Ok(Self::VlaCache),
            "gated" => Ok(Self::Gated),
            other => bail!("unknown cache mode {other:?} (expected full, vla_cache or gated)"),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CacheState {
    /// First step of an episode: nothing to reuse.
    Cold,
    /// The previous step's K/V were consulted (`reused_patches` may be 0).
    Reused,
    /// The gate fired: the cache was dropped and this step ran in full.
    Invalidated,
    /// Full mode: no cache is kept.
    Disabled,
}

/// The knobs of VLA-Cache and the gate; `None` layers take the depth-scaled defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct CacheConfig {
    pub mode: CacheMode,
    pub margin_threshold: f32,
    pub similarity_threshold: f32,
    pub max_reused_patches: usize,
    pub task_relevant_patches: usize,
    pub attention_layer: Option<usize>,
    pub reuse_layers: Option<Vec<usize>>,
    pub growth_smoothing: f32,
}

impl Default for CacheConfig {
    fn default() -> Self {
        Self {
            mode: CacheMode::Gated,
            margin_threshold: 0.65,
            similarity_threshold: 0.996,
            max_reused_patches: 120,
            task_relevant_patches: 120,
            attention_layer: None,
            reuse_layers: None,
            growth_smoothing: 0.55,
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct EngineConfig {
    pub cache: CacheConfig,
    pub center_crop: bool,
    pub unnorm_key: Option<String>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct Latency {
    pub preprocess: f64,
    pub vision: f64,
    pub selection: f64,
    pub prefill: f64,
    pub decode: f64,
    pub total: f64,
}

/// What one step did and cost; the same record feeds `gvla predict`, the node and replay.
#[derive(Debug, Clone, Serialize)]
pub struct StepReport {
    pub episode: u64,
    pub step: u64,
    pub token_ids: Vec<u32>,
    pub action: Vec<f64>,
    pub margin: f32,
    pub token_margins: Vec<f32>,
    pub margin_threshold: f32,
    pub mode: CacheMode,
    pub gate_fired: bool,
    pub cache_state: CacheState,
    pub static_patches: usize,
    pub task_relevant_patches: usize,
    pub reused_patches: usize,
    /// Row-major indices of the reused patches (those dropped at the last reuse layer).
    pub reused_patch_ids: Vec<usize>,
    /// Share of the image patches not computed at each LLM layer.
    pub layer_reuse: Vec<f32>,
    /// VLA-Cache convention (LLM prefill), this step and a full step.
    pub tflops: f64,
    pub tflops_full: f64,
    /// Everything the step runs, this step and a full step.
    pub tflops_complete: f64,
    pub tflops_complete_full: f64,
    /// Milliseconds.
    pub latency_ms: Latency,
}

/// What the next step needs from this one.
struct PreviousStep {
    frame: RgbImage,
    margin: f32,
    /// Stage 2 input: text-to-patch attention at the attention layer.
    relevance: Vec<f32>,
    /// Stage 3 input: per-layer reuse proportions.
    reuse: Vec<f32>,
}

struct Episode {
    index: u64,
    step: u64,
    instruction: String,
    input_size: (u32, u32),
    prompt_ids: Vec<u32>,
    previous: Option<PreviousStep>,
}

/// The reuse decision for one step.
struct Plan {
    cache_state: CacheState,
    gate_fired: bool,
    static_patches: usize,
    task_relevant_patches: usize,
    /// Patches (ascending) not computed at each layer.
    dropped: Vec<Vec<usize>>,
}

pub struct Engine {
    model: OpenVla,
    decoder: ActionDecoder,
    cost: CostModel,
    cache: CacheConfig,
    attention_layer: usize,
    reuse_layers: Vec<usize>,
    center_crop: bool,
    store: Option<KvStore>,
    episode: Option<Episode>,
    episodes_started: u64,
}

impl Engine {
    pub fn new(model: OpenVla, ckpt: &Checkpoint, config: EngineConfig) -> Result<Self> {
        let decoder = ActionDecoder::new(
            &model.config,
            &ckpt.norm_stats,
            config.unnorm_key.as_deref(),
        )?;
        let cost = CostModel {
            text: model.config.text_config.clone(),
            towers: model.tower_configs().into_iter().cloned().collect(),
            projector_macs_per_row: model.projector_macs_per_row(),
            num_patches: model.num_patches(),
        };
        let mut engine = Self {
            model,
            decoder,
            cost,
            cache: CacheConfig::default(),
            attention_layer: 0,
            reuse_layers: Vec::new(),
            center_crop: config.center_crop,
            store: None,
            episode: None,
            episodes_started: 0,
        };
        engine.set_cache_config(config.cache)?;
        Ok(engine)
    }

    pub fn model(&self) -> &OpenVla {
        &self.model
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

    /// Validates and applies new knobs; they take effect from the next step on.
    pub fn set_cache_config(&mut self, cache: CacheConfig) -> Result<()> {
        let depth = self.model.config.text_config.num_hidden_layers;
        let attention_layer = cache
            .attention_layer
            .unwrap_or_else(|| default_attention_layer(depth));
        let reuse_layers = cache
            .reuse_layers
            .clone()
            .unwrap_or_else(|| default_reuse_layers(depth));
        if attention_layer >= depth {
            bail!("attention_layer {attention_layer} is not a layer of this {depth}-layer LLM");
        }
        if let Some(&bad) = reuse_layers.iter().find(|&&l| l == 0 || l >= depth) {
            bail!("reuse layer {bad} is outside 1..{depth}");
        }
        if !(0.0..=1.0).contains(&cache.similarity_threshold) {
            bail!(
                "similarity_threshold {} is outside [0, 1]",
                cache.similarity_threshold
            );
        }
        if !(0.0..=1.0).contains(&cache.growth_smoothing) {
            bail!(
                "growth_smoothing {} is outside [0, 1]",
                cache.growth_smoothing
            );
        }
        if !cache.margin_threshold.is_finite() || cache.margin_threshold < 0.0 {
            bail!(
                "margin_threshold {} must be a finite number >= 0",
                cache.margin_threshold
            );
        }
        // A mode without a cache leaves nothing the next cached step could trust.
        if cache.mode == CacheMode::Full {
            if let Some(ep) = self.episode.as_mut() {
                ep.previous = None;
            }
        }
        self.attention_layer = attention_layer;
        self.reuse_layers = reuse_layers;
        self.cache = cache;
        Ok(())
    }

    /// Starts a new episode at the next step: cold cache, step 0.
    pub fn reset(&mut self) {
        self.episode = None;
    }

    /// Runs one control step on a frame of the current episode.
    pub fn step(&mut self, frame: &RgbImage, instruction: &str) -> Result<StepReport> {
        let start = Instant::now();
        self.ensure_episode(instruction, frame.dimensions())?;
        let size = self.model.image_size();
        let prepared = prepare_frame(frame, size, self.center_crop)?;
        let t_pre = Instant::now();
        let ep = self.episode.as_mut().context("no episode")?;
        // Taken now: if anything below fails, the next step starts cold rather than trust a
        // half-written K/V store.
        let previous = ep.previous.take();
        let prompt_ids = ep.prompt_ids.clone();
        let patches = self.model.patch_embeddings(&prepared)?;
        let embeddings = self.model.prompt_embeddings(&patches, &prompt_ids)?;
        let t_vision = Instant::now();
        let plan = self.plan(&prepared, previous.as_ref());
        let t_plan = Instant::now();
        let prompt_len = embeddings.dim(0)?;
        let layer_positions = self.layer_positions(&plan, prompt_len);
        let prefill = self.prefill(&embeddings, &layer_positions)?;
        let t_prefill = Instant::now();
        let (token_ids, token_margins) = self.decode(&prefill, prompt_len)?;
        let t_decode = Instant::now();
        let margin = token_margins.iter().sum::<f32>() / token_margins.len() as f32;
        if self.cache.mode != CacheMode::Full {
            let next = self.summarize(prepared, margin, &prefill)?;
            self.episode.as_mut().context("no episode")?.previous = Some(next);
        }
        let t_summary = Instant::now();
        let report = self.report(
            plan,
            &layer_positions,
            prompt_len,
            token_ids,
            token_margins,
            margin,
        );
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let latency = Latency {
            preprocess: ms(start, t_pre),
            vision: ms(t_pre, t_vision),
            selection: ms(t_vision, t_plan) + ms(t_decode, t_summary),
            prefill: ms(t_plan, t_prefill),
            decode: ms(t_prefill, t_decode),
            total: ms(start, Instant::now()),
        };
        let ep = self.episode.as_mut().context("no episode")?;
        ep.step += 1;
        Ok(StepReport {
            latency_ms: latency,
            ..report
        })
    }

    fn ensure_episode(&mut self, instruction: &str, input_size: (u32, u32)) -> Result<()> {
        let same = self
            .episode
            .as_ref()
            .is_some_and(|ep| ep.instruction == instruction && ep.input_size == input_size);
        if same {
            return Ok(());
        }
        let prompt_ids = self.model.tokenizer.encode(instruction)?;
        let capacity = prompt_ids.len() + self.model.num_patches() + self.decoder.action_dim();
        if self.store.as_ref().is_none_or(|s| s.capacity() < capacity) {
            let cfg = &self.model.config.text_config;
            if capacity > cfg.max_position_embeddings {
                bail!(
                    "the prompt needs {capacity} positions, more than max_position_embeddings {}",
                    cfg.max_position_embeddings
                );
            }
            self.store = Some(KvStore::new(
                cfg,
                capacity,
                self.model.dtype(),
                self.model.device(),
            )?);
        }
        self.episodes_started += 1;
        self.episode = Some(Episode {
            index: self.episodes_started - 1,
            step: 0,
            instruction: instruction.to_string(),
            input_size,
            prompt_ids,
            previous: None,
        });
        Ok(())
    }

    fn full_plan(&self, cache_state: CacheState, gate_fired: bool) -> Plan {
        let depth = self.model.config.text_config.num_hidden_layers;
        Plan {
            cache_state,
            gate_fired,
            static_patches: 0,
            task_relevant_patches: 0,
            dropped: vec![Vec::new(); depth],
        }
    }

    /// Stages 1-3 and the gate.
    fn plan(&self, frame: &RgbImage, previous: Option<&PreviousStep>) -> Plan {
        let previous = match (self.cache.mode, previous) {
            (CacheMode::Full, _) => return self.full_plan(CacheState::Disabled, false),
            (_, None) => return self.full_plan(CacheState::Cold, false),
            (mode, Some(prev)) => {
                let gate = MarginGate {
                    threshold: self.cache.margin_threshold,
                };
                if mode == CacheMode::Gated && gate.fires(prev.margin) {
                    return self.full_plan(CacheState::Invalidated, true);
                }
                prev
            }
        };
        let statics = static_patches(
            &previous.frame,
            frame,
            self.model.patch_size(),
            self.cache.similarity_threshold,
            self.cache.max_reused_patches,
        );
        let relevant = task_relevant_patches(&previous.relevance, self.cache.task_relevant_patches);
        let mut reusable: Vec<usize> = statics
            .iter()
            .map(|p| p.index)
            .filter(|i| !relevant.contains(i))
            .collect();
        reusable.sort_unstable();
        let depth = self.model.config.text_config.num_hidden_layers;
        let counts = dropped_per_layer(&previous.reuse, &self.reuse_layers, reusable.len(), depth);
        Plan {
            cache_state: CacheState::Reused,
            gate_fired: false,
            static_patches: statics.len(),
            task_relevant_patches: relevant.len(),
            dropped: counts.iter().map(|&k| reusable[..k].to_vec()).collect(),
        }
    }

    /// Positions computed at each layer: the prompt minus that layer's dropped patches.
    fn layer_positions(&self, plan: &Plan, prompt_len: usize) -> Vec<Vec<u32>> {
        plan.dropped
            .iter()
            .map(|dropped| {
                // Patch i sits at position 1 + i, after BOS.
                (0..prompt_len as u32)
                    .filter(|&p| p == 0 || dropped.binary_search(&(p as usize - 1)).is_err())
                    .collect()
            })
            .collect()
    }

    fn prefill(
        &mut self,
        embeddings: &candle_core::Tensor,
        layer_positions: &[Vec<u32>],
    ) -> Result<LlamaOutput> {
        let prompt_len = embeddings.dim(0)?;
        let positions: Vec<u32> = (0..prompt_len as u32).collect();
        let want_attention = self.cache.mode != CacheMode::Full;
        let last = [prompt_len as u32 - 1];
        let pass = LlamaPass {
            embeddings,
            positions: &positions,
            layer_positions: Some(layer_positions),
            kv_len: prompt_len,
            causal: true,
            logits_at: &last,
            attention_rows: want_attention.then_some(positions.as_slice()),
        };
        let store = self.store.as_ref().context("no K/V store")?;
        Ok(self.model.llm.forward(&pass, store)?)
    }

    /// Greedy decoding of the action tokens; the store keeps the prompt, decode rows are
    /// overwritten by the next step (the crop back to the prompt).
    fn decode(&self, prefill: &LlamaOutput, prompt_len: usize) -> Result<(Vec<u32>, Vec<f32>)> {
        let store = self.store.as_ref().context("no K/V store")?;
        let mut logits = prefill.logits.squeeze(0)?.to_vec1::<f32>()?;
        let n = self.decoder.action_dim();
        let mut tokens = Vec::with_capacity(n);
        let mut margins = Vec::with_capacity(n);
        for i in 0..n {
            let token = argmax(&logits);
            tokens.push(token);
            margins.push(top2_margin(&logits));
            if i + 1 == n {
                break;
            }
            let position = [(prompt_len + i) as u32];
            let embedding = self.model.llm.embed(&[token])?;
            let out = self.model.llm.forward(
                &LlamaPass {
                    embeddings: &embedding,
                    positions: &position,
                    layer_positions: None,
                    kv_len: prompt_len + i + 1,
                    causal: true,
                    logits_at: &position,
                    attention_rows: None,
                },
                store,
            )?;
            logits = out.logits.squeeze(0)?.to_vec1::<f32>()?;
        }
        Ok((tokens, margins))
    }

    /// Keeps what stages 2 and 3 of the next step need.
    fn summarize(
        &self,
        frame: RgbImage,
        margin: f32,
        prefill: &LlamaOutput,
    ) -> Result<PreviousStep> {
        let num_patches = self.model.num_patches();
        let attention = prefill
            .attention
            .get(self.attention_layer)
            .context("the prefill returned no attention")?;
        let relevance = relevance_scores(attention, 1, num_patches, 1 + num_patches)?;
        let entropies = layer_entropies(&prefill.attention)?;
        Ok(PreviousStep {
            frame,
            margin,
            relevance,
            reuse: reuse_proportions(&entropies, self.cache.growth_smoothing),
        })
    }

    fn report(
        &self,
        plan: Plan,
        layer_positions: &[Vec<u32>],
        prompt_len: usize,
        token_ids: Vec<u32>,
        token_margins: Vec<f32>,
        margin: f32,
    ) -> StepReport {
        let depth = layer_positions.len();
        let computed: Vec<usize> = layer_positions.iter().map(Vec::len).collect();
        let full = vec![prompt_len; depth];
        let new_tokens = token_ids.len();
        let num_patches = self.model.num_patches() as f32;
        let ep = self.episode.as_ref();
        StepReport {
            episode: ep.map_or(0, |e| e.index),
            step: ep.map_or(0, |e| e.step),
            action: self.decoder.decode(&token_ids),
            token_ids,
            margin,
            token_margins,
            margin_threshold: self.cache.margin_threshold,
            mode: self.cache.mode,
            gate_fired: plan.gate_fired,
            cache_state: plan.cache_state,
            static_patches: plan.static_patches,
            task_relevant_patches: plan.task_relevant_patches,
            reused_patches: plan.dropped.last().map_or(0, Vec::len),
            reused_patch_ids: plan.dropped.last().cloned().unwrap_or_default(),
            layer_reuse: plan
                .dropped
                .iter()
                .map(|d| d.len() as f32 / num_patches)
                .collect(),
            tflops: self.cost.paper_tflops(&computed),
            tflops_full: self.cost.paper_tflops(&full),
            tflops_complete: self.cost.complete_tflops(&computed, prompt_len, new_tokens),
            tflops_complete_full: self.cost.complete_tflops(&full, prompt_len, new_tokens),
            latency_ms: Latency::default(),
        }
    }
}
