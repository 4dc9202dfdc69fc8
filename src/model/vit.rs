//! A timm-style Vision Transformer covering DINOv2-with-registers and SigLIP towers.
//!
//! Prismatic reads the patch tokens of the second-to-last block, without the final norm,
//! so the last block (and `norm`) are never loaded or run.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{layer_norm, LayerNorm, LayerNormConfig, VarBuilder};

use super::config::{VisionTowerConfig, VitActivation};
use super::linear::Linear;
use crate::kernels::attention::Attention as FusedAttention;
use crate::kernels::{scaled_softmax, Epilogue};

const LAYER_NORM_EPS: f64 = 1e-6;

/// candle's fused LayerNorm and softmax have no backward pass: training takes the composed ops.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Kernels {
    Fused,
    Differentiable,
}

fn apply_layer_norm(norm: &LayerNorm, xs: &Tensor, kernels: Kernels) -> Result<Tensor> {
    match (kernels, norm.bias()) {
        (Kernels::Differentiable, Some(bias)) => {
            candle_nn::ops::layer_norm_slow(xs, norm.weight(), bias, LAYER_NORM_EPS as f32)
        }
        _ => norm.forward(xs),
    }
}

fn vit_layer_norm(dim: usize, vb: VarBuilder) -> Result<LayerNorm> {
    layer_norm(
        dim,
        LayerNormConfig {
            eps: LAYER_NORM_EPS,
            ..Default::default()
        },
        vb,
    )
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    fn new(cfg: &VisionTowerConfig, vb: VarBuilder) -> Result<Self> {
        let dim = cfg.embed_dim;
        Ok(Self {
            qkv: Linear::load(dim, 3 * dim, true, vb.pp("qkv"))?,
            proj: Linear::load(dim, dim, true, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
            scale: ((dim / cfg.num_heads) as f64).powf(-0.5),
        })
    }

    fn forward(&self, xs: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let (b, n, dim) = xs.dims3()?;
        let head_dim = dim / self.num_heads;
        let qkv = self
            .qkv
            .forward(xs)?
            .reshape((b, n, 3, self.num_heads, head_dim))?
            .permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let fused = FusedAttention {
            q: &q,
            keys: &k,
            values: &v,
            kv_len: n,
            scale: self.scale as f32,
            causal_positions: None,
            probs_of_rows: &[],
        };
        let out = if kernels == Kernels::Fused && fused.fusable() {
            fused.forward()?.out.reshape((b, n, dim))?
        } else {
            let scores = q.matmul(&k.t()?)?;
            let probs = match kernels {
                // In f32 whatever the compute dtype, then back to it.
                Kernels::Fused => scaled_softmax(&scores, self.scale, None)?.to_dtype(v.dtype())?,
                Kernels::Differentiable => {
                    candle_nn::ops::softmax(&(scores * self.scale)?, D::Minus1)?
                }
            };
            probs.matmul(&v)?.transpose(1, 2)?.reshape((b, n, dim))?
        };
        self.proj.forward(&out)
    }
}

struct Mlp {
    fc1: Linear,
    fc2: Linear,
    act: VitActivation,
}

impl Mlp {
    fn new(cfg: &VisionTowerConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: Linear::load(cfg.embed_dim, cfg.mlp_hidden_dim, true, vb.pp("fc1"))?,
            fc2: Linear::load(cfg.mlp_hidden_dim, cfg.embed_dim, true, vb.pp("fc2"))?,
            act: cfg.act,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let epilogue = match self.act {
            VitActivation::Gelu => Epilogue::BiasGeluErf,
            VitActivation::GeluTanh => Epilogue::BiasGeluTanh,
        };
        let hidden = self.fc1.forward_then(xs, epilogue)?;
        self.fc2.forward(&hidden)
    }
}

struct Block {
    norm1: LayerNorm,
    attn: Attention,
    /// LayerScale, published as `ls{1,2}.scale_factor` (timm's `gamma`).
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    mlp: Mlp,
    ls2: Option<Tensor>,
}

impl Block {
    fn new(cfg: &VisionTowerConfig, vb: VarBuilder) -> Result<Self> {
        let dim = cfg.embed_dim;
        let layer_scale = |name: &str| -> Result<Option<Tensor>> {
            cfg.layer_scale
                .then(|| vb.pp(name).get(dim, "scale_factor"))
                .transpose()
        };
        Ok(Self {
            norm1: vit_layer_norm(dim, vb.pp("norm1"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            ls1: layer_scale("ls1")?,
            norm2: vit_layer_norm(dim, vb.pp("norm2"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
            ls2: layer_scale("ls2")?,
        })
    }

    fn forward(&self, xs: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let scaled = |x: Tensor, ls: &Option<Tensor>| match ls {
            Some(gamma) => x.broadcast_mul(gamma),
            None => Ok(x),
        };
        let normed = apply_layer_norm(&self.norm1, xs, kernels)?;
        let xs = (xs + scaled(self.attn.forward(&normed, kernels)?, &self.ls1)?)?;
        let normed = apply_layer_norm(&self.norm2, &xs, kernels)?;
        &xs + scaled(self.mlp.forward(&normed)?, &self.ls2)?
    }
}

/// One vision tower; `forward` returns the patch features Prismatic uses.
pub struct VisionTransformer {
    /// Conv2d(3, D, k=p, s=p) weights flattened to a [D, 3*p*p] matmul.
    patch_weight: Tensor,
    patch_bias: Tensor,
    /// cls and register tokens, prepended after the position embedding.
    prefix_tokens: Option<Tensor>,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    cfg: VisionTowerConfig,
}

impl VisionTransformer {
    pub fn new(cfg: &VisionTowerConfig, vb: VarBuilder) -> Result<Self> {
        let (dim, p) = (cfg.embed_dim, cfg.patch_size);
        let patch_weight = vb
            .pp("patch_embed.proj")
            .get((dim, 3, p, p), "weight")?
            .reshape((dim, 3 * p * p))?;
        let patch_bias = vb.pp("patch_embed.proj").get(dim, "bias")?;
        let mut prefix = Vec::new();
        if cfg.class_token {
            prefix.push(vb.get((1, 1, dim), "cls_token")?);
        }
        if cfg.num_reg_tokens > 0 {
            prefix.push(vb.get((1, cfg.num_reg_tokens, dim), "reg_token")?);
        }
        let prefix_tokens = (!prefix.is_empty())
            .then(|| Tensor::cat(&prefix, 1))
            .transpose()?;
        let pos_embed = vb.get((1, cfg.num_patches(), dim), "pos_embed")?;
        // Features come from the second-to-last block: the last one is never needed.
        let blocks = (0..cfg.depth - 1)
            .map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_weight,
            patch_bias,
            prefix_tokens,
            pos_embed,
            blocks,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &VisionTowerConfig {
        &self.cfg
    }

    /// pixels [B, 3, H, W] normalized -> patch features [B, num_patches, D].
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        self.run(pixels, Kernels::Fused)
    }

    /// `forward` through differentiable ops only, for training.
    pub fn forward_train(&self, pixels: &Tensor) -> Result<Tensor> {
        self.run(pixels, Kernels::Differentiable)
    }

    fn run(&self, pixels: &Tensor, kernels: Kernels) -> Result<Tensor> {
        let (b, c, h, w) = pixels.dims4()?;
        let p = self.cfg.patch_size;
        let (gh, gw) = (h / p, w / p);
        // Cut into patches flattened in the conv weight's (c, kh, kw) order.
        let patches = pixels
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((b, gh * gw, c * p * p))?;
        let xs = patches
            .broadcast_matmul(&self.patch_weight.t()?)?
            .broadcast_add(&self.patch_bias)?;
        let xs = xs.broadcast_add(&self.pos_embed)?;
        let mut xs = match &self.prefix_tokens {
            Some(prefix) => {
                let dim = prefix.dim(D::Minus1)?;
                let n = prefix.dim(1)?;
                Tensor::cat(&[prefix.broadcast_as((b, n, dim))?, xs], 1)?
            }
            None => xs,
        };
        for block in &self.blocks {
            xs = block.forward(&xs, kernels)?;
        }
        xs.narrow(1, self.cfg.num_prefix_tokens(), gh * gw)
    }
}
