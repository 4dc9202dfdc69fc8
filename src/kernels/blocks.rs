//! Products with weights in ggml blocks (q8_0, q4k), on rayon's pool, on kernels of our own.
//!
//! - q8_0: decoding's few rows take integer block dot products ([`q8_0`]): reading fewer
//!   bytes is the whole gain there. A prefill's many rows are compute-bound: bands of weight
//!   rows are dequantized into a buffer that stays in cache and multiplied by the f32 GEMM.
//!   That keeps the arithmetic of the reference (weights rounded to the blocks, activations in
//!   float), which an int8 GEMM on quantized activations does not: ours flipped a golden token
//!   of margin 0.12, and on AVX-512 it was slower than the f32 GEMM (525-564 against 385 ms
//!   for mid's q8_0 prefill).
//! - q4k: every row count takes the interleaved integer tiles ([`q4k`]), activations in 8
//!   bits as llama.cpp and candle run q4k: dequantizing 4-bit weights for the f32 GEMM cost
//!   more than the GEMM saved.

use candle_core::quantized::GgmlDType;
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::interleaved::{Groups, GROUP_ROWS};
use super::{contiguous_f32, q4k, q8_0, SharedOut};

/// From this many input rows on, a product is a prefill's: compute-bound, not bound by the
/// weights' bytes.
pub(super) const PREFILL_ROWS: usize = 16;

/// Dequantized weights per band of the prefill's GEMM (1 MB of f32: within L2 beside the
/// GEMM's packed panels).
const GEMM_BAND_WEIGHTS: usize = 1 << 18;

/// A `[rows, cols]` weight in ggml blocks, multiplied on the kernels the module names.
///
/// Not a `QTensor`: on x86 a `QTensor` keeps a repacked copy of q4k blocks beside the blocks
/// from its first product on (+1.3x the blocks' bytes: 12.8 GB peak for the 7B instead of
/// 7.4), which a model that is quantized to fit cannot afford. Here the blocks (interleaved
/// at load) are the only copy.
pub struct BlockWeight {
    blocks: Blocks,
}

enum Blocks {
    Q8_0(Groups),
    Q4k(Groups),
}

impl Blocks {
    fn groups(&self) -> &Groups {
        match self {
            Self::Q8_0(groups) | Self::Q4k(groups) => groups,
        }
    }
}

impl BlockWeight {
    /// `[rows, cols]` weights in `dtype` blocks, bytes as ggml lays them out.
    pub fn from_bytes(bytes: &[u8], rows: usize, cols: usize, dtype: GgmlDType) -> Result<Self> {
        if !cols.is_multiple_of(dtype.block_size()) {
            candle_core::bail!(
                "{dtype:?} blocks hold {} weights: a width of {cols} is not a multiple",
                dtype.block_size()
            );
        }
        let expected = rows * cols / dtype.block_size() * dtype.type_size();
        if bytes.len() != expected {
            candle_core::bail!(
                "{} bytes of {dtype:?} blocks for [{rows}, {cols}] weights (expected {expected})",
                bytes.len()
            );
        }
        let blocks = match dtype {
            GgmlDType::Q8_0 => Blocks::Q8_0(q8_0::interleave(bytes, rows, cols)),
            GgmlDType::Q4K => Blocks::Q4k(q4k::interleave(bytes, rows, cols)),
            other => candle_core::bail!("no quantized product for {other:?}"),
        };
        Ok(Self { blocks })
    }

    /// `(rows, cols)`: `(out, in)`.
    pub fn dims(&self) -> (usize, usize) {
        self.blocks.groups().dims()
    }

    pub fn size_in_bytes(&self) -> usize {
        self.blocks.groups().size_in_bytes()
    }

    /// `xs W^T` for `xs` `[m, cols]` f32: the activations quantized to the blocks' dot type.
    pub fn matmul(&self, xs: &Tensor) -> Result<Tensor> {
        xs.contiguous()?.apply_op1_no_bwd(self)
    }
}

/// `out = xs W^T` for a prefill's `m` rows of q8_0 `weights`: bands of weight rows, in
/// parallel, each dequantized into its thread's buffer and multiplied by the f32 GEMM into
/// its columns of `out`. Nothing the size of the weight is ever written (a whole
/// dequantized copy was ~411 MB a prefill at mid, fresh pages every time).
fn banded_gemm(weights: &Groups, m: usize, xs: &[f32], out: &mut [f32]) {
    let (n, k) = weights.dims();
    let band_rows = (GEMM_BAND_WEIGHTS / k)
        .clamp(16, n.max(16))
        .next_multiple_of(16);
    let dst = SharedOut(out.as_mut_ptr());
    let band_bytes = band_rows / GROUP_ROWS * weights.group_bytes();
    weights
        .bytes()
        .par_chunks(band_bytes)
        .enumerate()
        .for_each(|(band, groups)| {
            BAND.with_borrow_mut(|buffer| {
                let first = band * band_rows;
                buffer.resize(groups.len() / weights.group_bytes() * GROUP_ROWS * k, 0.0);
                q8_0::dequantize_groups(groups, k, buffer);
                // The last group's padding rows are dequantized, never multiplied.
                let rows = band_rows.min(n - first);
                // SAFETY: gemm reads `xs` ([m, k] row-major) and the band ([rows, k]
                // row-major, read as its transpose) within their lengths, and writes the
                // band's own `rows` columns of `out` ([m, n] row-major): no other task
                // writes them.
                unsafe {
                    gemm::gemm(
                        m,
                        rows,
                        k,
                        dst.at(first),
                        1,
                        n as isize,
                        false,
                        xs.as_ptr(),
                        1,
                        k as isize,
                        buffer.as_ptr(),
                        k as isize,
                        1,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    )
                }
            })
        })
}

thread_local! {
    /// A band of dequantized weights, reused by each of the pool's threads.
    static BAND: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl CustomOp1 for BlockWeight {
    fn name(&self) -> &'static str {
        "quantized-matmul"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (m, k) = layout.shape().dims2()?;
        let (n, cols) = self.dims();
        if k != cols {
            candle_core::bail!("quantized-matmul: [{m}, {k}] input for [{n}, {cols}] weights");
        }
        let xs = contiguous_f32(storage, layout, "quantized-matmul")?;
        let mut out = vec![0f32; m * n];
        match &self.blocks {
            Blocks::Q8_0(weights) if m >= PREFILL_ROWS => banded_gemm(weights, m, xs, &mut out),
            Blocks::Q8_0(weights) => {
                let activations = q8_0::Activations::quantize(xs, k);
                q8_0::matmul(q8_0::Isa::best(), weights, &activations, &mut out)
            }
            Blocks::Q4k(weights) => {
                let activations = q4k::Activations::quantize(xs, k);
                q4k::matmul(q4k::Isa::best(), weights, &activations, &mut out)
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::quant::{quantize_rows, LlmQuant};
    use candle_core::Device;

    #[test]
    fn q4k_and_q8_0_decoding_equal_candles_products_and_q8_0_prefill_the_rounded_weights(
    ) -> Result<()> {
        // Columns that fill neither a band nor a tile; at 4096 wide a q8_0 prefill's bands are
        // 64 rows, so 301 rows end in a partial one.
        let n = 301;
        for (m, k) in [(1, 512), (3, 512), (PREFILL_ROWS + 5, 4096)] {
            let w = Tensor::randn(0f32, 1., (n, k), &Device::Cpu)?;
            let xs = Tensor::randn(0f32, 1., (m, k), &Device::Cpu)?;
            for quant in LlmQuant::ALL {
                let q = quantize_rows(&w, quant)?;
                let weight = BlockWeight::from_bytes(&q.data()?, n, k, quant.ggml())?;
                let ours = weight.matmul(&xs)?.flatten_all()?.to_vec1::<f32>()?;
                // q8_0's prefill: float activations against the rounded weights in f32;
                // anything else: activations quantized to the blocks' dot type, against
                // candle's kernels.
                let (reference, tolerance) = if quant == LlmQuant::Q8_0 && m >= PREFILL_ROWS {
                    let rounded = q.dequantize(&Device::Cpu)?;
                    (
                        xs.matmul(&rounded.t()?)?.flatten_all()?.to_vec1::<f32>()?,
                        1e-4,
                    )
                } else {
                    let mut candle = vec![0f32; m * n];
                    let x = xs.flatten_all()?.to_vec1::<f32>()?;
                    let blocks = quant.ggml().from_data(q.data()?);
                    blocks.matmul_t((m, k, n), &x, &mut candle)?;
                    (candle, 1e-5)
                };
                // Summation order differs: bounded relative to the outputs' size (a value
                // near zero is the difference of terms that size).
                let rms =
                    (reference.iter().map(|v| v * v).sum::<f32>() / reference.len() as f32).sqrt();
                for (i, (a, b)) in ours.iter().zip(&reference).enumerate() {
                    assert!(
                        (a - b).abs() <= tolerance * b.abs().max(rms),
                        "{quant}, {m} rows, value {i}: {a} vs {b}"
                    );
                }
            }
        }
        Ok(())
    }
}
