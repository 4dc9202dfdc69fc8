//! Few-row products: the decode GEMV and the LM head's row-dot, streaming their weights
//! once for every row (a decoding pass of one robot, or of a batch of robots).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape};
use rayon::prelude::*;

use super::{contiguous_f32, cpu};

/// The most rows the streaming products take: beyond, each weight read feeds enough rows
/// for the GEMM's packing to pay.
pub const STREAMED_ROWS: usize = 16;

/// `m` rows `x` of `k` values each and a weight, both contiguous f32.
fn row_inputs<'a>(
    op: &str,
    (x, x_layout): (&'a CpuStorage, &Layout),
    (w, w_layout): (&'a CpuStorage, &Layout),
    k: usize,
) -> Result<(&'a [f32], &'a [f32], usize)> {
    let x = contiguous_f32(x, x_layout, op)?;
    if x.is_empty() || x.len() % k != 0 || x.len() / k > STREAMED_ROWS {
        candle_core::bail!(
            "{op}: input of {} values for weights {:?}",
            x.len(),
            w_layout.dims()
        );
    }
    Ok((x, contiguous_f32(w, w_layout, op)?, x.len() / k))
}

/// `x [m, k] @ weight_t [k, n] -> [m, n]`, f32, both contiguous: each thread streams one
/// contiguous band of weight rows into its own partial sums, each weight row once for all
/// `m` input rows (reads stay sequential, which a column split with its page-sized strides
/// was not), then the partials are added. A row's sums are the same whatever rows are
/// beside it.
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
        let (x, w, m) = row_inputs("gemv", (x, x_layout), (w, w_layout), k)?;
        let product = band_kernel();
        let band = k.div_ceil(rayon::current_num_threads().max(1)).max(1);
        let partials: Vec<Vec<f32>> = w
            .par_chunks(band * n)
            .enumerate()
            .map(|(b, rows)| {
                let mut partial = vec![0f32; m * n];
                product(x, k, b * band, rows, &mut partial);
                partial
            })
            .collect();
        let axpy = axpy_kernel();
        let mut parts = partials.into_iter();
        let mut out = parts.next().unwrap_or_else(|| vec![0f32; m * n]);
        for partial in parts {
            axpy(1.0, &partial, &mut out);
        }
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// `x [m, k] @ weight [n, k]^T -> [m, n]`, f32, both contiguous: for a weight kept as
/// published (the LM head), each thread takes a band of its rows, one dot product a row and
/// input row, and the weight is read once, front to back.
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
        let (x, w, m) = row_inputs("row-dot", (x, x_layout), (w, w_layout), k)?;
        let dots = dots_kernel();
        let band = n.div_ceil(4 * rayon::current_num_threads().max(1)).max(1);
        let ins: Vec<&[f32]> = x.chunks_exact(k).collect();
        // Column-major while the bands fill it (each band's outputs contiguous), rows after.
        let mut by_column = vec![0f32; n * m];
        by_column
            .par_chunks_mut(band * m)
            .zip(w.par_chunks(band * k))
            .for_each(|(out, rows)| {
                for (o, row) in out.chunks_exact_mut(m).zip(rows.chunks_exact(k)) {
                    for (o, ins) in o.chunks_mut(GROUP).zip(ins.chunks(GROUP)) {
                        dots(ins, row, o);
                    }
                }
            });
        let out = if m == 1 {
            by_column
        } else {
            (0..m)
                .flat_map(|r| by_column.iter().skip(r).step_by(m).copied())
                .collect()
        };
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// One band of weight rows (inputs `first..`, `n` columns each) into the partial sums of
/// every input row (`x`: `m` rows of `k`; `partial`: `m` rows of `n`).
type Band = fn(x: &[f32], k: usize, first: usize, rows: &[f32], partial: &mut [f32]);

/// Output columns a tile of sums holds in registers: two AVX2 vectors.
const TILE: usize = 16;
/// Input rows that share each weight load.
const GROUP: usize = 4;
/// Weight rows whose products a tile of sums takes in registers before it is stored.
const BLOCK: usize = 8;

/// The band product, chosen once per product for this CPU.
fn band_kernel() -> Band {
    #[cfg(target_arch = "x86_64")]
    {
        if cpu::has_avx2_fma() {
            // SAFETY: the features the function is compiled for were detected at run time.
            return |x, k, first, rows, partial| unsafe { band_avx2(x, k, first, rows, partial) };
        }
    }
    |x, k, first, rows, partial| band_rows(x, k, first, rows, partial, |a, w, c| a * w + c)
}

/// The same loops, compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn band_avx2(x: &[f32], k: usize, first: usize, rows: &[f32], partial: &mut [f32]) {
    band_rows(x, k, first, rows, partial, f32::mul_add)
}

/// The input rows in groups of up to [`GROUP`], each group's sums tile by tile.
#[inline(always)]
fn band_rows(
    x: &[f32],
    k: usize,
    first: usize,
    rows: &[f32],
    partial: &mut [f32],
    madd: impl Fn(f32, f32, f32) -> f32 + Copy,
) {
    let n = partial.len() / (x.len() / k);
    let inputs = rows.len() / n;
    let mut outs: Vec<&mut [f32]> = partial.chunks_exact_mut(n).collect();
    let ins: Vec<&[f32]> = x
        .chunks_exact(k)
        .map(|row| &row[first..first + inputs])
        .collect();
    for (ins, outs) in ins.chunks(GROUP).zip(outs.chunks_mut(GROUP)) {
        match ins.len() {
            4 => band_tiles::<4>(ins, rows, outs, madd),
            3 => band_tiles::<3>(ins, rows, outs, madd),
            2 => band_tiles::<2>(ins, rows, outs, madd),
            _ => band_tiles::<1>(ins, rows, outs, madd),
        }
    }
}

/// `outs[r] += sum_i ins[r][i] * rows[i]` for `R` input rows: [`BLOCK`] weight rows at a
/// time, read front to back (a few sequential streams), each block's sums [`TILE`] columns
/// at a time in registers, so that each weight element is loaded once for the group and
/// each sum is loaded and stored once a block. Each sum runs in input order, one
/// multiply-add an input, as an axpy per input would: a row's sums do not depend on the
/// rows beside it.
#[inline(always)]
fn band_tiles<const R: usize>(
    ins: &[&[f32]],
    rows: &[f32],
    outs: &mut [&mut [f32]],
    madd: impl Fn(f32, f32, f32) -> f32 + Copy,
) {
    let n = outs[0].len();
    let inputs = ins[0].len();
    let full = n - n % TILE;
    for first in (0..inputs).step_by(BLOCK) {
        let block = first..(first + BLOCK).min(inputs);
        for j in (0..full).step_by(TILE) {
            let mut acc = [[0f32; TILE]; R];
            for r in 0..R {
                acc[r].copy_from_slice(&outs[r][j..j + TILE]);
            }
            for i in block.clone() {
                let w: &[f32; TILE] = rows[i * n + j..i * n + j + TILE]
                    .try_into()
                    .expect("a tile");
                for r in 0..R {
                    let a = ins[r][i];
                    for l in 0..TILE {
                        acc[r][l] = madd(a, w[l], acc[r][l]);
                    }
                }
            }
            for r in 0..R {
                outs[r][j..j + TILE].copy_from_slice(&acc[r]);
            }
        }
        for j in full..n {
            for r in 0..R {
                let mut acc = outs[r][j];
                for i in block.clone() {
                    acc = madd(ins[r][i], rows[i * n + j], acc);
                }
                outs[r][j] = acc;
            }
        }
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

/// `out[r] = xs[r] . y` for up to [`GROUP`] rows.
type Dots = fn(xs: &[&[f32]], y: &[f32], out: &mut [f32]);

/// The dot products, chosen once per product for this CPU.
fn dots_kernel() -> Dots {
    #[cfg(target_arch = "x86_64")]
    {
        if cpu::has_avx2_fma() {
            // SAFETY: as above.
            return |xs, y, out| unsafe { dots_avx2(xs, y, out) };
        }
    }
    // Fused as before: the rounding the goldens were checked with.
    |xs, y, out| dot_rows(xs, y, out, f32::mul_add)
}

/// The same loops, compiled for AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dots_avx2(xs: &[&[f32]], y: &[f32], out: &mut [f32]) {
    dot_rows(xs, y, out, f32::mul_add)
}

#[inline(always)]
fn dot_rows(xs: &[&[f32]], y: &[f32], out: &mut [f32], madd: impl Fn(f32, f32, f32) -> f32 + Copy) {
    match xs.len() {
        4 => dot_lanes::<4>(xs, y, out, madd),
        3 => dot_lanes::<3>(xs, y, out, madd),
        2 => dot_lanes::<2>(xs, y, out, madd),
        _ => dot_lanes::<1>(xs, y, out, madd),
    }
}

/// Lanes of independent partial sums: a float sum in one accumulator cannot be vectorized
/// (its order is fixed), eight can.
const DOT_LANES: usize = 8;

/// `R` dot products against one `y`, each loaded once for all of them, their chains of
/// multiply-adds independent. Each row's sum is the same whatever rows are beside it.
#[inline(always)]
fn dot_lanes<const R: usize>(
    xs: &[&[f32]],
    y: &[f32],
    out: &mut [f32],
    madd: impl Fn(f32, f32, f32) -> f32 + Copy,
) {
    let mut acc = [[0f32; DOT_LANES]; R];
    let full = y.len() - y.len() % DOT_LANES;
    for c in (0..full).step_by(DOT_LANES) {
        let b: &[f32; DOT_LANES] = y[c..c + DOT_LANES].try_into().expect("a chunk");
        for r in 0..R {
            let a: &[f32; DOT_LANES] = xs[r][c..c + DOT_LANES].try_into().expect("a chunk");
            for lane in 0..DOT_LANES {
                acc[r][lane] = madd(a[lane], b[lane], acc[r][lane]);
            }
        }
    }
    for r in 0..R {
        let tail: f32 = xs[r][full..]
            .iter()
            .zip(&y[full..])
            .map(|(a, b)| a * b)
            .sum();
        out[r] = acc[r].iter().sum::<f32>() + tail;
    }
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

    /// Each row of a 5-row product equals the same row alone, bit for bit, and the matmul.
    fn rows_stand_alone(
        op: &impl CustomOp2,
        weight: &Tensor,
        x: &Tensor,
        w_t: &Tensor,
    ) -> Result<()> {
        let all = x.apply_op2_no_bwd(weight, op)?.to_vec2::<f32>()?;
        let reference = x.matmul(w_t)?.to_vec2::<f32>()?;
        for r in 0..x.dim(0)? {
            let alone = x
                .narrow(0, r, 1)?
                .apply_op2_no_bwd(weight, op)?
                .to_vec2::<f32>()?;
            assert_eq!(all[r], alone[0], "{} row {r}", op.name());
            let err = all[r].iter().zip(&reference[r]).map(|(a, b)| (a - b).abs());
            assert!(err.fold(0f32, f32::max) < 1e-4, "{} row {r}", op.name());
        }
        Ok(())
    }

    #[test]
    fn a_row_among_others_has_the_sums_it_has_alone() -> Result<()> {
        let dev = Device::Cpu;
        // Columns that leave a partial tile, inputs a partial block.
        let (k, n) = (77, 1203);
        let x = Tensor::randn(0f32, 1., (5, k), &dev)?;
        let w_t = Tensor::randn(0f32, 1., (k, n), &dev)?;
        rows_stand_alone(&Gemv, &w_t, &x, &w_t)?;
        rows_stand_alone(&RowDot, &w_t.t()?.contiguous()?, &x, &w_t)
    }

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
