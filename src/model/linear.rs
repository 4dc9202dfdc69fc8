//! Linear layers for inference: projections of one input fused into a single product, and a
//! memory-bound kernel for the one-row products of decoding.

use std::sync::Arc;

use candle_core::quantized::QMatMul;
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::quant::QuantSource;
use crate::kernels::blocks::BlockWeight;
use crate::kernels::{
    bias_epilogue, native_device, native_kernels, transpose, Epilogue, Gemv, RowDot, STREAMED_ROWS,
};

/// `y = x W^T (+ b)` for `W` published as `[out, in]`.
///
/// Inference keeps `W^T` as its own contiguous `[in, out]` tensor: candle's GEMM packs a
/// row-major right-hand side faster than a transposed view (+15-25% here at the prefill's
/// shapes). Trainable weights stay the variables, used through a transposed view.
#[derive(Clone)]
pub struct Linear {
    weight: Weight,
    bias: Option<Tensor>,
}

#[derive(Clone)]
enum Weight {
    /// `W^T`, `[in, out]`.
    Float(Tensor),
    /// `W` as published, `[out, in]`: the LM head, whose transpose at load would be the
    /// largest transient copy of a checkpoint (131 MB at vocab 32064 x 1024, the step from
    /// 1.1x to 1.24x the weights' bytes in peak RSS). Its decode row takes [`RowDot`].
    Rows(Tensor),
    /// `W` in ggml blocks along its `in` rows, `[out, in]`, for our CPU kernels.
    Quantized(Arc<BlockWeight>),
    /// The same blocks on a GPU, through candle's quantized kernels.
    DeviceQuantized(QMatMul),
}

impl Linear {
    /// From a published `[out, in]` weight.
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        let weight_t = if weight.is_variable() {
            weight.t()?
        } else {
            transpose(&weight)?
        };
        Ok(Self {
            weight: Weight::Float(weight_t),
            bias,
        })
    }

    pub fn load(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = bias.then(|| vb.get(out_dim, "bias")).transpose()?;
        Self::new(weight, bias)
    }

    /// The LM head: in ggml blocks when `quant` is given, in float kept as published.
    fn load_head(
        in_dim: usize,
        out_dim: usize,
        vb: VarBuilder,
        quant: Option<&QuantSource>,
    ) -> Result<Self> {
        if quant.is_some() {
            return Self::load_llm(in_dim, out_dim, vb, quant);
        }
        Ok(Self {
            weight: Weight::Rows(vb.get((out_dim, in_dim), "weight")?),
            bias: None,
        })
    }

    /// A bias-free projection of the LLM: in ggml blocks when `quant` is given, in float
    /// otherwise.
    fn load_llm(
        in_dim: usize,
        out_dim: usize,
        vb: VarBuilder,
        quant: Option<&QuantSource>,
    ) -> Result<Self> {
        match quant {
            Some(source) => Self::quantized(source, in_dim, &[(out_dim, vb)]),
            None => Self::load(in_dim, out_dim, false, vb),
        }
    }

    fn quantized(
        source: &QuantSource,
        in_dim: usize,
        parts: &[(usize, VarBuilder)],
    ) -> Result<Self> {
        let device = parts[0].1.device();
        let weight = if native_device(device) {
            Weight::Quantized(Arc::new(source.blocks(in_dim, parts)?))
        } else {
            Weight::DeviceQuantized(source.device_blocks(in_dim, parts, device)?)
        };
        Ok(Self { weight, bias: None })
    }

    /// `(in, out)`.
    fn dims(&self) -> Result<(usize, usize)> {
        match &self.weight {
            Weight::Float(weight_t) => weight_t.dims2(),
            Weight::Rows(weight) => weight.dims2().map(|(out, k)| (k, out)),
            Weight::Quantized(blocks) => {
                let (out, k) = blocks.dims();
                Ok((k, out))
            }
            Weight::DeviceQuantized(QMatMul::QTensor(blocks)) => {
                blocks.shape().dims2().map(|(out, k)| (k, out))
            }
            Weight::DeviceQuantized(QMatMul::Tensor(w) | QMatMul::TensorF16(w)) => {
                w.dims2().map(|(out, k)| (k, out))
            }
        }
    }

    /// Weights (multiply-accumulates per input row).
    pub fn weight_elems(&self) -> usize {
        self.dims().map_or(0, |(k, n)| k * n)
    }

    /// A few f32 CPU rows (a decoding pass, one robot's or a batch's) against an inference
    /// weight take the streaming kernels; anything that wants a gradient keeps candle's
    /// differentiable matmul.
    fn is_gemv(weight: &Tensor, k: usize, xs: &Tensor) -> bool {
        xs.elem_count() <= k * STREAMED_ROWS
            && xs.dtype() == DType::F32
            && weight.dtype() == DType::F32
            && native_kernels(xs)
            && weight.is_contiguous()
            && !weight.track_op()
            && !xs.track_op()
    }
}

impl Linear {
    /// `epilogue(x W^T + b)`, the bias and the activation after it in one pass.
    pub fn forward_then(&self, xs: &Tensor, epilogue: Epilogue) -> Result<Tensor> {
        let out = self.product(xs)?;
        match (&self.bias, epilogue) {
            (Some(bias), _) => bias_epilogue(&out, bias, epilogue),
            (None, Epilogue::Bias) => Ok(out),
            (None, _) => candle_core::bail!("{epilogue:?} needs a layer with a bias"),
        }
    }

    /// `x W^T`, by the kernel the weight and the rows call for.
    fn product(&self, xs: &Tensor) -> Result<Tensor> {
        let (k, n) = self.dims()?;
        let mut out_dims = xs.dims().to_vec();
        *out_dims.last_mut().expect("an input has a last dim") = n;
        let rows = xs.elem_count() / k;
        let xs = xs.reshape((rows, k))?;
        let out = match &self.weight {
            Weight::Float(weight_t) if Self::is_gemv(weight_t, k, &xs) => {
                xs.contiguous()?.apply_op2_no_bwd(weight_t, &Gemv)?
            }
            Weight::Float(weight_t) => xs.matmul(weight_t)?,
            Weight::Rows(weight) if Self::is_gemv(weight, k, &xs) => {
                xs.contiguous()?.apply_op2_no_bwd(weight, &RowDot)?
            }
            Weight::Rows(weight) => xs.matmul(&weight.t()?)?,
            Weight::Quantized(blocks) => blocks.matmul(&xs)?,
            Weight::DeviceQuantized(blocks) => blocks.forward(&xs)?,
        };
        out.reshape(out_dims)
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.forward_then(xs, Epilogue::Bias)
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
    /// In ggml blocks when `quant` is given.
    fn load(
        in_dim: usize,
        parts: &[(usize, VarBuilder)],
        quant: Option<&QuantSource>,
    ) -> Result<Self> {
        if let Some(source) = quant {
            return Ok(Self::Fused(Linear::quantized(source, in_dim, parts)?));
        }
        let weights = parts
            .iter()
            .map(|(out, vb)| vb.get((*out, in_dim), "weight"))
            .collect::<Result<Vec<_>>>()?;
        if weights.iter().any(Tensor::is_variable) {
            let parts = weights.into_iter().map(|w| Linear::new(w, None));
            return Ok(Self::Parts(parts.collect::<Result<_>>()?));
        }
        // Stacked in the published layout, then transposed once (the parts dropped first, so
        // that at most two copies of the stack are alive).
        let stacked = Tensor::cat(&weights, 0)?;
        drop(weights);
        Ok(Self::Fused(Linear::new(stacked, None)?))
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

/// The LLM's weights as its constructors take them: float tensors, and for its linear
/// layers and LM head, ggml blocks where the model is quantized. Norms and embeddings always
/// read float ([`Self::vb`]). The quantization stays out of the modules' signatures.
#[derive(Clone)]
pub struct LlmWeights<'a> {
    vb: VarBuilder<'a>,
    quant: Option<&'a QuantSource>,
}

impl<'a> LlmWeights<'a> {
    /// Float everywhere (training, and checkpoints loaded unquantized).
    pub fn float(vb: VarBuilder<'a>) -> Self {
        Self { vb, quant: None }
    }

    /// The linear layers and LM head from `quant` when given.
    pub fn new(vb: VarBuilder<'a>, quant: Option<&'a QuantSource>) -> Self {
        Self { vb, quant }
    }

    pub fn pp(&self, name: impl ToString) -> Self {
        Self {
            vb: self.vb.pp(name),
            quant: self.quant,
        }
    }

    /// The float tensors.
    pub fn vb(&self) -> &VarBuilder<'a> {
        &self.vb
    }

    /// A bias-free projection `name`.
    pub fn linear(&self, in_dim: usize, out_dim: usize, name: &str) -> Result<Linear> {
        Linear::load_llm(in_dim, out_dim, self.vb.pp(name), self.quant)
    }

    /// Projections of one input as one product: `(out_dim, name)` each.
    pub fn fused(&self, in_dim: usize, parts: &[(usize, &str)]) -> Result<FusedLinear> {
        let parts: Vec<_> = parts
            .iter()
            .map(|&(out, name)| (out, self.vb.pp(name)))
            .collect();
        FusedLinear::load(in_dim, &parts, self.quant)
    }

    /// The LM head `name` (kept as published when in float).
    pub fn head(&self, in_dim: usize, out_dim: usize, name: &str) -> Result<Linear> {
        Linear::load_head(in_dim, out_dim, self.vb.pp(name), self.quant)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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

    #[test]
    fn a_head_kept_as_published_equals_the_transposed_layer() -> Result<()> {
        let dev = Device::Cpu;
        // Rows that do not split evenly over the threads, a width not a multiple of 8.
        let w = Tensor::randn(0f32, 1., (301, 99), &dev)?;
        let vb = VarBuilder::from_tensors(
            std::collections::HashMap::from([("weight".to_string(), w.clone())]),
            DType::F32,
            &dev,
        );
        let head = Linear::load_head(99, 301, vb, None)?;
        let transposed = Linear::new(w, None)?;
        for rows in [1, 3] {
            let x = Tensor::randn(0f32, 1., (rows, 99), &dev)?;
            let err = (head.forward(&x)? - transposed.forward(&x)?)?
                .abs()?
                .max_all()?
                .to_scalar::<f32>()?;
            assert!(err < 1e-4, "{rows} rows: max |diff| {err}");
        }
        Ok(())
    }

    #[test]
    fn quantized_projections_track_float() -> Result<()> {
        use super::super::quant::{LlmQuant, QuantSource};
        let dev = Device::Cpu;
        let tensors = std::collections::HashMap::from([
            (
                "a.weight".to_string(),
                Tensor::randn(0f32, 1., (96, 256), &dev)?,
            ),
            (
                "b.weight".to_string(),
                Tensor::randn(0f32, 1., (64, 256), &dev)?,
            ),
        ]);
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &dev);
        let parts = [(96, vb.pp("a")), (64, vb.pp("b"))];
        let float = FusedLinear::load(256, &parts, None)?;
        for rows in [1, 5, 40] {
            let x = Tensor::randn(0f32, 1., (1, rows, 256), &dev)?;
            let reference = float.forward(&x)?;
            for quant in LlmQuant::ALL {
                let quantized = FusedLinear::load(256, &parts, Some(&QuantSource::at_load(quant)))?;
                let ours = quantized.forward(&x)?;
                assert_eq!(ours.dims(), &[1, rows, 160]);
                let err = (&ours - &reference)?
                    .sqr()?
                    .mean_all()?
                    .sqrt()?
                    .to_scalar::<f32>()?;
                let scale = reference.sqr()?.mean_all()?.sqrt()?.to_scalar::<f32>()?;
                // q8_0 keeps ~1%, q4k ~8% of the output's RMS.
                let bound = if quant == LlmQuant::Q8_0 { 0.02 } else { 0.12 };
                assert!(
                    err / scale < bound,
                    "{quant}, {rows} rows: relative RMS error {}",
                    err / scale
                );
            }
        }
        Ok(())
    }
}
