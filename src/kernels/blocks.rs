//! Products with weights in ggml blocks (q8_0, q4k), on rayon's pool. Decoding's few rows
//! take integer block dot products (ours for q8_0, [`q8_0`]; candle's for q4k): reading
//! fewer bytes is the whole gain there. A prefill's many rows are compute-bound: bands of
//! weight rows are dequantized into a buffer that stays in cache and multiplied by the f32
//! GEMM. That keeps the arithmetic of the reference (weights rounded to the blocks,
//! activations in float), which an int8 GEMM on quantized activations does not: ours flipped
//! a golden token of margin 0.12, and on AVX-512 it was slower than the f32 GEMM (525-564
//! against 385 ms for mid's q8_0 prefill).

use std::borrow::Cow;

use candle_core::quantized::k_quants::{BlockQ4K, GgmlType};
use candle_core::quantized::{GgmlDType, QuantizedType};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::dequantize::dequantize;
use super::{contiguous_f32, q8_0};

/// From this many input rows on, a product is a prefill's: compute-bound, not bound by the
/// weights' bytes.
pub(super) const PREFILL_ROWS: usize = 16;

/// Dequantized weights per band of the prefill's GEMM (1 MB of f32: within L2 beside the
/// GEMM's packed panels).
const GEMM_BAND_WEIGHTS: usize = 1 << 18;

/// Output columns (weight rows) per task of the quantized product: a multiple of 4 for the
/// four-column dot kernels, small enough that a 1024-wide layer still splits 8 ways.
const DOT_BAND_COLUMNS: usize = 128;

/// A `[rows, cols]` weight in ggml blocks, multiplied on the kernels the module names.
///
/// Not a `QTensor`: on x86 a `QTensor` keeps a repacked copy of q4k blocks beside the blocks
/// from its first product on (+1.3x the blocks' bytes: 12.8 GB peak for the 7B instead of
/// 7.4), which a model that is quantized to fit cannot afford.
pub struct BlockWeight {
    blocks: Box<dyn QuantizedType>,
    rows: usize,
    cols: usize,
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
        let blocks = dtype.from_data(Cow::Borrowed(bytes));
        Ok(Self { blocks, rows, cols })
    }

    /// `(rows, cols)`: `(out, in)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.rows, self.cols)
    }

    pub fn size_in_bytes(&self) -> usize {
        self.blocks.storage_size_in_bytes()
    }

    fn bytes(&self) -> &[u8] {
        // SAFETY: the pointer and length describe the blocks this struct owns, borrowed for as
        // long as `self` (candle's `QTensor::data` reads its storage the same way).
        unsafe {
            std::slice::from_raw_parts(self.blocks.as_ptr(), self.blocks.storage_size_in_bytes())
        }
    }

    /// `xs W^T` for `xs` `[m, cols]` f32: the activations quantized to the blocks' dot type.
    pub fn matmul(&self, xs: &Tensor) -> Result<Tensor> {
        xs.contiguous()?.apply_op1_no_bwd(self)
    }

    /// The blocks as the ggml type `T` they are stored in.
    fn typed<T: GgmlType>(&self) -> Result<&[T]> {
        let bytes = self.bytes();
        let count = bytes.len() / std::mem::size_of::<T>();
        if T::DTYPE != self.blocks.dtype()
            || count * T::BLCK_SIZE != self.rows * self.cols
            || bytes.as_ptr().align_offset(std::mem::align_of::<T>()) != 0
        {
            candle_core::bail!(
                "blocks of {:?} are not [{}, {}] {:?} weights",
                self.blocks.dtype(),
                self.rows,
                self.cols,
                T::DTYPE
            );
        }
        // SAFETY: the bytes are candle's own `Vec<T>` of this dtype (checked above: dtype,
        // length and alignment), borrowed for as long as `self`.
        Ok(unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast::<T>(), count) })
    }

    /// `out = xs W^T` for a prefill's `m` rows: bands of weight rows, in parallel, each
    /// dequantized into its thread's buffer and multiplied by the f32 GEMM into its columns of
    /// `out`. Nothing the size of the weight is ever written (a whole dequantized copy was
    /// ~411 MB a prefill at mid, fresh pages every time).
    fn banded_gemm(&self, m: usize, xs: &[f32], out: &mut [f32]) -> Result<()> {
        let (n, k) = (self.rows, self.cols);
        let dtype = self.blocks.dtype();
        let row_bytes = k / dtype.block_size() * dtype.type_size();
        let band_rows = (GEMM_BAND_WEIGHTS / k)
            .clamp(16, n.max(16))
            .next_multiple_of(16);
        let dst = SharedOut(out.as_mut_ptr());
        self.bytes()
            .par_chunks(band_rows * row_bytes)
            .enumerate()
            .try_for_each(|(band, blocks)| {
                BAND.with_borrow_mut(|buffer| {
                    let rows = blocks.len() / row_bytes;
                    buffer.resize(rows * k, 0.0);
                    dequantize(dtype, blocks, buffer)?;
                    // SAFETY: gemm reads `xs` ([m, k] row-major) and the band ([rows, k]
                    // row-major, read as its transpose) within their lengths, and writes the
                    // band's own `rows` columns of `out` ([m, n] row-major): no other task
                    // writes them.
                    unsafe {
                        gemm::gemm(
                            m,
                            rows,
                            k,
                            dst.at(band * band_rows),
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
                    Ok(())
                })
            })
    }

    /// `out = xs W^T` for `m` rows of `xs`: each row quantized once to the blocks' dot type,
    /// bands of output columns in parallel on rayon's pool, where every other kernel runs
    /// (candle's own product takes its barrier pool, whose spinning workers compete with
    /// rayon's for the cores).
    fn product<T: GgmlType>(&self, m: usize, xs: &[f32], out: &mut [f32]) -> Result<()> {
        let weights = self.typed::<T>()?;
        let row_blocks = self.cols / T::BLCK_SIZE;
        let mut lhs = vec![T::VecDotType::zeros(); m * row_blocks];
        for (x, q) in xs
            .chunks_exact(self.cols)
            .zip(lhs.chunks_exact_mut(row_blocks))
        {
            T::VecDotType::from_float(x, q);
        }
        let k = self.cols;
        let column = |j: usize| &weights[j * row_blocks..(j + 1) * row_blocks];
        // Column-major, so that a band of output columns is one slice.
        let mut by_column = vec![0f32; self.rows * m];
        by_column
            .par_chunks_mut(DOT_BAND_COLUMNS * m)
            .enumerate()
            .for_each(|(band, dst)| {
                let first = band * DOT_BAND_COLUMNS;
                let columns = dst.len() / m;
                for (i, row) in lhs.chunks_exact(row_blocks).enumerate() {
                    let mut j = 0;
                    while j + 4 <= columns {
                        let c = first + j;
                        let (d0, d1, d2, d3) = T::vec_dot_4(
                            k,
                            column(c),
                            column(c + 1),
                            column(c + 2),
                            column(c + 3),
                            row,
                        );
                        for (o, d) in [d0, d1, d2, d3].into_iter().enumerate() {
                            dst[(j + o) * m + i] = d;
                        }
                        j += 4;
                    }
                    for j in j..columns {
                        dst[j * m + i] = T::vec_dot(k, column(first + j), row);
                    }
                }
            });
        for (j, col) in by_column.chunks_exact(m).enumerate() {
            for (i, &v) in col.iter().enumerate() {
                out[i * self.rows + j] = v;
            }
        }
        Ok(())
    }
}

thread_local! {
    /// A band of dequantized weights, reused by each of the pool's threads.
    static BAND: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The output the bands write into, each its own columns.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);

// SAFETY: the tasks that share it write disjoint columns (see `banded_gemm`).
unsafe impl Send for SharedOut {}
unsafe impl Sync for SharedOut {}

impl SharedOut {
    fn at(self, column: usize) -> *mut f32 {
        self.0.wrapping_add(column)
    }
}

impl CustomOp1 for BlockWeight {
    fn name(&self) -> &'static str {
        "quantized-matmul"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (m, k) = layout.shape().dims2()?;
        if k != self.cols {
            candle_core::bail!(
                "quantized-matmul: [{m}, {k}] input for [{}, {}] weights",
                self.rows,
                self.cols
            );
        }
        let xs = contiguous_f32(storage, layout, "quantized-matmul")?;
        let mut out = vec![0f32; m * self.rows];
        match (self.blocks.dtype(), m >= PREFILL_ROWS) {
            (GgmlDType::Q8_0 | GgmlDType::Q4K, true) => self.banded_gemm(m, xs, &mut out)?,
            (GgmlDType::Q8_0, false) => {
                let activations = q8_0::Activations::quantize(xs, k);
                let isa = q8_0::Isa::best();
                q8_0::matmul(isa, self.bytes(), self.rows, &activations, &mut out)
            }
            (GgmlDType::Q4K, false) => self.product::<BlockQ4K>(m, xs, &mut out)?,
            other => candle_core::bail!("no quantized product for {other:?}"),
        }
        Ok((CpuStorage::F32(out), Shape::from((m, self.rows))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::quant::{quantize_rows, LlmQuant};
    use candle_core::Device;

    #[test]
    fn products_equal_candles_for_decoding_rows_and_the_rounded_weights_for_prefill_rows(
    ) -> Result<()> {
        // Columns that fill neither a band nor a quad of the four-column kernel; at 4096 wide
        // a prefill's bands are 64 rows, so 301 rows end in a partial one.
        let n = 301;
        for (m, k) in [(1, 512), (3, 512), (PREFILL_ROWS + 5, 4096)] {
            let w = Tensor::randn(0f32, 1., (n, k), &Device::Cpu)?;
            let xs = Tensor::randn(0f32, 1., (m, k), &Device::Cpu)?;
            for quant in LlmQuant::ALL {
                let q = quantize_rows(&w, quant)?;
                let weight = BlockWeight::from_bytes(&q.data()?, n, k, quant.ggml())?;
                let ours = weight.matmul(&xs)?.flatten_all()?.to_vec1::<f32>()?;
                // A prefill's float activations against the rounded weights in f32;
                // decoding's, quantized to the blocks' dot type, against candle's kernels.
                let (reference, tolerance) = if m >= PREFILL_ROWS {
                    let rounded = q.dequantize(&Device::Cpu)?;
                    (
                        xs.matmul(&rounded.t()?)?.flatten_all()?.to_vec1::<f32>()?,
                        1e-4,
                    )
                } else {
                    let mut candle = vec![0f32; m * n];
                    let x = xs.flatten_all()?.to_vec1::<f32>()?;
                    weight.blocks.matmul_t((m, k, n), &x, &mut candle)?;
                    (candle, 1e-5)
                };
                for (i, (a, b)) in ours.iter().zip(&reference).enumerate() {
                    assert!(
                        (a - b).abs() <= tolerance * b.abs().max(1.0),
                        "{quant}, {m} rows, value {i}: {a} vs {b}"
                    );
                }
            }
        }
        Ok(())
    }
}
