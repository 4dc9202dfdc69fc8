//! OpenVLA (Prismatic) in candle: vision towers, projector, Llama, prompt, and loading.

pub mod checkpoint;
pub mod config;
pub mod decode;
pub mod linear;
pub mod llama;
pub mod oft;
pub mod projector;
pub mod prompt;
pub mod quant;
pub mod vit;
pub mod weights;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Module, Tensor};
use image::RgbImage;

use crate::preprocess::normalized_pixels;
pub use checkpoint::Checkpoint;
pub use config::{OpenVlaConfig, VisionTowerConfig};
pub use llama::{KvStore, Llama, LlamaOutput, LlamaPass};
use oft::OftModules;
use projector::Projector;
pub use prompt::PromptTokenizer;
pub use quant::LlmQuant;
use quant::QuantSource;
use vit::VisionTransformer;

/// A vision tower with the normalization its pixels get.
struct Tower {
    vit: VisionTransformer,
    mean: [f32; 3],
    std: [f32; 3],
}

pub struct OpenVla {
    pub config: OpenVlaConfig,
    towers: Vec<Tower>,
    projector: Projector,
    pub llm: Llama,
    pub tokenizer: PromptTokenizer,
    /// The proprio projector and action head of an OpenVLA-OFT checkpoint.
    pub oft: Option<OftModules>,
    /// Bytes of the towers', projector's and LLM's weights as loaded (OFT's heads aside).
    pub weight_bytes: usize,
    /// The block format of the LLM's linear layers, if quantized.
    pub quantization: Option<LlmQuant>,
    dtype: DType,
    device: Device,
}

/// How the weights are held in memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// The compute dtype of every float tensor.
    pub dtype: DType,
    /// Quantize the LLM's linear layers as they load (a quantized checkpoint needs none).
    pub quantize: Option<LlmQuant>,
}

impl Default for LoadOptions {
    /// f32, not quantized: the reference's numerics.
    fn default() -> Self {
        Self::float(DType::F32)
    }
}

impl LoadOptions {
    pub fn float(dtype: DType) -> Self {
        Self {
            dtype,
            quantize: None,
        }
    }
}

/// The blocks of a quantized checkpoint, or those a float one is quantized to.
fn quant_source(ckpt: &Checkpoint, options: &LoadOptions) -> Result<Option<QuantSource>> {
    let source = match (&ckpt.quantized_llm, options.quantize) {
        (Some(gguf), wanted) => {
            let stored = QuantSource::stored(gguf)?;
            if let Some(wanted) = wanted.filter(|&w| w != stored.quant) {
                bail!(
                    "{} holds {} blocks; {wanted} needs the float checkpoint it was made from",
                    ckpt.dir.display(),
                    stored.quant
                );
            }
            stored
        }
        (None, Some(quant)) => QuantSource::at_load(quant),
        (None, None) => return Ok(None),
    };
    if options.dtype != DType::F32 {
        bail!(
            "quantized LLM weights run with f32 activations, not {:?}",
            options.dtype
        );
    }
    Ok(Some(source))
}

impl OpenVla {
    /// Loads every tensor inference needs (floats converted to `options.dtype`, the LLM's
    /// linear layers quantized if asked or stored so); errors name the tensor.
    pub fn load(ckpt: &Checkpoint, options: &LoadOptions, device: &Device) -> Result<Self> {
        let config = ckpt.config.clone();
        let dtype = options.dtype;
        let quant = quant_source(ckpt, options)?;
        let (vb, loaded_bytes) = ckpt.var_builder(dtype, device)?;
        let tower_cfgs = config.vision_towers()?;
        let names = ["featurizer", "fused_featurizer"];
        let mut towers = Vec::new();
        for (i, cfg) in tower_cfgs.iter().enumerate() {
            let vit = VisionTransformer::new(cfg, vb.pp("vision_backbone").pp(names[i]))
                .with_context(|| {
                    format!("{}: vision tower {:?}", ckpt.dir.display(), cfg.timm_id)
                })?;
            let (mean, std) = match &ckpt.preprocessor {
                Some(pre)
                    if pre.means.len() == tower_cfgs.len()
                        && pre.stds.len() == tower_cfgs.len() =>
                {
                    (pre.means[i], pre.stds[i])
                }
                Some(_) => bail!(
                    "{}: preprocessor_config.json has means/stds for a different number of towers",
                    ckpt.dir.display()
                ),
                None => (cfg.image_mean, cfg.image_std),
            };
            towers.push(Tower { vit, mean, std });
        }
        let first = &tower_cfgs[0];
        if let Some(other) = tower_cfgs
            .iter()
            .find(|t| t.image_size != first.image_size || t.num_patches() != first.num_patches())
        {
            bail!(
                "vision towers {:?} and {:?} disagree on image size or patch grid",
                first.timm_id,
                other.timm_id
            );
        }
        let vision_dim = tower_cfgs.iter().map(|t| t.embed_dim).sum();
        let llm_dim = config.text_config.hidden_size;
        let projector = Projector::new(
            vision_dim,
            llm_dim,
            config.use_fused_vision_backbone,
            vb.pp("projector"),
        )
        .with_context(|| format!("{}: projector", ckpt.dir.display()))?;
        let llm_weights = linear::LlmWeights::new(vb.pp("language_model"), quant.as_ref());
        let llm = Llama::new(&config.text_config, &llm_weights)
            .with_context(|| format!("{}: language model", ckpt.dir.display()))?;
        let tokenizer = PromptTokenizer::from_file(&ckpt.tokenizer_file)?;
        let oft = ckpt
            .oft
            .clone()
            .map(|cfg| OftModules::load(&ckpt.dir, cfg, llm_dim, dtype, device))
            .transpose()?;
        if config.base_vocab_size() < config.n_action_bins {
            bail!(
                "text_config.vocab_size {} minus pad_to_multiple_of {} leaves fewer ids than n_action_bins {}",
                config.text_config.vocab_size,
                config.pad_to_multiple_of,
                config.n_action_bins
            );
        }
        Ok(Self {
            config,
            towers,
            projector,
            llm,
            tokenizer,
            oft,
            weight_bytes: loaded_bytes.load(std::sync::atomic::Ordering::Relaxed)
                - quant.as_ref().map_or(0, |q| q.float_bytes_read())
                + quant.as_ref().map_or(0, |q| q.block_bytes()),
            quantization: quant.as_ref().map(|q| q.quant),
            dtype,
            device: device.clone(),
        })
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn tower_configs(&self) -> Vec<&VisionTowerConfig> {
        self.towers.iter().map(|t| t.vit.config()).collect()
    }

    /// The side of the square frame the towers take.
    pub fn image_size(&self) -> u32 {
        self.towers[0].vit.config().image_size as u32
    }

    pub fn patch_size(&self) -> usize {
        self.towers[0].vit.config().patch_size
    }

    pub fn num_patches(&self) -> usize {
        self.towers[0].vit.config().num_patches()
    }

    /// Per-tower patch features of a prepared frame: `[patches, D]` each.
    pub fn vision_features(&self, frame: &RgbImage) -> Result<Vec<Tensor>> {
        self.vision_features_batch(&[frame])?
            .into_iter()
            .map(|t| Ok(t.squeeze(0)?))
            .collect()
    }

    /// Each tower's patch features `[frames, patches, dim]` of prepared frames, every frame
    /// in one batch.
    fn vision_features_batch(&self, frames: &[&RgbImage]) -> Result<Vec<Tensor>> {
        use rayon::prelude::*;
        let features = |tower: &Tower| -> Result<Tensor> {
            let pixels = frames
                .iter()
                .map(|f| normalized_pixels(f, tower.mean, tower.std, self.dtype, &self.device))
                .collect::<Result<Vec<_>>>()?;
            Ok(tower.vit.forward(&Tensor::cat(&pixels, 0)?)?)
        };
        // On the CPU the towers share the thread pool; a GPU queues them on one stream.
        if crate::kernels::native_device(&self.device) {
            self.towers.par_iter().map(features).collect()
        } else {
            self.towers.iter().map(features).collect()
        }
    }

    /// Projected patch embeddings `[patches, hidden]` of a prepared frame.
    pub fn patch_embeddings(&self, frame: &RgbImage) -> Result<Tensor> {
        let mut one = self.patch_embeddings_batch(&[frame])?;
        one.pop().context("no patch embeddings")
    }

    /// Projected patch embeddings `[patches, hidden]` of each prepared frame, the towers and
    /// the projector run once on all of them.
    pub fn patch_embeddings_batch(&self, frames: &[&RgbImage]) -> Result<Vec<Tensor>> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let features = Tensor::cat(&self.vision_features_batch(frames)?, 2)?;
        let projected = self.projector.forward(&features)?;
        (0..frames.len()).map(|i| Ok(projected.get(i)?)).collect()
    }

    /// `[BOS] + patch embeddings + embeddings of prompt_ids[1..]`, one row per position.
    pub fn prompt_embeddings(&self, patches: &Tensor, prompt_ids: &[u32]) -> Result<Tensor> {
        let text = self.llm.embed(prompt_ids)?;
        let rest = prompt_ids.len() - 1;
        Ok(Tensor::cat(
            &[
                text.narrow(0, 0, 1)?,
                patches.clone(),
                text.narrow(0, 1, rest)?,
            ],
            0,
        )?)
    }

    /// OFT's projected proprio row `[1, hidden]` from a normalized proprio vector.
    pub fn proprio_embedding(&self, normalized: &[f32]) -> Result<Tensor> {
        let Some(projector) = self.oft.as_ref().and_then(|o| o.proprio.as_ref()) else {
            bail!("this checkpoint has no proprio projector");
        };
        let xs = Tensor::new(normalized, &self.device)?
            .unsqueeze(0)?
            .to_dtype(self.dtype)?;
        Ok(projector.forward(&xs)?)
    }

    pub fn projector_macs_per_row(&self) -> u64 {
        self.projector.macs_per_row()
    }
}
