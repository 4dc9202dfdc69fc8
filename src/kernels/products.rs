//! One-row products: the decode GEMV and the LM head's row-dot, streaming their weights.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape};
use rayon::prelude::*;

use super::{contiguous_f32, cpu};

/// One row `x` of `k` values and a weight, both contiguous f32.
fn one_row_inputs<'a>(
    op: &str,
    (x, x_layout): (&'a CpuStorage, &Layout),
    (w, w_layout): (&'a CpuStorage, &Layout),
    k: usize,
) -> Result<(&'a [f32], &'a [f32])> {
    let x = contiguous_f32(x, x_layout, op)?;
    if x.len() != k {
        candle_core::bail!(
            "{op}: input of {} values for weights {:?}",
            x.len(),
            w_layout.dims()
        );
    }
    Ok((x, contiguous_f32(w, w_layout, op)?))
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
        let (k, n) = w_layout.shape().dims2()?;
        let (x, w) = one_row_inputs("gemv", (x, x_layout), (w, w_layout), k)?;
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

/// `x [1, k] @ weight [n, k]^T -> [1, n]`, f32, both contiguous: for a weight kept as
/// published (the LM head), each thread takes a band of its rows, one dot product a row,
/// and the weight is read once, front to back.
pub struct RowDot;

impl CustomOp2 for RowDot {
    fn name(&self) -> &'static str {
        "row-dot"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        w: &CpuStorage,
        w_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, k) = w_layout.shape().dims2()?;
        let (x, w) = one_row_inputs("row-dot", (x, x_layout), (w, w_layout), k)?;
        let dot = dot_kernel();
        let band = n.div_ceil(4 * rayon::current_num_threads().max(1)).max(1);
        let mut out = vec![0f32; n];
        out.par_chunks_mut(band)
            .zip(w.par_chunks(band * k))
            .for_each(|(out, rows)| {
                for (o, row) in out.iter_mut().zip(rows.chunks_exact(k)) {
                    *o = dot(x, row);
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((1, n))))
    }
}

type Axpy = fn(f32, &[f32], &mut [f32]);

/// `out += a * x`, chosen once per product for this CPU.
fn axpy_kernel() -> Axpy {
    #[cfg(target_arch = "x86_64")]
    {
        if cpu::has_avx2_fma() {
            // SAFETY: the features the function is compiled for were detected at run time.
            return |a, x, out| unsafe { axpy_avx2(a, x, out) };
        }
    }
    axpy_portable
}

type Dot = fn(&[f32], &[f32]) -> f32;

/// `x . y`, chosen once per product for this CPU.
fn dot_kernel() -> Dot {
    #[cfg(target_arch = "x86_64")]
    {
        if cpu::has_avx2_fma() {
            // SAFETY: as above.
            return |x, y| unsafe { dot_avx2(x, y) };
        }
    }
    dot_portable
}

/// Lanes of independent partial sums: a float sum in one accumulator cannot be vectorized
/// (its order is fixed), eight can.
const DOT_LANES: usize = 8;

#[inline(always)]
fn dot_lanes(x: &[f32], y: &[f32]) -> f32 {
    let mut acc = [0f32; DOT_LANES];
    let (xs, ys) = (x.chunks_exact(DOT_LANES), y.chunks_exact(DOT_LANES));
    let tail: f32 = xs
        .remainder()
        .iter()
        .zip(ys.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in xs.zip(ys) {
        for lane in 0..DOT_LANES {
            acc[lane] = a[lane].mul_add(b[lane], acc[lane]);
        }
    }
    acc.iter().sum::<f32>() + tail
}

fn dot_portable(x: &[f32], y: &[f32]) -> f32 {
    dot_lanes(x, y)
}

/// The same loop, compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(x: &[f32], y: &[f32]) -> f32 {
    dot_lanes(x, y)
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
}
