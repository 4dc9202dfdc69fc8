//! Scaled dot-product attention for inference on the CPU, in one parallel pass.
//!
//! Each task takes one head and a block of query rows: its scores `q k^T` by gemm, the
//! (causal) softmax on [`vexp`]'s exp, and `p v`, written where the output projection reads
//! it. candle's path runs a batched matmul per product (two thread-pool barriers per head),
//! a score tensor for the whole layer, a softmax pass over it and a transpose copy; the
//! batched 16-head `q k^T` of the prefill ran at 68 GFLOP/s against the GEMM's 160 here.

use candle_core::{DType, Device, Layout, Result, Storage, Tensor};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

use super::{native_kernels, vexp};

/// Query rows per task: blocks of the prefill's ~280 rows keep every thread busy and the
/// scores of one task (`QUERY_BLOCK x kv_len`) in the L2 cache.
const QUERY_BLOCK: usize = 64;

/// Attention of every head of `q` over the first `kv_len` positions of a K/V store.
pub struct Attention<'a> {
    /// `[1, heads, n, head_dim]`.
    pub q: &'a Tensor,
    /// `[1, kv_heads, capacity, head_dim]`, row = position; `heads` a multiple of `kv_heads`.
    pub keys: &'a Tensor,
    pub values: &'a Tensor,
    pub kv_len: usize,
    pub scale: f32,
    /// The position of each query row: it sees the keys at positions up to its own (causal).
    /// `None`: every row sees all `kv_len`.
    pub causal_positions: Option<&'a [u32]>,
    /// Query rows (indices into `n`) whose probabilities are returned, averaged over heads.
    pub probs_of_rows: &'a [u32],
}

pub struct AttentionOutput {
    /// `[n, heads * head_dim]`, each row the heads side by side.
    pub out: Tensor,
    /// `[probs_of_rows.len(), kv_len]`.
    pub head_mean: Tensor,
}

/// One task's output rows and its head's probabilities of the requested rows.
struct Block {
    head: usize,
    first_row: usize,
    out: Vec<f32>,
    /// `(index into probs_of_rows, probabilities)`.
    picked: Vec<(usize, Vec<f32>)>,
}

impl Attention<'_> {
    /// Whether the one-pass kernel takes these inputs: f32 on the CPU, one sequence, no
    /// gradient. Anything else goes through candle's ops.
    pub fn fusable(&self) -> bool {
        [self.q, self.keys, self.values].iter().all(|t| {
            t.dtype() == DType::F32
                && native_kernels(t)
                && !t.track_op()
                && t.dims().first() == Some(&1)
        })
    }

    pub fn forward(&self) -> Result<AttentionOutput> {
        let (_, heads, n, head_dim) = self.q.dims4()?;
        let (_, kv_heads, capacity, kv_dim) = self.keys.dims4()?;
        if kv_dim != head_dim
            || self.values.dims() != self.keys.dims()
            || kv_heads == 0
            || heads % kv_heads != 0
            || self.kv_len == 0
            || self.kv_len > capacity
            || self.causal_positions.is_some_and(|p| p.len() != n)
            || self.probs_of_rows.iter().any(|&r| r as usize >= n)
        {
            candle_core::bail!(
                "attention: q {:?} over {} of K/V {:?}",
                self.q.dims(),
                self.kv_len,
                self.keys.dims()
            );
        }
        let (q, q_layout) = self.q.storage_and_layout();
        let (k, k_layout) = self.keys.storage_and_layout();
        let (v, v_layout) = self.values.storage_and_layout();
        let q = f32_slice(&q, q_layout)?;
        let k = f32_slice(&k, k_layout)?;
        let v = f32_slice(&v, v_layout)?;
        let group = heads / kv_heads;
        let row_blocks = n.div_ceil(QUERY_BLOCK);
        let blocks: Vec<Block> = (0..heads * row_blocks)
            .into_par_iter()
            .map(|task| {
                let (head, first_row) = (task / row_blocks, task % row_blocks * QUERY_BLOCK);
                let rows = QUERY_BLOCK.min(n - first_row);
                let kv = head / group * capacity * head_dim;
                self.block(
                    head,
                    first_row,
                    &q[(head * n + first_row) * head_dim..][..rows * head_dim],
                    &k[kv..][..self.kv_len * head_dim],
                    &v[kv..][..self.kv_len * head_dim],
                    head_dim,
                )
            })
            .collect();
        let width = heads * head_dim;
        let mut out = vec![0f32; n * width];
        let mut head_mean = vec![0f32; self.probs_of_rows.len() * self.kv_len];
        let share = 1.0 / heads as f32;
        for block in blocks {
            for (i, row) in block.out.chunks_exact(head_dim).enumerate() {
                let at = (block.first_row + i) * width + block.head * head_dim;
                out[at..at + head_dim].copy_from_slice(row);
            }
            for (pick, probs) in block.picked {
                let mean = &mut head_mean[pick * self.kv_len..][..self.kv_len];
                for (m, p) in mean.iter_mut().zip(probs) {
                    *m += p * share;
                }
            }
        }
        let device = Device::Cpu;
        Ok(AttentionOutput {
            out: Tensor::from_vec(out, (n, width), &device)?,
            head_mean: Tensor::from_vec(
                head_mean,
                (self.probs_of_rows.len(), self.kv_len),
                &device,
            )?,
        })
    }

    /// `rows` query rows of one head from `first_row` on, against that head's keys and values
    /// (`[kv_len, head_dim]` each).
    fn block(
        &self,
        head: usize,
        first_row: usize,
        q: &[f32],
        keys: &[f32],
        values: &[f32],
        head_dim: usize,
    ) -> Block {
        let kv_len = self.kv_len;
        let rows = q.len() / head_dim;
        let mut scores = vec![0f32; rows * kv_len];
        // The keys read as their transpose `[head_dim, kv_len]`.
        product(
            &mut scores,
            kv_len,
            (q, head_dim, 1),
            (keys, 1, head_dim),
            head_dim,
        );
        let softmax_row = vexp::softmax_row();
        let mut probs = vec![0f32; rows * kv_len];
        for (i, (p, s)) in probs
            .chunks_exact_mut(kv_len)
            .zip(scores.chunks_exact(kv_len))
            .enumerate()
        {
            // Keys past the row's own position get probability 0.
            let visible = self
                .causal_positions
                .map_or(kv_len, |pos| (pos[first_row + i] as usize + 1).min(kv_len));
            softmax_row(self.scale, &s[..visible], None, &mut p[..visible]);
        }
        let mut out = vec![0f32; rows * head_dim];
        product(
            &mut out,
            head_dim,
            (&probs, kv_len, 1),
            (values, head_dim, 1),
            kv_len,
        );
        let picked = self
            .probs_of_rows
            .iter()
            .enumerate()
            .filter_map(|(pick, &row)| {
                let i = (row as usize)
                    .checked_sub(first_row)
                    .filter(|&i| i < rows)?;
                Some((pick, probs[i * kv_len..(i + 1) * kv_len].to_vec()))
            })
            .collect();
        Block {
            head,
            first_row,
            out,
            picked,
        }
    }
}

/// `dst [m, n] = a [m, k] b [k, n]` on this thread, `dst` row-major, `a` and `b` as
/// `(values, row stride, column stride)`.
fn product(
    dst: &mut [f32],
    n: usize,
    a: (&[f32], usize, usize),
    b: (&[f32], usize, usize),
    k: usize,
) {
    let m = dst.len() / n;
    let last = |(values, rs, cs): (&[f32], usize, usize), rows: usize, cols: usize| {
        assert!(
            (rows - 1) * rs + (cols - 1) * cs < values.len(),
            "attention: product out of bounds"
        );
    };
    last(a, m, k);
    last(b, k, n);
    // SAFETY: every index gemm reads is within `a` and `b` (checked above) and it writes the
    // `m x n` of `dst`.
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.0.as_ptr(),
            a.2 as isize,
            a.1 as isize,
            b.0.as_ptr(),
            b.2 as isize,
            b.1 as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        )
    }
}

/// `[n, kv_len]` additive mask: a row at position p sees keys at positions <= p (`None`
/// where every row sees them all), for candle's composed attention.
pub fn causal_mask(
    positions: &[u32],
    kv_len: usize,
    causal: bool,
    device: &Device,
) -> Result<Option<Tensor>> {
    if !causal || positions.iter().all(|&p| p as usize + 1 >= kv_len) {
        return Ok(None);
    }
    let mask: Vec<f32> = positions
        .iter()
        .flat_map(|&p| {
            (0..kv_len).map(move |j| {
                if j <= p as usize {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
        })
        .collect();
    Ok(Some(Tensor::from_vec(
        mask,
        (positions.len(), kv_len),
        device,
    )?))
}

/// The contiguous f32 values of a CPU tensor.
fn f32_slice<'a>(storage: &'a Storage, layout: &Layout) -> Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (Storage::Cpu(cpu), Some((start, end))) => Ok(&cpu.as_slice::<f32>()?[start..end]),
        _ => candle_core::bail!("attention: inputs must be contiguous CPU tensors"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::D;

    /// candle's ops: `softmax(q k^T * scale + mask) v` per head.
    fn composed(
        q: &Tensor,
        keys: &Tensor,
        values: &Tensor,
        kv_len: usize,
        scale: f64,
        causal: Option<&[u32]>,
    ) -> Result<(Tensor, Tensor)> {
        let (_, heads, n, head_dim) = q.dims4()?;
        let kv_heads = keys.dim(1)?;
        let group = heads / kv_heads;
        let expand = |t: &Tensor| -> Result<Tensor> {
            let t = t.narrow(2, 0, kv_len)?;
            let parts: Vec<Tensor> = (0..heads)
                .map(|h| t.narrow(1, h / group, 1))
                .collect::<Result<_>>()?;
            Tensor::cat(&parts, 1)
        };
        let (k, v) = (expand(keys)?, expand(values)?);
        let mut scores = (q.matmul(&k.t()?)? * scale)?;
        let mask = causal_mask(causal.unwrap_or(&[]), kv_len, causal.is_some(), q.device())?;
        if let Some(mask) = mask {
            scores = scores.broadcast_add(&mask)?;
        }
        let probs = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let out = probs
            .matmul(&v)?
            .transpose(1, 2)?
            .reshape((n, heads * head_dim))?;
        Ok((out, probs.mean(1)?.squeeze(0)?))
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.max_all()?.to_scalar::<f32>()
    }

    #[test]
    fn equals_the_composed_ops_causal_or_not_grouped_or_not() -> Result<()> {
        let dev = Device::Cpu;
        // More rows than a block, a store longer than kv_len, rows at the end of the sequence.
        for (heads, kv_heads, n, kv_len) in [(4, 4, 70, 90), (6, 2, 3, 41), (2, 1, 1, 17)] {
            let (head_dim, capacity) = (16, kv_len + 5);
            let q = Tensor::randn(0f32, 1., (1, heads, n, head_dim), &dev)?;
            let keys = Tensor::randn(0f32, 1., (1, kv_heads, capacity, head_dim), &dev)?;
            let values = Tensor::randn(0f32, 1., (1, kv_heads, capacity, head_dim), &dev)?;
            let positions: Vec<u32> = ((kv_len - n) as u32..kv_len as u32).collect();
            let rows: Vec<u32> = vec![0, n as u32 - 1];
            for causal in [None, Some(positions.as_slice())] {
                let ours = Attention {
                    q: &q,
                    keys: &keys,
                    values: &values,
                    kv_len,
                    scale: 0.25,
                    causal_positions: causal,
                    probs_of_rows: &rows,
                }
                .forward()?;
                let (out, probs) = composed(&q, &keys, &values, kv_len, 0.25, causal)?;
                let picked = probs.index_select(&Tensor::new(rows.as_slice(), &dev)?, 0)?;
                let what = format!(
                    "{heads}/{kv_heads} heads, {n} rows, causal {}",
                    causal.is_some()
                );
                assert!(max_diff(&ours.out, &out)? < 1e-5, "{what}: output");
                assert!(
                    max_diff(&ours.head_mean, &picked)? < 1e-6,
                    "{what}: head mean"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn inputs_that_do_not_fit_are_refused() -> Result<()> {
        let dev = Device::Cpu;
        let q = Tensor::zeros((1, 4, 3, 8), DType::F32, &dev)?;
        let kv = Tensor::zeros((1, 3, 10, 8), DType::F32, &dev)?;
        let attention = Attention {
            q: &q,
            keys: &kv,
            values: &kv,
            kv_len: 10,
            scale: 1.0,
            causal_positions: None,
            probs_of_rows: &[],
        };
        // 4 query heads do not group over 3 K/V heads.
        assert!(attention.forward().is_err());
        Ok(())
    }
}
