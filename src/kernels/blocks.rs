//! Products with weights in ggml blocks (q8_0, q4k): candle's block types and dot kernels
//! on rayon's pool, and the dequantization the prefill's GEMM takes.

use std::borrow::Cow;

use candle_core::quantized::k_quants::{BlockQ4K, BlockQ8_0, GgmlType};
use candle_core::quantized::{GgmlDType, QuantizedType};
use candle_core::{CpuStorage, CustomOp1, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::contiguous_f32;
/// Rows of weights per dequantization task.
const DEQUANTIZE_BAND_ROWS: usize = 32;

/// Output columns (weight rows) per task of the quantized product: a multiple of 4 for the
/// four-column dot kernels, small enough that a 1024-wide layer still splits 8 ways.
const DOT_BAND_COLUMNS: usize = 128;

/// A `[rows, cols]` weight in ggml blocks, multiplied with candle's block dot kernels.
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

    /// The weight in f32, bands of rows in parallel, each block decoded straight into place.
    pub fn dequantize(&self) -> Result<Tensor> {
        let mut out = vec![0f32; self.rows * self.cols];
        match self.blocks.dtype() {
            GgmlDType::Q8_0 => self.dequantize_into::<BlockQ8_0>(&mut out)?,
            GgmlDType::Q4K => self.dequantize_into::<BlockQ4K>(&mut out)?,
            other => candle_core::bail!("no dequantization for {other:?}"),
        }
        Tensor::from_vec(out, (self.rows, self.cols), &Device::Cpu)
    }

    fn dequantize_into<T: GgmlType>(&self, out: &mut [f32]) -> Result<()> {
        let blocks = self.typed::<T>()?;
        if blocks.len() * T::BLCK_SIZE != out.len() {
            candle_core::bail!("blocks of {:?} do not hold {} weights", T::DTYPE, out.len());
        }
        let band = DEQUANTIZE_BAND_ROWS * self.cols;
        out.par_chunks_mut(band)
            .zip(blocks.par_chunks(band / T::BLCK_SIZE))
            .for_each(|(dst, src)| T::to_float(src, dst));
        Ok(())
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
        match self.blocks.dtype() {
            GgmlDType::Q8_0 => self.product::<BlockQ8_0>(m, xs, &mut out)?,
            GgmlDType::Q4K => self.product::<BlockQ4K>(m, xs, &mut out)?,
            other => candle_core::bail!("no quantized product for {other:?}"),
        }
        Ok((CpuStorage::F32(out), Shape::from((m, self.rows))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::quant::{quantize_rows, LlmQuant};

    #[test]
    fn banded_dequantization_equals_candles() -> Result<()> {
        let w = Tensor::randn(0f32, 1., (100, 512), &Device::Cpu)?;
        for quant in LlmQuant::ALL {
            let q = quantize_rows(&w, quant)?;
            let ours = BlockWeight::from_bytes(&q.data()?, 100, 512, quant.ggml())?.dequantize()?;
            let candle = q.dequantize(&Device::Cpu)?;
            let diff = (ours - candle)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert_eq!(diff, 0.0, "{quant}");
        }
        Ok(())
    }

    #[test]
    fn product_on_rayon_equals_candles_quantized_matmul() -> Result<()> {
        // Columns that fill neither a band nor a quad of the four-column kernel.
        let (n, k) = (301, 512);
        let w = Tensor::randn(0f32, 1., (n, k), &Device::Cpu)?;
        for quant in LlmQuant::ALL {
            let weight =
                BlockWeight::from_bytes(&quantize_rows(&w, quant)?.data()?, n, k, quant.ggml())?;
            for m in [1, 3] {
                let xs = Tensor::randn(0f32, 1., (m, k), &Device::Cpu)?;
                let ours = weight.matmul(&xs)?.flatten_all()?.to_vec1::<f32>()?;
                let mut candle = vec![0f32; m * n];
                weight.blocks.matmul_t(
                    (m, k, n),
                    &xs.flatten_all()?.to_vec1::<f32>()?,
                    &mut candle,
                )?;
                for (i, (a, b)) in ours.iter().zip(&candle).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                        "{quant}, {m} rows, value {i}: {a} vs {b}"
                    );
                }
            }
        }
        Ok(())
    }
}
