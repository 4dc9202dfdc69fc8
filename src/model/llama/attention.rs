//! Self-attention on the caller's K/V store: the rows a layer computes (their RoPE, where
//! their K/V are written, their mask), attention on the fused kernel or candle's ops, and the
//! differentiable path training takes.

use std::cell::OnceCell;

use candle_core::{Device, Module, Result, Tensor, D};

use crate::kernels::attention::{causal_mask, Attention as FusedAttention};
use crate::kernels::scaled_softmax;
use crate::model::config::TextConfig;
use crate::model::linear::{FusedLinear, Linear, LlmWeights};

/// Where a layer writes its computed rows in the store.
pub(super) enum KvWrite {
    /// A contiguous run of positions starting here.
    Run(usize),
    /// Scattered positions, as an index broadcast to `[1, kv_heads, n, head_dim]`.
    Scatter(Tensor),
}

/// Per-layer-rows quantities shared by every layer that computes the same rows.
pub(super) struct RowContext {
    pub(super) positions: Vec<u32>,
    pub(super) cos: Tensor,
    pub(super) sin: Tensor,
    /// Whether a row sees only the keys up to its own position.
    pub(super) causal: bool,
    /// The additive causal mask `[n, kv_len]` for candle's composed attention, made by the
    /// first layer that needs it and shared by the rest (on a GPU it is a copy to the device).
    pub(super) mask: OnceCell<Option<Tensor>>,
    pub(super) write: KvWrite,
    /// Indices (into `positions`) of the requested attention rows, and their positions.
    pub(super) attention_pick: Option<(Vec<u32>, Vec<u32>)>,
}

/// One sequence's part of a layer's attention: its rows and its store's K/V at that layer.
#[derive(Clone, Copy)]
pub(super) struct AttentionInput<'a> {
    pub(super) rows: &'a RowContext,
    pub(super) kv_len: usize,
    pub(super) keys: &'a Tensor,
    pub(super) values: &'a Tensor,
}

impl RowContext {
    /// The rows' causal mask over `kv_len` keys (`None` where every row sees them all).
    fn mask(&self, kv_len: usize, device: &Device) -> Result<Option<&Tensor>> {
        if self.mask.get().is_none() {
            let mask = causal_mask(&self.positions, kv_len, self.causal, device)?;
            let _ = self.mask.set(mask);
        }
        Ok(self.mask.get().and_then(Option::as_ref))
    }
}

pub(super) struct Attention {
    /// q, k and v projections as one product.
    qkv_proj: FusedLinear,
    o_proj: Linear,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    pub(super) fn new(cfg: &TextConfig, w: &LlmWeights) -> Result<Self> {
        let (d, hd) = (cfg.hidden_size, cfg.head_dim());
        let kv_dim = cfg.num_kv_heads() * hd;
        let q_dim = cfg.num_attention_heads * hd;
        Ok(Self {
            qkv_proj: w.fused(
                d,
                &[(q_dim, "q_proj"), (kv_dim, "k_proj"), (kv_dim, "v_proj")],
            )?,
            o_proj: w.linear(q_dim, d, "o_proj")?,
            num_heads: cfg.num_attention_heads,
            num_kv_heads: cfg.num_kv_heads(),
            head_dim: hd,
        })
    }

    /// `[b, t, (heads + 2 kv_heads) * head_dim]` -> q, k, v as `[b, heads, t, head_dim]`, with
    /// one copy for all three (each is then a contiguous slice of it).
    fn split_heads(&self, qkv: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, t, _) = qkv.dims3()?;
        let (h, kv) = (self.num_heads, self.num_kv_heads);
        let heads = qkv
            .reshape((b, t, h + 2 * kv, self.head_dim))?
            .transpose(1, 2)?
            .contiguous()?;
        // Each slice is contiguous for one sequence (no copy); a batch needs its own copy.
        Ok((
            heads.narrow(1, 0, h)?.contiguous()?,
            heads.narrow(1, h, kv)?.contiguous()?,
            heads.narrow(1, h + kv, kv)?.contiguous()?,
        ))
    }

    /// The attention output `[rows, hidden]` of packed rows, one run of them per sequence in
    /// `sequences`' order, and each sequence's head-mean probabilities if asked. The
    /// projections run on every sequence's rows at once; attention, on each one's own store.
    pub(super) fn forward(
        &self,
        xs: &Tensor,
        sequences: &[AttentionInput],
    ) -> Result<(Tensor, Vec<Option<Tensor>>)> {
        let qkv = self.qkv_proj.forward(&xs.unsqueeze(0)?)?;
        let mut outs = Vec::with_capacity(sequences.len());
        let mut head_means = Vec::with_capacity(sequences.len());
        let mut offset = 0;
        for seq in sequences {
            let n = seq.rows.positions.len();
            let (out, head_mean) = self.sequence_attention(&qkv.narrow(1, offset, n)?, seq)?;
            outs.push(out);
            head_means.push(head_mean);
            offset += n;
        }
        Ok((self.o_proj.forward(&Tensor::cat(&outs, 0)?)?, head_means))
    }

    /// One sequence's attention from its rows' q/k/v `[1, n, (heads + 2 kv_heads) * head_dim]`:
    /// its computed K/V written into its store, `[n, heads * head_dim]` out.
    fn sequence_attention(
        &self,
        qkv: &Tensor,
        seq: &AttentionInput,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let AttentionInput {
            rows,
            kv_len,
            keys,
            values,
        } = *seq;
        let (q, k, v) = self.split_heads(qkv)?;
        let q = candle_nn::rotary_emb::rope(&q, &rows.cos, &rows.sin)?;
        let k = candle_nn::rotary_emb::rope(&k, &rows.cos, &rows.sin)?;
        match &rows.write {
            KvWrite::Run(start) => {
                keys.slice_set(&k, 2, *start)?;
                values.slice_set(&v, 2, *start)?;
            }
            KvWrite::Scatter(index) => {
                keys.scatter_set(index, &k, 2)?;
                values.scatter_set(index, &v, 2)?;
            }
        }
        let scale = (self.head_dim as f64).powf(-0.5);
        let fused = FusedAttention {
            q: &q,
            keys,
            values,
            kv_len,
            scale: scale as f32,
            causal_positions: rows.causal.then_some(rows.positions.as_slice()),
            probs_of_rows: rows.attention_pick.as_ref().map_or(&[], |(rows, _)| rows),
        };
        if fused.fusable() {
            // The kernel reads the positions itself; no mask is made for it.
            let fused = fused.forward()?;
            Ok((
                fused.out,
                rows.attention_pick.is_some().then_some(fused.head_mean),
            ))
        } else {
            self.composed_attention(&q, rows, kv_len, scale, keys, values)
        }
    }

    /// `forward`'s attention through candle's ops (f16/bf16 compute): `[n, hidden]` and the
    /// head-mean probabilities of the requested rows.
    fn composed_attention(
        &self,
        q: &Tensor,
        rows: &RowContext,
        kv_len: usize,
        scale: f64,
        keys: &Tensor,
        values: &Tensor,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let n = q.dim(2)?;
        let all_keys = keys.narrow(2, 0, kv_len)?;
        let all_values = values.narrow(2, 0, kv_len)?;
        // Grouped-query attention without copying K/V: fold the query heads of a group into rows.
        let group = self.num_heads / self.num_kv_heads;
        let q = q.reshape((1, self.num_kv_heads, group * n, self.head_dim))?;
        let scores = q
            .matmul(&all_keys.t()?)?
            .reshape((1, self.num_heads, n, kv_len))?;
        let probs = scaled_softmax(&scores, scale, rows.mask(kv_len, q.device())?)?;
        let head_mean = match &rows.attention_pick {
            Some((pick, _)) => {
                let pick = Tensor::new(pick.as_slice(), q.device())?;
                Some(head_mean(&probs)?.index_select(&pick, 0)?)
            }
            None => None,
        };
        let probs =
            probs
                .to_dtype(q.dtype())?
                .reshape((1, self.num_kv_heads, group * n, kv_len))?;
        let out = probs
            .matmul(&all_values)?
            .reshape((1, self.num_heads, n, self.head_dim))?
            .transpose(1, 2)?
            .reshape((n, self.num_heads * self.head_dim))?;
        Ok((out, head_mean))
    }

    /// Causal attention over whole sequences `[b, t, hidden]` without a store, through
    /// differentiable ops only (candle's fused rope and softmax have no backward pass).
    pub(super) fn forward_train(
        &self,
        xs: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: &Tensor,
    ) -> Result<Tensor> {
        let (b, t, _) = xs.dims3()?;
        let (q, k, v) = self.split_heads(&self.qkv_proj.forward(xs)?)?;
        let q = candle_nn::rotary_emb::rope_slow(&q, cos, sin)?;
        let k = candle_nn::rotary_emb::rope_slow(&k, cos, sin)?;
        let group = self.num_heads / self.num_kv_heads;
        let q = q.reshape((b, self.num_kv_heads, group * t, self.head_dim))?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let scores = (q.matmul(&k.t()?)? * scale)?
            .reshape((b, self.num_heads, t, t))?
            .broadcast_add(mask)?;
        let probs = candle_nn::ops::softmax(&scores, D::Minus1)?.reshape((
            b,
            self.num_kv_heads,
            group * t,
            t,
        ))?;
        let out = probs
            .matmul(&v)?
            .reshape((b, self.num_heads, t, self.head_dim))?
            .transpose(1, 2)?
            .reshape((b, t, self.num_heads * self.head_dim))?;
        self.o_proj.forward(&out)
    }
}

/// Mean over heads of `[1, heads, n, kv_len]` probabilities, as one vectorized matmul.
fn head_mean(probs: &Tensor) -> Result<Tensor> {
    let (_, heads, n, kv_len) = probs.dims4()?;
    let weights = Tensor::full(1f32 / heads as f32, (1, heads), probs.device())?;
    weights
        .matmul(&probs.reshape((heads, n * kv_len))?)?
        .reshape((n, kv_len))
}
