//! The forward of one step: the sequence's embeddings (towers, projector, proprio, prompt),
//! the partial prefill a plan computes, and decoding.

use anyhow::{Context, Result};
use candle_core::Tensor;

use super::{Decoded, Engine, SequenceLayout};
use crate::kernels::native_device;
use crate::model::decode::GreedyPicks;
use crate::model::llama::LlamaOutput;
use crate::model::oft::{PLACEHOLDER_TOKEN_ID, STOP_TOKEN_ID};
use crate::model::{KvStore, LlamaPass};
use crate::policy::cache_config::CacheMode;

impl Engine {
    /// `[BOS] + patches of every image (+ proprio) + text (+ OFT's zeroed placeholders + stop)`,
    /// from each image's projected patches.
    pub(super) fn sequence_embeddings(
        &self,
        patches: Vec<Tensor>,
        proprio: Option<&[f64]>,
        prompt_ids: &[u32],
        layout: &SequenceLayout,
    ) -> Result<Tensor> {
        let mut rows = patches;
        if let (Some((q01, q99, mask)), Some(raw)) = (&self.proprio_stats, proprio) {
            // OFT: clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1) where the mask is set.
            let normalized: Vec<f32> = raw
                .iter()
                .enumerate()
                .map(|(i, &x)| {
                    let scaled = if mask.get(i).copied().unwrap_or(true) {
                        2.0 * (x - q01[i]) / (q99[i] - q01[i] + 1e-8) - 1.0
                    } else {
                        x
                    };
                    scaled.clamp(-1.0, 1.0) as f32
                })
                .collect();
            rows.push(self.model.proprio_embedding(&normalized)?);
        }
        let prefix = Tensor::cat(&rows, 0)?;
        let prompt = self.model.prompt_embeddings(&prefix, prompt_ids)?;
        if layout.action_rows == 0 {
            return Ok(prompt);
        }
        let hidden = self.model.config.text_config.hidden_size;
        let placeholders = self
            .model
            .llm
            .embed(&[PLACEHOLDER_TOKEN_ID])?
            .zeros_like()?
            .broadcast_as((layout.action_rows, hidden))?;
        let stop = self.model.llm.embed(&[STOP_TOKEN_ID])?;
        Ok(Tensor::cat(&[prompt, placeholders.contiguous()?, stop], 0)?)
    }

    /// The rows this robot's prefill computes and reads, for a sequence of `layout`.
    pub(super) fn prefill_rows(&self, layout: &SequenceLayout) -> PrefillRows {
        let positions: Vec<u32> = (0..layout.len as u32).collect();
        // Each action is read from the row before it (next-token logits), and so is OFT's
        // regression head, which sees the same rows' hidden states.
        let last_prompt = layout.prompt_end as u32 - 1;
        let logits_at: Vec<u32> =
            (last_prompt..last_prompt + layout.action_rows.max(1) as u32).collect();
        let l1 = self.model.oft.as_ref().is_some_and(|o| o.l1_head.is_some());
        PrefillRows {
            hidden_at: if l1 { logits_at.clone() } else { Vec::new() },
            positions,
            logits_at,
            attention: self.cache.mode != CacheMode::Full,
            causal: layout.action_rows == 0,
        }
    }

    /// OFT: the tokens and regressed chunk of every action position, all from the prefill.
    fn decode_chunk(&self, prefill: &LlamaOutput) -> Result<Decoded> {
        let mut picks = GreedyPicks::new(self.model.device());
        picks.push(&prefill.logits)?;
        let regressed = match self.model.oft.as_ref().and_then(|o| o.l1_head.as_ref()) {
            Some(head) => Some(
                head.forward(&prefill.hidden)?
                    .to_dtype(candle_core::DType::F32)?
                    .to_vec2::<f32>()?,
            ),
            None => None,
        };
        let (token_ids, token_margins) = picks.finish()?;
        Ok(Decoded {
            token_ids,
            token_margins,
            regressed,
        })
    }
}

/// What one robot's prefill computes and returns.
pub(super) struct PrefillRows {
    positions: Vec<u32>,
    logits_at: Vec<u32>,
    hidden_at: Vec<u32>,
    /// Whether the head-mean attention of every row is kept (the next step's stage 2 and 3).
    attention: bool,
    /// OpenVLA's causal prompt, or OFT's bidirectional one.
    causal: bool,
}

/// One robot's step in a batched forward: its engine, its sequence's embeddings and layout,
/// and the rows its plan computes at each layer.
pub(super) struct SequenceInput<'a> {
    pub engine: &'a Engine,
    pub embeddings: &'a Tensor,
    pub layout: SequenceLayout,
    pub layer_positions: &'a [Vec<u32>],
}

/// Every robot's prefill in one forward of the shared model.
pub(super) fn prefill(batch: &[SequenceInput]) -> Result<Vec<LlamaOutput>> {
    let Some(first) = batch.first() else {
        return Ok(Vec::new());
    };
    let rows: Vec<PrefillRows> = batch
        .iter()
        .map(|s| s.engine.prefill_rows(&s.layout))
        .collect();
    let passes: Vec<LlamaPass> = batch
        .iter()
        .zip(&rows)
        .map(|(s, rows)| LlamaPass {
            embeddings: s.embeddings,
            positions: &rows.positions,
            layer_positions: Some(s.layer_positions),
            kv_len: s.layout.len,
            causal: rows.causal,
            logits_at: &rows.logits_at,
            attention_rows: rows.attention.then_some(rows.positions.as_slice()),
            hidden_at: &rows.hidden_at,
        })
        .collect();
    let stores = batch
        .iter()
        .map(|s| s.engine.store.as_ref().context("no K/V store"))
        .collect::<Result<Vec<_>>>()?;
    let pairs: Vec<(&LlamaPass, &KvStore)> = passes.iter().zip(stores).collect();
    let model = &first.engine.model;
    let most = if native_device(model.device()) {
        CPU_PACKED_ROWS
    } else {
        usize::MAX
    };
    let mut outputs = Vec::with_capacity(pairs.len());
    for group in packed_groups(&pairs, most) {
        outputs.extend(model.llm.forward_batch(group)?);
    }
    Ok(outputs)
}

/// On the CPU, the rows one packed prefill takes: beyond, its activations outgrow the cache
/// and the elementwise passes between the GEMMs lose more than the packing saves (measured
/// at 8 mid robots). A GPU takes every robot at once.
const CPU_PACKED_ROWS: usize = 1024;

/// Consecutive sequences whose rows add up to at most `most` (a longer one alone).
fn packed_groups<'a, 'b>(
    pairs: &'b [(&'a LlamaPass<'a>, &'a KvStore)],
    most: usize,
) -> Vec<&'b [(&'a LlamaPass<'a>, &'a KvStore)]> {
    let mut groups = Vec::new();
    let (mut start, mut rows) = (0, 0);
    for (i, (pass, _)) in pairs.iter().enumerate() {
        let n = pass.positions.len();
        if i > start && rows + n > most {
            groups.push(&pairs[start..i]);
            (start, rows) = (i, 0);
        }
        rows += n;
    }
    if start < pairs.len() {
        groups.push(&pairs[start..]);
    }
    groups
}

/// Every robot's actions from its prefill. OpenVLA: greedy decoding, one token a pass for
/// every robot still decoding, their rows in one forward, each against its own K/V store
/// (decode rows are overwritten by the next step: the crop back to the prompt). OFT: every
/// action position from the prefill alone.
pub(super) fn decode(batch: &[SequenceInput], prefills: &[LlamaOutput]) -> Result<Vec<Decoded>> {
    let Some(first) = batch.first() else {
        return Ok(Vec::new());
    };
    let llm = &first.engine.model.llm;
    let mut picks: Vec<GreedyPicks> = batch
        .iter()
        .map(|s| GreedyPicks::new(s.engine.model.device()))
        .collect();
    let mut logits: Vec<Tensor> = prefills
        .iter()
        .map(|p| p.logits.narrow(0, 0, 1))
        .collect::<candle_core::Result<_>>()?;
    let tokens_of = |s: &SequenceInput| {
        if s.layout.action_rows > 0 {
            0
        } else {
            s.engine.decoder.action_dim()
        }
    };
    let longest = batch.iter().map(tokens_of).max().unwrap_or(0);
    for i in 0..longest {
        let mut next = Vec::new();
        for (r, s) in batch.iter().enumerate() {
            if i < tokens_of(s) {
                let token = picks[r].push(&logits[r])?;
                if i + 1 < tokens_of(s) {
                    next.push((r, llm.embed_ids(&token)?));
                }
            }
        }
        if next.is_empty() {
            break;
        }
        let positions: Vec<[u32; 1]> = next
            .iter()
            .map(|&(r, _)| [(batch[r].layout.len + i) as u32])
            .collect();
        let passes: Vec<LlamaPass> = next
            .iter()
            .zip(&positions)
            .map(|((_, embedding), position)| LlamaPass {
                embeddings: embedding,
                positions: position,
                layer_positions: None,
                kv_len: position[0] as usize + 1,
                causal: true,
                logits_at: position,
                attention_rows: None,
                hidden_at: &[],
            })
            .collect();
        let stores = next
            .iter()
            .map(|&(r, _)| batch[r].engine.store.as_ref().context("no K/V store"))
            .collect::<Result<Vec<_>>>()?;
        let pairs: Vec<(&LlamaPass, &KvStore)> = passes.iter().zip(stores).collect();
        for ((r, _), out) in next.iter().zip(llm.forward_batch(&pairs)?) {
            logits[*r] = out.logits;
        }
    }
    batch
        .iter()
        .zip(prefills)
        .zip(picks)
        .map(|((s, prefill), picks)| {
            if s.layout.action_rows > 0 {
                return s.engine.decode_chunk(prefill);
            }
            let (token_ids, token_margins) = picks.finish()?;
            Ok(Decoded {
                token_ids,
                token_margins,
                regressed: None,
            })
        })
        .collect()
}
