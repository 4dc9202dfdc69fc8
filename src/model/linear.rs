//! Linear layers for inference: projections of one input fused into a single product, and a
//! memory-bound kernel for the one-row products of decoding.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::kernels::{transpose, Gemv};

/// `y = x W^T (+ b)` for `W` published as `[out, in]`.
///
/// Inference keeps `W^T` as its own contiguous `[in, out]` tensor: candle's GEMM packs a
/// row-major right-hand side faster than a transposed view (+15-25% here at the prefill's
/// shapes). Trainable weights stay the variables, used through a transposed view.
#[derive(Clone)]
pub struct Linear {
    /// `[in, out]`.
    weight_t: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// From a published `[out, in]` weight.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        let weight_t = if weight.is_variable() {
            weight.t()?
        } else {
            transpose(&weight)?
        };
        Ok(Self { weight_t, bias })
    }

    pub fn load(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = bias.then(|| vb.get(out_dim, "bias")).transpose()?;
        Self::new(weight, bias)
    }

    /// Weights (multiply-accumulates per input row).
    pub fn weight_elems(&self) -> usize {
        self.weight_t.elem_count()
    }

    /// A single f32 CPU row against an inference weight takes the streaming kernel; anything
    /// that wants a gradient keeps candle's differentiable matmul.
    fn is_gemv(&self, xs: &Tensor) -> bool {
        xs.elem_count() == self.weight_t.dim(0).unwrap_or(0)
            && xs.dtype() == DType::F32
            && self.weight_t.dtype() == DType::F32
            && matches!(xs.device(), Device::Cpu)
            && self.weight_t.is_contiguous()
            && !self.weight_t.track_op()
            && !xs.track_op()
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (k, n) = self.weight_t.dims2()?;
        let mut out_dims = xs.dims().to_vec();
        *out_dims.last_mut().expect("an input has a last dim") = n;
        let rows = xs.elem_count() / k;
        let xs = xs.reshape((rows, k))?;
        let out = if self.is_gemv(&xs) {
            xs.contiguous()?.apply_op2_no_bwd(&self.weight_t, &Gemv)?
        } else {
            xs.matmul(&self.weight_t)?
        }
        .reshape(out_dims)?;
        match &self.bias {
            Some(bias) => out.broadcast_add(bias),
            None => Ok(out),
        }
    }
}

/// Bias-free projections of the same input (Llama's q/k/v, gate/up), one output
/// `[.., sum(outs)]` in the parts' order.
pub enum FusedLinear {
    /// One `[sum(outs), in]` weight: one GEMM, one read of the input.
    Fused(Linear),
    /// Trainable weights stay the separate variables the optimizer updates (a fused copy
    /// would go stale after the first step).
    Parts(Vec<Linear>),
}

impl FusedLinear {
    pub fn load(in_dim: usize, parts: &[(usize, VarBuilder)]) -> Result<Self> {
        let weights = parts
            .iter()
            .map(|(out, vb)| vb.get((*out, in_dim), "weight"))
            .collect::<Result<Vec<_>>>()?;
        if weights.iter().any(Tensor::is_variable) {
            let parts = weights.into_iter().map(|w| Linear::new(w, None));
            return Ok(Self::Parts(parts.collect::<Result<_>>()?));
        }
        // Stacked in the published layout, then transposed once.
        Ok(Self::Fused(Linear::new(Tensor::cat(&weights, 0)?, None)?))
    }
}

impl Module for FusedLinear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        match self {
            Self::Fused(linear) => linear.forward(xs),
            Self::Parts(parts) => {
                let outs = parts
                    .iter()
                    .map(|p| p.forward(xs))
                    .collect::<Result<Vec<_>>>()?;
                Tensor::cat(&outs, candle_core::D::Minus1)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_row_kernel_equals_matmul_path() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1., (300, 96), &dev)?;
        let b = Tensor::randn(0f32, 1., 300, &dev)?;
        let linear = Linear::new(w.clone(), Some(b.clone()))?;
        let x = Tensor::randn(0f32, 1., (1, 1, 96), &dev)?;
        let ours = linear.forward(&x)?;
        assert_eq!(ours.dims(), &[1, 1, 300]);
        let reference = x.broadcast_matmul(&w.t()?)?.broadcast_add(&b)?;
        let err = (ours - reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(err < 1e-4, "max |diff| {err}");
        Ok(())
    }
}
