//! One-pass elementwise kernels: SwiGLU, bias + GELU epilogues, the scaled-masked softmax,
//! and the blocked transpose of weights at load.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

use super::{contiguous_f32, native_kernels, vexp};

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
        let silu_mul_row = vexp::silu_mul_row();
        out.par_chunks_mut(m)
            .zip(src.par_chunks(width))
            .for_each(|(out, row)| {
                let (gate, up) = row.split_at(m);
                silu_mul_row(gate, up, out);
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
    if native_kernels(t) && float && t.rank() == 2 && !t.track_op() {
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
    if gate_up.track_op() || gate_up.dtype() != DType::F32 || !native_kernels(gate_up) {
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

/// What follows a product with a bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Epilogue {
    Bias,
    /// `gelu(x + b)`, erf form (DINOv2's `nn.GELU`).
    BiasGeluErf,
    /// `gelu(x + b)`, tanh form (SigLIP's `gelu_pytorch_tanh`).
    BiasGeluTanh,
}

impl Epilogue {
    /// The activation after the bias, in place on a row.
    fn activation(self) -> Option<vexp::ActivationRow> {
        match self {
            Self::Bias => None,
            Self::BiasGeluErf => Some(vexp::gelu_erf_row()),
            Self::BiasGeluTanh => Some(vexp::gelu_tanh_row()),
        }
    }

    fn composed(self, xs: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let v = xs.broadcast_add(bias)?;
        match self {
            Self::Bias => Ok(v),
            Self::BiasGeluErf => v.gelu_erf(),
            Self::BiasGeluTanh => v.gelu(),
        }
    }
}

impl CustomOp2 for Epilogue {
    fn name(&self) -> &'static str {
        "bias-epilogue"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        x_layout: &Layout,
        bias: &CpuStorage,
        bias_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(x, x_layout, "bias-epilogue")?;
        let bias = contiguous_f32(bias, bias_layout, "bias-epilogue")?;
        let n = bias.len();
        if n == 0 || src.len() % n != 0 {
            candle_core::bail!("bias-epilogue: {} values for a bias of {n}", src.len());
        }
        let mut out = vec![0f32; src.len()];
        // Bands of whole rows, a few per thread, so that short rows are not one task each.
        let band = n
            * (src.len() / n)
                .div_ceil(4 * rayon::current_num_threads().max(1))
                .max(1);
        let activation = self.activation();
        out.par_chunks_mut(band)
            .zip(src.par_chunks(band))
            .for_each(|(out, src)| {
                for (out, src) in out.chunks_exact_mut(n).zip(src.chunks_exact(n)) {
                    for ((o, &x), &b) in out.iter_mut().zip(src).zip(bias) {
                        *o = x + b;
                    }
                    if let Some(activation) = activation {
                        activation(out);
                    }
                }
            });
        Ok((CpuStorage::F32(out), x_layout.shape().clone()))
    }
}

/// `epilogue(xs + bias)` with `bias` along the last dim: one parallel pass for f32 on the
/// CPU, the composed (differentiable) ops otherwise.
pub fn bias_epilogue(xs: &Tensor, bias: &Tensor, epilogue: Epilogue) -> Result<Tensor> {
    let fused = xs.dtype() == DType::F32
        && bias.dtype() == DType::F32
        && native_kernels(xs)
        && !xs.track_op()
        && !bias.track_op();
    if !fused {
        return epilogue.composed(xs, bias);
    }
    xs.contiguous()?
        .apply_op2_no_bwd(&bias.contiguous()?, &epilogue)
}

/// `softmax(scores * scale + mask)` over the last dim; the mask `[n, kv_len]` is shared by
/// every head (the second-to-last dim of the scores is its `n`).
struct ScaledSoftmax {
    scale: f32,
}

impl ScaledSoftmax {
    /// Row by row, with [`vexp`]'s exp.
    fn run(&self, scores: &[f32], kv_len: usize, mask: Option<&[f32]>) -> Vec<f32> {
        let mut out = vec![0f32; scores.len()];
        let mask_rows = mask.map_or(1, |m| m.len() / kv_len);
        let softmax_row = vexp::softmax_row();
        out.par_chunks_mut(kv_len)
            .zip(scores.par_chunks(kv_len))
            .enumerate()
            .for_each(|(row, (out, src))| {
                let mask = mask.map(|m| {
                    let r = row % mask_rows;
                    &m[r * kv_len..(r + 1) * kv_len]
                });
                softmax_row(self.scale, src, mask, out);
            });
        out
    }
}

impl CustomOp1 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "scaled-softmax"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let scores = contiguous_f32(storage, layout, "scaled-softmax")?;
        let kv_len = layout.shape().dims().last().copied().unwrap_or(0).max(1);
        let out = self.run(scores, kv_len, None);
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }
}

impl CustomOp2 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "scaled-masked-softmax"
    }

    fn cpu_fwd(
        &self,
        scores: &CpuStorage,
        scores_layout: &Layout,
        mask: &CpuStorage,
        mask_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let scores = contiguous_f32(scores, scores_layout, "scaled-softmax")?;
        let mask = contiguous_f32(mask, mask_layout, "scaled-softmax")?;
        let dims = scores_layout.shape().dims();
        let (n, kv_len) = match dims {
            [.., n, kv_len] => (*n, *kv_len),
            _ => candle_core::bail!("scaled-softmax: scores of shape {dims:?}"),
        };
        if mask.len() != n * kv_len {
            candle_core::bail!(
                "scaled-softmax: a mask of {} values for {n} x {kv_len} scores",
                mask.len()
            );
        }
        let out = self.run(scores, kv_len, Some(mask));
        Ok((CpuStorage::F32(out), scores_layout.shape().clone()))
    }
}

/// `softmax(scores * scale + mask)` over the last dim, in f32: one parallel pass for f32 on
/// the CPU; otherwise the composed ops (the scale in the scores' dtype, then f32).
pub fn scaled_softmax(scores: &Tensor, scale: f64, mask: Option<&Tensor>) -> Result<Tensor> {
    let fused = scores.dtype() == DType::F32
        && native_kernels(scores)
        && !scores.track_op()
        && mask.is_none_or(|m| m.dtype() == DType::F32 && !m.track_op());
    if !fused {
        let scaled = (scores * scale)?.to_dtype(DType::F32)?;
        let masked = match mask {
            Some(mask) => scaled.broadcast_add(mask)?,
            None => scaled,
        };
        return candle_nn::ops::softmax_last_dim(&masked);
    }
    let op = ScaledSoftmax {
        scale: scale as f32,
    };
    let scores = scores.contiguous()?;
    match mask {
        Some(mask) => scores.apply_op2_no_bwd(&mask.contiguous()?, &op),
        None => scores.apply_op1_no_bwd(&op),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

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
    fn bias_epilogues_match_the_composed_ops() -> Result<()> {
        let dev = Device::Cpu;
        // Rows that do not split evenly into the bands.
        let xs = Tensor::randn(0f32, 3., (2, 37, 29), &dev)?;
        let bias = Tensor::randn(0f32, 1., 29, &dev)?;
        let values = xs.broadcast_add(&bias)?.flatten_all()?.to_vec1::<f32>()?;
        for epilogue in [
            Epilogue::Bias,
            Epilogue::BiasGeluErf,
            Epilogue::BiasGeluTanh,
        ] {
            let fused = bias_epilogue(&xs, &bias, epilogue)?;
            assert_eq!(fused.dims(), xs.dims());
            let fused = fused.flatten_all()?.to_vec1::<f32>()?;
            let composed = epilogue
                .composed(&xs, &bias)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            if epilogue == Epilogue::Bias {
                assert_eq!(fused, composed);
                continue;
            }
            // Both within ~1.5e-7 max(1, |v|) of the exact GELU (vexp's tests bound ours).
            for ((f, c), v) in fused.iter().zip(&composed).zip(&values) {
                assert!(
                    (f - c).abs() <= 3e-7 * v.abs().max(1.0),
                    "{epilogue:?} at {v}: {f} vs {c}"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn scaled_softmax_equals_the_composed_ops() -> Result<()> {
        let dev = Device::Cpu;
        let (heads, n, kv_len) = (3, 5, 11);
        let scores = Tensor::randn(0f32, 4., (1, heads, n, kv_len), &dev)?;
        // A causal mask as the prefill's: -inf above the diagonal of the last n positions.
        let mask: Vec<f32> = (0..n * kv_len)
            .map(|i| {
                let (r, c) = (i / kv_len, i % kv_len);
                if c > kv_len - n + r {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        let mask = Tensor::from_vec(mask, (n, kv_len), &dev)?;
        let scale = 0.125;
        for mask in [None, Some(&mask)] {
            let composed = {
                let scaled = (&scores * scale)?;
                let masked = match mask {
                    Some(m) => scaled.broadcast_add(m)?,
                    None => scaled,
                };
                candle_nn::ops::softmax_last_dim(&masked)?
            };
            let fused = scaled_softmax(&scores, scale, mask)?;
            let err = (fused - composed)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(err < 1e-6, "max |diff| {err}");
        }
        Ok(())
    }

    #[test]
    fn silu_mul_matches_composed_ops() -> Result<()> {
        let dev = Device::Cpu;
        let gate_up = Tensor::randn(0f32, 2., (5, 2 * 37), &dev)?;
        let (gate, up) = (gate_up.narrow(1, 0, 37)?, gate_up.narrow(1, 37, 37)?);
        let reference = (candle_nn::ops::silu(&gate)? * up)?;
        // vexp's exp is within 2 ulp of libm's, so each value is within a few ulp of the
        // composed ops': the bound is relative to its size (values reach ~50 here).
        let ours = silu_mul(&gate_up)?.flatten_all()?.to_vec1::<f32>()?;
        for (o, r) in ours.iter().zip(reference.flatten_all()?.to_vec1::<f32>()?) {
            assert!((o - r).abs() <= 1e-6 * r.abs().max(1.0), "{o} vs {r}");
        }
        Ok(())
    }
}
