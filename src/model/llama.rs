//! A Llama decoder built for token-level K/V reuse.
//!
//! Unlike candle-transformers' Llama, the caller owns a preallocated K/V store indexed by
//! absolute position, chooses which positions are computed at each layer (the rest keep the
//! K/V already in the store), and gets RoPE at the true positions of non-contiguous rows.

use std::cell::OnceCell;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{embedding, rms_norm, Embedding, RmsNorm};

mod attention;

use super::config::TextConfig;
use super::linear::{FusedLinear, Linear, LlmWeights};
use crate::kernels::attention::causal_mask;
use crate::kernels::silu_mul;
use attention::{Attention, AttentionInput, KvWrite, RowContext};

/// Preallocated per-layer keys and values, `[1, kv_heads, capacity, head_dim]`, row = position.
pub struct KvStore {
    keys: Vec<Tensor>,
    values: Vec<Tensor>,
    capacity: usize,
}

impl KvStore {
    pub fn new(cfg: &TextConfig, capacity: usize, dtype: DType, device: &Device) -> Result<Self> {
        let shape = (1, cfg.num_kv_heads(), capacity, cfg.head_dim());
        let alloc = || {
            (0..cfg.num_hidden_layers)
                .map(|_| Tensor::zeros(shape, dtype, device))
                .collect::<Result<Vec<_>>>()
        };
        Ok(Self {
            keys: alloc()?,
            values: alloc()?,
            capacity,
        })
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Bytes held by the store (it never grows after allocation).
    pub fn size_in_bytes(&self) -> usize {
        self.keys
            .iter()
            .chain(&self.values)
            .map(|t| t.elem_count() * t.dtype().size_in_bytes())
            .sum()
    }
}

/// Which rows a pass computes, and what it returns.
pub struct LlamaPass<'a> {
    /// Input embeddings `[n, hidden]`, one row per entry of `positions`.
    pub embeddings: &'a Tensor,
    /// Absolute positions of the input rows, strictly ascending.
    pub positions: &'a [u32],
    /// Positions computed at each layer, each a subset of the layer before's (`None`: all rows
    /// everywhere). A position absent at a layer keeps the K/V already stored there.
    pub layer_positions: Option<&'a [Vec<u32>]>,
    /// Rows attend over store positions `0..kv_len`.
    pub kv_len: usize,
    /// Causal by absolute position, or fully bidirectional (OpenVLA-OFT).
    pub causal: bool,
    /// Positions whose logits are returned; they must be computed at the last layer.
    pub logits_at: &'a [u32],
    /// Query positions whose head-mean attention probabilities are returned at each layer.
    pub attention_rows: Option<&'a [u32]>,
    /// Positions whose final (normed) hidden states are returned, for OFT's regression head.
    pub hidden_at: &'a [u32],
}

/// Head-mean attention probabilities of chosen query rows at one layer.
pub struct LayerAttention {
    /// Query positions of the rows of `probs` (those of the requested rows computed here).
    pub positions: Vec<u32>,
    /// `[rows, kv_len]`, f32.
    pub probs: Tensor,
}

pub struct LlamaOutput {
    /// `[logits_at.len(), vocab]`, f32.
    pub logits: Tensor,
    /// One entry per layer when attention rows were requested.
    pub attention: Vec<LayerAttention>,
    /// `[hidden_at.len(), hidden]` final hidden states after the last norm.
    pub hidden: Tensor,
}

const MIN_ROPE_POSITIONS: usize = 4096;

struct RotaryTable {
    cos: Tensor,
    sin: Tensor,
}

impl RotaryTable {
    fn new(cfg: &TextConfig, dtype: DType, device: &Device) -> Result<Self> {
        let half = cfg.head_dim() / 2;
        // Computed in f32, as Hugging Face's LlamaRotaryEmbedding does.
        let inv_freq: Vec<f32> = (0..half)
            .map(|i| 1.0 / (cfg.rope_theta as f32).powf((2 * i) as f32 / cfg.head_dim() as f32))
            .collect();
        // Hugging Face computes RoPE at any position, whatever max_position_embeddings says
        // (OpenVLA-OFT's sequences run past a small config's limit): cover at least 4096.
        let max = cfg.max_position_embeddings.max(MIN_ROPE_POSITIONS);
        let mut cos = Vec::with_capacity(max * half);
        let mut sin = Vec::with_capacity(max * half);
        for pos in 0..max {
            for f in &inv_freq {
                let angle = pos as f32 * f;
                cos.push(angle.cos());
                sin.push(angle.sin());
            }
        }
        Ok(Self {
            cos: Tensor::from_vec(cos, (max, half), device)?.to_dtype(dtype)?,
            sin: Tensor::from_vec(sin, (max, half), device)?.to_dtype(dtype)?,
        })
    }
}

struct Mlp {
    /// gate and up projections as one product.
    gate_up_proj: FusedLinear,
    down_proj: Linear,
}

impl Mlp {
    fn new(cfg: &TextConfig, w: &LlmWeights) -> Result<Self> {
        let (d, m) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate_up_proj: w.fused(d, &[(m, "gate_proj"), (m, "up_proj")])?,
            down_proj: w.linear(m, d, "down_proj")?,
        })
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let hidden = silu_mul(&self.gate_up_proj.forward(xs)?)?;
        self.down_proj.forward(&hidden)
    }
}

struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: Attention,
    post_attention_layernorm: RmsNorm,
    mlp: Mlp,
}

impl DecoderLayer {
    fn new(cfg: &TextConfig, w: &LlmWeights) -> Result<Self> {
        let (d, eps, vb) = (cfg.hidden_size, cfg.rms_norm_eps, w.vb());
        Ok(Self {
            input_layernorm: rms_norm(d, eps, vb.pp("input_layernorm"))?,
            self_attn: Attention::new(cfg, &w.pp("self_attn"))?,
            post_attention_layernorm: rms_norm(d, eps, vb.pp("post_attention_layernorm"))?,
            mlp: Mlp::new(cfg, &w.pp("mlp"))?,
        })
    }
}

pub struct Llama {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Linear,
    rotary: RotaryTable,
    cfg: TextConfig,
}

impl Llama {
    /// `w` points at `language_model`; quantized, its linear layers and lm_head are in ggml
    /// blocks (embeddings and norms stay in float).
    pub fn new(cfg: &TextConfig, w: &LlmWeights) -> Result<Self> {
        let model = w.pp("model");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::new(cfg, &model.pp(format!("layers.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let (d, vb) = (cfg.hidden_size, model.vb());
        Ok(Self {
            embed_tokens: embedding(cfg.vocab_size, d, vb.pp("embed_tokens"))?,
            layers,
            norm: rms_norm(d, cfg.rms_norm_eps, vb.pp("norm"))?,
            lm_head: w.head(d, cfg.vocab_size, "lm_head")?,
            rotary: RotaryTable::new(cfg, vb.dtype(), vb.device())?,
            cfg: cfg.clone(),
        })
    }

    /// The weights that `new` takes in ggml blocks when quantized, relative to
    /// `language_model`: `(name, [out, in])`.
    pub fn quantized_weights(cfg: &TextConfig) -> Vec<(String, [usize; 2])> {
        let (d, m, hd) = (cfg.hidden_size, cfg.intermediate_size, cfg.head_dim());
        let (q, kv) = (cfg.num_attention_heads * hd, cfg.num_kv_heads() * hd);
        let per_layer = [
            ("self_attn.q_proj", [q, d]),
            ("self_attn.k_proj", [kv, d]),
            ("self_attn.v_proj", [kv, d]),
            ("self_attn.o_proj", [d, q]),
            ("mlp.gate_proj", [m, d]),
            ("mlp.up_proj", [m, d]),
            ("mlp.down_proj", [d, m]),
        ];
        let mut names: Vec<_> = (0..cfg.num_hidden_layers)
            .flat_map(|i| {
                per_layer
                    .iter()
                    .map(move |(n, shape)| (format!("model.layers.{i}.{n}.weight"), *shape))
            })
            .collect();
        names.push(("lm_head.weight".into(), [cfg.vocab_size, d]));
        names
    }

    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    /// Input embeddings `[ids.len(), hidden]`.
    pub fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        let ids = Tensor::new(ids, self.embed_tokens.embeddings().device())?;
        self.embed_tokens.forward(&ids)
    }

    /// Input embeddings of ids already on the model's device (a token decoded there).
    pub fn embed_ids(&self, ids: &Tensor) -> Result<Tensor> {
        self.embed_tokens.forward(ids)
    }

    pub fn forward(&self, pass: &LlamaPass, store: &KvStore) -> Result<LlamaOutput> {
        let mut outputs = self.forward_batch(&[(pass, store)])?;
        Ok(outputs.pop().expect("one output per pass"))
    }

    /// Several sequences, each with its own pass and K/V store, through one forward: every
    /// layer's projections and MLP run on the rows of all of them packed together (one GEMM
    /// where there would be one per sequence), attention per sequence on its own store. One
    /// output per sequence, in order.
    pub fn forward_batch(&self, batch: &[(&LlamaPass, &KvStore)]) -> Result<Vec<LlamaOutput>> {
        let Some((first, _)) = batch.first() else {
            return Ok(Vec::new());
        };
        for (pass, store) in batch {
            self.check_pass(pass, store)?;
        }
        let device = first.embeddings.device();
        let embeddings: Vec<Tensor> = batch.iter().map(|(p, _)| p.embeddings.clone()).collect();
        let mut hidden = Tensor::cat(&embeddings, 0)?;
        let mut rows = batch
            .iter()
            .map(|(pass, _)| self.row_context(pass.positions.to_vec(), pass, device))
            .collect::<Result<Vec<_>>>()?;
        let mut attention: Vec<Vec<LayerAttention>> = batch.iter().map(|_| Vec::new()).collect();
        for (l, layer) in self.layers.iter().enumerate() {
            if let Some(keep) = self.narrow_to_layer(l, batch, &mut rows, device)? {
                hidden = hidden.index_select(&Tensor::new(keep, device)?, 0)?;
            }
            let sequences: Vec<AttentionInput> = batch
                .iter()
                .zip(&rows)
                .map(|((pass, store), rows)| AttentionInput {
                    rows,
                    kv_len: pass.kv_len,
                    keys: &store.keys[l],
                    values: &store.values[l],
                })
                .collect();
            let residual = hidden.clone();
            let normed = layer.input_layernorm.forward(&hidden)?;
            let (attn_out, probs) = layer.self_attn.forward(&normed, &sequences)?;
            for ((probs, rows), kept) in probs.into_iter().zip(&rows).zip(&mut attention) {
                if let (Some(probs), Some((_, positions))) = (probs, &rows.attention_pick) {
                    kept.push(LayerAttention {
                        positions: positions.clone(),
                        probs,
                    });
                }
            }
            hidden = (residual + attn_out)?;
            let mlp_out = layer
                .mlp
                .forward(&layer.post_attention_layernorm.forward(&hidden)?)?;
            hidden = (hidden + mlp_out)?;
        }
        let logits = self
            .lm_head
            .forward(&self.pick_rows(&hidden, &rows, batch.iter().map(|(p, _)| p.logits_at))?)?
            .to_dtype(DType::F32)?;
        let states = self.pick_rows(&hidden, &rows, batch.iter().map(|(p, _)| p.hidden_at))?;
        let (mut logits_offset, mut hidden_offset) = (0, 0);
        let mut outputs = Vec::with_capacity(batch.len());
        for ((pass, _), attention) in batch.iter().zip(attention) {
            let (n_logits, n_hidden) = (pass.logits_at.len(), pass.hidden_at.len());
            outputs.push(LlamaOutput {
                logits: logits.narrow(0, logits_offset, n_logits)?,
                attention,
                hidden: states.narrow(0, hidden_offset, n_hidden)?,
            });
            logits_offset += n_logits;
            hidden_offset += n_hidden;
        }
        Ok(outputs)
    }

    fn check_pass(&self, pass: &LlamaPass, store: &KvStore) -> Result<()> {
        let max_pos = pass.positions.last().copied().unwrap_or(0) as usize;
        if pass.kv_len > store.capacity
            || max_pos >= pass.kv_len
            || max_pos >= self.rotary.cos.dim(0)?
        {
            candle_core::bail!(
                "pass needs K/V positions up to {} (kv_len {}), store holds {}",
                max_pos,
                pass.kv_len,
                store.capacity
            );
        }
        Ok(())
    }

    /// Moves each sequence to the rows its pass computes at layer `l`; the packed rows to
    /// keep, or `None` when every sequence computes the rows it had.
    fn narrow_to_layer(
        &self,
        l: usize,
        batch: &[(&LlamaPass, &KvStore)],
        rows: &mut [RowContext],
        device: &Device,
    ) -> Result<Option<Vec<u32>>> {
        let (mut keep, mut narrowed, mut offset) = (Vec::new(), false, 0u32);
        for ((pass, _), rows) in batch.iter().zip(rows.iter_mut()) {
            let n = rows.positions.len() as u32;
            match pass.layer_positions.map(|p| &p[l]) {
                Some(planned) if planned.len() != rows.positions.len() => {
                    let kept = subset_indices(&rows.positions, planned)?;
                    keep.extend(kept.iter().map(|i| i + offset));
                    *rows = self.row_context(planned.clone(), pass, device)?;
                    narrowed = true;
                }
                _ => keep.extend(offset..offset + n),
            }
            offset += n;
        }
        Ok(narrowed.then_some(keep))
    }

    /// The final-normed hidden states at each sequence's positions `at`, packed in the
    /// batch's order.
    fn pick_rows<'p>(
        &self,
        hidden: &Tensor,
        rows: &[RowContext],
        at: impl Iterator<Item = &'p [u32]>,
    ) -> Result<Tensor> {
        let (mut picked, mut offset) = (Vec::new(), 0u32);
        for (at, rows) in at.zip(rows) {
            let indices = subset_indices(&rows.positions, at)?;
            picked.extend(indices.iter().map(|i| i + offset));
            offset += rows.positions.len() as u32;
        }
        if picked.is_empty() {
            return Tensor::zeros((0, self.cfg.hidden_size), hidden.dtype(), hidden.device());
        }
        self.norm
            .forward(&hidden.index_select(&Tensor::new(picked, hidden.device())?, 0)?)
    }

    /// Teacher-forced training forward: `embeddings` `[b, t, hidden]` (positions 0..t),
    /// logits `[rows, vocab]` at `rows`, flat indices into the `b * t` positions. The same
    /// weights and math as `forward`, with differentiable kernels. `key_padding` `None`:
    /// OpenVLA's causal attention; `Some([b, 1, 1, t])`: OFT's bidirectional attention, the
    /// additive mask hiding each sequence's padding.
    pub fn forward_train(
        &self,
        embeddings: &Tensor,
        rows: &Tensor,
        key_padding: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, t, d) = embeddings.dims3()?;
        let device = embeddings.device();
        let cos = self.rotary.cos.narrow(0, 0, t)?;
        let sin = self.rotary.sin.narrow(0, 0, t)?;
        let mask = match key_padding {
            Some(padding) => padding.to_dtype(embeddings.dtype())?,
            None => {
                let positions: Vec<u32> = (0..t as u32).collect();
                causal_mask(&positions, t, true, device)?
                    .map_or_else(|| Tensor::zeros((t, t), DType::F32, device), Ok)?
                    .to_dtype(embeddings.dtype())?
            }
        };
        let mut hidden = embeddings.clone();
        for layer in &self.layers {
            let normed = layer.input_layernorm.forward_diff(&hidden)?;
            let attn_out = layer.self_attn.forward_train(&normed, &cos, &sin, &mask)?;
            hidden = (hidden + attn_out)?;
            let normed = layer.post_attention_layernorm.forward_diff(&hidden)?;
            hidden = (&hidden + layer.mlp.forward(&normed)?)?;
        }
        let picked = hidden.reshape((b * t, d))?.index_select(rows, 0)?;
        self.lm_head
            .forward(&self.norm.forward_diff(&picked)?)?
            .to_dtype(DType::F32)
    }

    fn row_context(
        &self,
        positions: Vec<u32>,
        pass: &LlamaPass,
        device: &Device,
    ) -> Result<RowContext> {
        let n = positions.len();
        let index = Tensor::new(positions.as_slice(), device)?;
        let cos = self.rotary.cos.index_select(&index, 0)?;
        let sin = self.rotary.sin.index_select(&index, 0)?;
        let first = positions[0] as usize;
        let contiguous = positions.last().map(|&p| p as usize) == Some(first + n - 1);
        let write = if contiguous {
            KvWrite::Run(first)
        } else {
            let shape = (1, self.cfg.num_kv_heads(), n, self.cfg.head_dim());
            KvWrite::Scatter(
                index
                    .reshape((1, 1, n, 1))?
                    .broadcast_as(shape)?
                    .contiguous()?,
            )
        };
        let attention_pick = match pass.attention_rows {
            Some(wanted) => {
                let present: Vec<u32> = wanted
                    .iter()
                    .copied()
                    .filter(|p| positions.binary_search(p).is_ok())
                    .collect();
                Some((subset_indices(&positions, &present)?, present))
            }
            None => None,
        };
        Ok(RowContext {
            positions,
            cos,
            sin,
            causal: pass.causal,
            mask: OnceCell::new(),
            write,
            attention_pick,
        })
    }
}

/// Indices into `all` (ascending) of each element of `subset` (ascending).
fn subset_indices(all: &[u32], subset: &[u32]) -> Result<Vec<u32>> {
    subset
        .iter()
        .map(|p| {
            all.binary_search(p).map(|i| i as u32).map_err(|_| {
                candle_core::Error::Msg(format!("position {p} is not computed at this layer"))
            })
        })
        .collect()
}
