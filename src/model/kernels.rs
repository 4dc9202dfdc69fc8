//! CPU kernels candle lacks, as custom ops (forward only: inference never needs a gradient).
//!
//! - [`Gemv`]: one row times a `[k, n]` weight. candle's GEMM packs the weight for every
//!   product and reads it at a fraction of the memory bandwidth; a decode token is exactly such
//!   products, so this one streams the weight once, split over the thread pool.
//! - [`SiluMul`]: Llama's `silu(gate) * up` over a fused `[rows, 2m]` gate/up output, in one
//!   pass and on every thread (candle's unary and binary maps run on one thread).
//! - [`transpose`]: a blocked, parallel 2-D transpose for laying out weights at load (candle's
//!   strided copy walks one element at a time, seconds for a large checkpoint).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

pub(super) fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
) -> Result<&'a [f32]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&storage.as_slice::<f32>()?[start..end]),
        None => candle_core::bail!("{op}: input must be contiguous"),
    }
}

/// `x [1, k] @ weight_t [k, n] -> [1, n]`, f32, both contiguous: each thread streams one
/// contiguous band of weight rows into its own partial sum (reads stay sequential, which a
/// column split with its page-sized strides was not), then the partials are added.
pub struct Gemv;

impl CustomOp2 for Gemv {
    fn name(&self) -> &'static str {
        "gemv"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        w: &CpuStorage,
        w_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(x, x_layout, "gemv")?;
        let w = contiguous_f32(w, w_layout, "gemv")?;
        let (k, n) = w_layout.shape().dims2()?;
        if x.len() != k {
            candle_core::bail!("gemv: input of {} values for weights [{k}, {n}]", x.len());
        }
        let axpy = axpy_kernel();
        let band = k.div_ceil(rayon::current_num_threads().max(1)).max(1);
        let partials: Vec<Vec<f32>> = x
            .par_chunks(band)
            .zip(w.par_chunks(band * n))
            .map(|(xs, rows)| {
                let mut partial = vec![0f32; n];
                for (&xi, row) in xs.iter().zip(rows.chunks_exact(n)) {
                    axpy(xi, row, &mut partial);
                }
                partial
            })
            .collect();
        let mut parts = partials.into_iter();
        let mut out = parts.next().unwrap_or_else(|| vec![0f32; n]);
        for partial in parts {
            axpy(1.0, &partial, &mut out);
        }
        Ok((CpuStorage::F32(out), Shape::from((1, n))))
    }
}

/// `silu(gate) * up` of `[rows, 2m]` (gate in the first m columns) -> `[rows, m]`, f32.
pub struct SiluMul;

impl CustomOp1 for SiluMul {
    fn name(&self) -> &'static str {
        "silu-mul"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(storage, layout, "silu-mul")?;
        let (rows, width) = layout.shape().dims2()?;
        let m = width / 2;
        let mut out = vec![0f32; rows * m];
        out.par_chunks_mut(m)
            .zip(src.par_chunks(width))
            .for_each(|(out, row)| {
                let (gate, up) = row.split_at(m);
                for ((o, &g), &u) in out.iter_mut().zip(gate).zip(up) {
                    *o = g / (1.0 + (-g).exp()) * u;
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((rows, m))))
    }
}

/// Source columns each task of the transpose takes: its 32 destination rows are written
/// front to back together, so both sides stream through the cache.
const TRANSPOSE_COLUMNS: usize = 32;

struct Transpose2d;

fn transpose_slice<T: Copy + Send + Sync + Default>(src: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut dst = vec![T::default(); rows * cols];
    dst.par_chunks_mut(TRANSPOSE_COLUMNS * rows)
        .enumerate()
        .for_each(|(block, dst)| {
            let c0 = block * TRANSPOSE_COLUMNS;
            let width = dst.len() / rows;
            for (r, row) in src.chunks_exact(cols).enumerate() {
                for (c, &v) in row[c0..c0 + width].iter().enumerate() {
                    dst[c * rows + r] = v;
                }
            }
        });
    dst
}

impl CustomOp1 for Transpose2d {
    fn name(&self) -> &'static str {
        "transpose-2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (rows, cols) = layout.shape().dims2()?;
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("transpose-2d: input must be contiguous");
        };
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(transpose_slice(&v[start..end], rows, cols)),
            CpuStorage::F16(v) => CpuStorage::F16(transpose_slice(&v[start..end], rows, cols)),
            CpuStorage::BF16(v) => CpuStorage::BF16(transpose_slice(&v[start..end], rows, cols)),
            other => {
                use candle_core::backend::BackendStorage;
                candle_core::bail!("transpose-2d: unsupported dtype {:?}", other.dtype())
            }
        };
        Ok((out, Shape::from((cols, rows))))
    }
}

/// `t^T` of a 2-D tensor, materialized contiguous.
pub fn transpose(t: &Tensor) -> Result<Tensor> {
    let float = matches!(t.dtype(), DType::F32 | DType::F16 | DType::BF16);
    if t.device().is_cpu() && float && t.rank() == 2 && !t.track_op() {
        t.contiguous()?.apply_op1_no_bwd(&Transpose2d)
    } else {
        t.t()?.contiguous()
    }
}

/// `silu(gate) * up` of `[.., 2m]` (gate in the first half): one parallel pass for f32 on the
/// CPU, the composed (differentiable) ops otherwise.
pub fn silu_mul(gate_up: &Tensor) -> Result<Tensor> {
    let width = gate_up.dim(D::Minus1)?;
    let m = width / 2;
    if gate_up.track_op() || gate_up.dtype() != DType::F32 || !gate_up.device().is_cpu() {
        return gate_up.narrow(D::Minus1, 0, m)?.silu()? * gate_up.narrow(D::Minus1, m, m)?;
    }
    let mut dims = gate_up.dims().to_vec();
    *dims.last_mut().expect("a last dim") = m;
    gate_up
        .reshape(((), width))?
        .contiguous()?
        .apply_op1_no_bwd(&SiluMul)?
        .reshape(dims)
}

type Axpy = fn(f32, &[f32], &mut [f32]);

/// `out += a * x`, chosen once per product for this CPU.
fn axpy_kernel() -> Axpy {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the features the function is compiled for were detected at run time.
            return |a, x, out| unsafe { axpy_avx2(a, x, out) };
        }
    }
    axpy_portable
}

fn axpy_portable(a: f32, x: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o += a * v;
    }
}

/// The same loop, compiled for AVX2 + FMA (the default target stops at SSE2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn axpy_avx2(a: f32, x: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = a.mul_add(v, *o);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn gemv_matches_matmul() -> Result<()> {
        let dev = Device::Cpu;
        // Rows that do not split evenly over the threads.
        let (k, n) = (77, 1203);
        let x = Tensor::randn(0f32, 1., (1, k), &dev)?;
        let w = Tensor::randn(0f32, 1., (k, n), &dev)?;
        let ours = x.apply_op2_no_bwd(&w, &Gemv)?;
        let reference = x.matmul(&w)?;
        let err = (ours - reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-4, "max |diff| {err}");
        Ok(())
    }

    #[test]
    fn transpose_matches_strided_copy() -> Result<()> {
        // Sides that are not multiples of the tile.
        let t = Tensor::randn(0f32, 1., (45, 70), &Device::Cpu)?;
        let expected = t.t()?.contiguous()?.to_vec2::<f32>()?;
        assert_eq!(transpose(&t)?.to_vec2::<f32>()?, expected);
        let half = t.to_dtype(DType::BF16)?;
        assert_eq!(
            transpose(&half)?.to_dtype(DType::F32)?.to_vec2::<f32>()?,
            half.t()?
                .contiguous()?
                .to_dtype(DType::F32)?
                .to_vec2::<f32>()?
        );
        Ok(())
    }

    #[test]
    fn silu_mul_matches_composed_ops() -> Result<()> {
        let dev = Device::Cpu;
        let gate_up = Tensor::randn(0f32, 2., (5, 2 * 37), &dev)?;
        let (gate, up) = (gate_up.narrow(1, 0, 37)?, gate_up.narrow(1, 37, 37)?);
        let reference = (candle_nn::ops::silu(&gate)? * up)?;
        let err = (silu_mul(&gate_up)? - reference)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(err < 1e-6, "max |diff| {err}");
        Ok(())
    }
}
