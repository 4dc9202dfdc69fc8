//! The forward of one step: the sequence's embeddings (towers, projector, proprio, prompt),
//! the partial prefill a plan computes, and decoding.

use anyhow::{Context, Result};
use candle_core::Tensor;
use image::RgbImage;

use super::{Decoded, Engine, SequenceLayout};
use crate::model::decode::GreedyPicks;
use crate::model::llama::LlamaOutput;
use crate::model::oft::{PLACEHOLDER_TOKEN_ID, STOP_TOKEN_ID};
use crate::model::LlamaPass;
use crate::policy::cache_config::CacheMode;

impl Engine {
    /// `[BOS] + patches of every image (+ proprio) + text (+ OFT's zeroed placeholders + stop)`.
    pub(super) fn sequence_embeddings(
        &self,
        frames: &[RgbImage],
        proprio: Option<&[f64]>,
        prompt_ids: &[u32],
        layout: &SequenceLayout,
    ) -> Result<Tensor> {
        let mut rows = frames
            .iter()
            .map(|f| self.model.patch_embeddings(f))
            .collect::<Result<Vec<_>>>()?;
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

    pub(super) fn prefill(
        &mut self,
        embeddings: &Tensor,
        layer_positions: &[Vec<u32>],
        layout: &SequenceLayout,
    ) -> Result<LlamaOutput> {
        let positions: Vec<u32> = (0..layout.len as u32).collect();
        let want_attention = self.cache.mode != CacheMode::Full;
        let oft = layout.action_rows > 0;
        // Each action is read from the row before it (next-token logits), and so is OFT's
        // regression head, which sees the same rows' hidden states.
        let last_prompt = layout.prompt_end as u32 - 1;
        let logits_at: Vec<u32> =
            (last_prompt..last_prompt + layout.action_rows.max(1) as u32).collect();
        let l1 = self.model.oft.as_ref().is_some_and(|o| o.l1_head.is_some());
        let hidden_at: &[u32] = if l1 { &logits_at } else { &[] };
        let pass = LlamaPass {
            embeddings,
            positions: &positions,
            layer_positions: Some(layer_positions),
            kv_len: layout.len,
            causal: !oft,
            logits_at: &logits_at,
            attention_rows: want_attention.then_some(positions.as_slice()),
            hidden_at,
        };
        let store = self.store.as_ref().context("no K/V store")?;
        Ok(self.model.llm.forward(&pass, store)?)
    }

    /// OpenVLA: greedy decoding with the K/V store (decode rows are overwritten by the next
    /// step: the crop back to the prompt). OFT: every action position from the one pass.
    pub(super) fn decode(&self, prefill: &LlamaOutput, layout: &SequenceLayout) -> Result<Decoded> {
        let mut picks = GreedyPicks::new(self.model.device());
        if layout.action_rows > 0 {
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
            return Ok(Decoded {
                token_ids,
                token_margins,
                regressed,
            });
        }
        let store = self.store.as_ref().context("no K/V store")?;
        let prompt_len = layout.len;
        let mut logits = prefill.logits.narrow(0, 0, 1)?;
        let n = self.decoder.action_dim();
        for i in 0..n {
            let token = picks.push(&logits)?;
            if i + 1 == n {
                break;
            }
            let position = [(prompt_len + i) as u32];
            let embedding = self.model.llm.embed_ids(&token)?;
            let out = self.model.llm.forward(
                &LlamaPass {
                    embeddings: &embedding,
                    positions: &position,
                    layer_positions: None,
                    kv_len: prompt_len + i + 1,
                    causal: true,
                    logits_at: &position,
                    attention_rows: None,
                    hidden_at: &[],
                },
                store,
            )?;
            logits = out.logits;
        }
        let (token_ids, token_margins) = picks.finish()?;
        Ok(Decoded {
            token_ids,
            token_margins,
            regressed: None,
        })
    }
}
