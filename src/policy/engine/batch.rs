//! The batched step: several robots' engines, which share one model, through one forward
//! (towers, prefill and each decoding pass batched), each step in its phases: prepare ->
//! towers -> begin (the plan) -> forward -> conclude (verify, the next step's memory, report).

use std::ops::Range;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use image::RgbImage;

use super::plan::{layer_positions, Plan};
use super::{forward, Engine, Observation, Pass, PreviousStep, SequenceLayout};
use crate::kernels::native_device;
use crate::policy::cache_config::{CacheMode, GateMode};
use crate::policy::gate::MarginGate;
use crate::policy::step_report::{CacheState, Latency, StepReport};
use crate::preprocess::prepare_frame;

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
            engine.conclude(begun, pass)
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

impl Engine {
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
    fn conclude(&mut self, begun: Begun, mut pass: Pass) -> Result<StepReport> {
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
}
