//! Quantized LLM weights: the language model's linear layers and lm_head in ggml block
//! formats (candle's block types and dot kernels), the towers, projector, embeddings and
//! norms in float.
//!
//! A float checkpoint is quantized as it loads; a checkpoint written by `gvla quantize`
//! carries the blocks in a GGUF file beside a safetensors file of the float tensors, and loads
//! without re-quantizing.

use std::borrow::Cow;
use std::fmt;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Once;

use anyhow::Context;
use candle_core::quantized::{gguf_file, GgmlDType, QMatMul, QStorage, QTensor};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::kernels::blocks::BlockWeight;
use crate::kernels::contiguous_f32;

/// A block format for the LLM's linear layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum LlmQuant {
    /// 8-bit, one f16 scale per 32 weights (8.5 bits a weight).
    #[serde(rename = "q8_0")]
    Q8_0,
    /// 4-bit k-quants, super-blocks of 256 (4.5 bits a weight).
    #[serde(rename = "q4k")]
    Q4k,
}

impl LlmQuant {
    pub const ALL: [LlmQuant; 2] = [LlmQuant::Q8_0, LlmQuant::Q4k];

    pub fn ggml(self) -> GgmlDType {
        match self {
            Self::Q8_0 => GgmlDType::Q8_0,
            Self::Q4k => GgmlDType::Q4K,
        }
    }

    /// Bytes of a weight, its block's scales included.
    pub fn bytes_per_weight(self) -> f64 {
        self.ggml().type_size() as f64 / self.block_size() as f64
    }

    /// Input widths must be a multiple of this (blocks run along a weight row).
    pub fn block_size(self) -> usize {
        self.ggml().block_size()
    }

    /// The blocks a weight `in_dim` wide takes: q4k's super-blocks of 256 do not fit every
    /// width (the shipped policy's 96, the fixtures' 64), and such a weight takes q8_0, so that
    /// `--quantize q4k` runs on every checkpoint.
    pub fn for_width(self, in_dim: usize) -> Self {
        match self {
            Self::Q4k if !in_dim.is_multiple_of(self.block_size()) => Self::Q8_0,
            other => other,
        }
    }
}

/// Says once, for a model, that some of its weights fall back from q4k to q8_0.
fn say_fallback(said: &Once, quant: LlmQuant, in_dim: usize) {
    if quant.for_width(in_dim) != quant {
        said.call_once(|| {
            tracing::info!(
                "{quant} needs input widths that are multiples of {}: weights {in_dim} wide \
                 (and any other such width) take {} blocks",
                quant.block_size(),
                quant.for_width(in_dim)
            )
        });
    }
}

impl fmt::Display for LlmQuant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

snake_case_from_str!(LlmQuant, "quantization", "q8_0" => LlmQuant::Q8_0, "q4k" => LlmQuant::Q4k);

/// The GGUF file of a quantized checkpoint.
pub const GGUF_FILE: &str = "llm.gguf";
/// GGUF metadata key naming the block format.
pub const GGUF_QUANT_KEY: &str = "gated_vla.quantization";

/// Blocks stored by `gvla quantize`.
struct StoredBlocks {
    path: PathBuf,
    content: gguf_file::Content,
}

/// Where the LLM's quantized linear weights come from, with the bytes it has handed out.
pub struct QuantSource {
    pub quant: LlmQuant,
    stored: Option<StoredBlocks>,
    /// Float bytes read through the VarBuilder only to be quantized (not kept).
    float_bytes_read: AtomicUsize,
    /// Bytes of the blocks kept.
    block_bytes: AtomicUsize,
    /// Whether the q4k -> q8_0 fallback has been said.
    fallback_said: Once,
}

impl QuantSource {
    /// Quantizes float weights as they load.
    pub fn at_load(quant: LlmQuant) -> Self {
        Self {
            quant,
            stored: None,
            float_bytes_read: AtomicUsize::new(0),
            block_bytes: AtomicUsize::new(0),
            fallback_said: Once::new(),
        }
    }

    /// The blocks of a quantized checkpoint's GGUF file.
    pub fn stored(path: &Path) -> anyhow::Result<Self> {
        let content = read_gguf_header(path)?;
        let quant = match content.metadata.get(GGUF_QUANT_KEY) {
            Some(v) => v
                .to_string()
                .ok()
                .and_then(|s| s.parse::<LlmQuant>().ok())
                .with_context(|| format!("{}: bad {GGUF_QUANT_KEY}", path.display()))?,
            None => anyhow::bail!(
                "{}: no {GGUF_QUANT_KEY} metadata (not written by gvla quantize)",
                path.display()
            ),
        };
        Ok(Self {
            quant,
            stored: Some(StoredBlocks {
                path: path.to_path_buf(),
                content,
            }),
            float_bytes_read: AtomicUsize::new(0),
            block_bytes: AtomicUsize::new(0),
            fallback_said: Once::new(),
        })
    }

    pub fn float_bytes_read(&self) -> usize {
        self.float_bytes_read.load(Ordering::Relaxed)
    }

    pub fn block_bytes(&self) -> usize {
        self.block_bytes.load(Ordering::Relaxed)
    }

    /// The `[sum(outs), in]` blocks of the `(out, vb)` parts stacked in order, for our CPU
    /// kernels; each part's weight is `vb`'s `weight`.
    pub fn blocks(&self, in_dim: usize, parts: &[(usize, VarBuilder)]) -> Result<BlockWeight> {
        let (bytes, rows, quant) = self.stacked_bytes(in_dim, parts)?;
        let weight = BlockWeight::from_bytes(&bytes, rows, in_dim, quant.ggml())?;
        self.block_bytes
            .fetch_add(weight.size_in_bytes(), Ordering::Relaxed);
        Ok(weight)
    }

    /// The same blocks as candle's `QMatMul` on `device` (a GPU's quantized kernels).
    pub fn device_blocks(
        &self,
        in_dim: usize,
        parts: &[(usize, VarBuilder)],
        device: &Device,
    ) -> Result<QMatMul> {
        let (bytes, rows, quant) = self.stacked_bytes(in_dim, parts)?;
        let storage = QStorage::from_data(Cow::Owned(bytes), device, quant.ggml())?;
        let blocks = QTensor::new(storage, (rows, in_dim))?;
        self.block_bytes
            .fetch_add(blocks.storage_size_in_bytes(), Ordering::Relaxed);
        QMatMul::from_qtensor(blocks)
    }

    /// The parts' blocks, row-stacked, as ggml lays them out, their rows and their type.
    fn stacked_bytes(
        &self,
        in_dim: usize,
        parts: &[(usize, VarBuilder)],
    ) -> Result<(Vec<u8>, usize, LlmQuant)> {
        say_fallback(&self.fallback_said, self.quant, in_dim);
        let quant = self.quant.for_width(in_dim);
        check_width(quant, in_dim, &parts[0].1.prefix())?;
        let rows = parts.iter().map(|(out, _)| out).sum();
        let bytes = match &self.stored {
            // Blocks run along rows: row-stacking quantized tensors concatenates their bytes.
            Some(stored) => parts
                .iter()
                .map(|(out, vb)| {
                    let t = stored.blocks(&weight_name(vb), (*out, in_dim), quant)?;
                    Ok(t.data()?.into_owned())
                })
                .collect::<Result<Vec<_>>>()?
                .concat(),
            None => {
                let weights = parts
                    .iter()
                    .map(|(out, vb)| vb.get((*out, in_dim), "weight"))
                    .collect::<Result<Vec<_>>>()?;
                let bytes: usize = weights
                    .iter()
                    .map(|w| w.elem_count() * w.dtype().size_in_bytes())
                    .sum();
                self.float_bytes_read.fetch_add(bytes, Ordering::Relaxed);
                quantized_bytes(&Tensor::cat(&weights, 0)?, quant)?
            }
        };
        Ok((bytes, rows, quant))
    }
}

impl StoredBlocks {
    fn blocks(&self, name: &str, shape: (usize, usize), quant: LlmQuant) -> Result<QTensor> {
        let mut file = BufReader::new(File::open(&self.path)?);
        let t = self
            .content
            .tensor(&mut file, name, &Device::Cpu)
            .map_err(|e| candle_core::Error::msg(format!("{}: {e}", self.path.display())))?;
        if t.dtype() != quant.ggml() || t.shape().dims() != [shape.0, shape.1] {
            candle_core::bail!(
                "{}: tensor {name} is {:?} {:?}, expected {quant} {shape:?}",
                self.path.display(),
                t.dtype(),
                t.shape().dims()
            );
        }
        Ok(t)
    }
}

fn weight_name(vb: &VarBuilder) -> String {
    format!("{}.weight", vb.prefix())
}

pub fn read_gguf_header(path: &Path) -> anyhow::Result<gguf_file::Content> {
    let mut file = BufReader::new(
        File::open(path).with_context(|| format!("cannot open {}", path.display()))?,
    );
    gguf_file::Content::read(&mut file)
        .with_context(|| format!("{}: not a readable GGUF file", path.display()))
}

fn check_width(quant: LlmQuant, in_dim: usize, name: &str) -> Result<()> {
    if !in_dim.is_multiple_of(quant.block_size()) {
        candle_core::bail!(
            "{name}: input width {in_dim} is not a multiple of {quant}'s block of {}; \
             this model's shapes do not allow {quant}",
            quant.block_size()
        );
    }
    Ok(())
}

fn qtensor_from_bytes(
    bytes: Cow<[u8]>,
    rows: usize,
    cols: usize,
    quant: LlmQuant,
) -> Result<QTensor> {
    let storage = QStorage::from_data(bytes, &Device::Cpu, quant.ggml())?;
    QTensor::new(storage, (rows, cols))
}

/// Rows of weights per quantization task: bands small enough to spread over every thread.
const QUANTIZE_BAND_ROWS: usize = 256;

/// Quantizes a `[rows, cols]` tensor, bands of rows in parallel (candle's quantizer is
/// single-threaded, and a 7B has 6.5e9 weights to quantize).
pub fn quantize_rows(weight: &Tensor, quant: LlmQuant) -> Result<QTensor> {
    let (rows, cols) = weight.dims2()?;
    qtensor_from_bytes(
        Cow::Owned(quantized_bytes(weight, quant)?),
        rows,
        cols,
        quant,
    )
}

/// The blocks of `quantize_rows`, as bytes.
fn quantized_bytes(weight: &Tensor, quant: LlmQuant) -> Result<Vec<u8>> {
    let (_, cols) = weight.dims2()?;
    check_width(quant, cols, "weight")?;
    // Quantized on the host: a GPU's float weight is copied back once.
    let weight = weight
        .to_device(&Device::Cpu)?
        .to_dtype(DType::F32)?
        .contiguous()?;
    let (storage, layout) = weight.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else {
        candle_core::bail!("quantizing needs a CPU weight");
    };
    let bands = contiguous_f32(cpu, layout, "quantize")?
        .par_chunks(QUANTIZE_BAND_ROWS * cols)
        .map(|band| {
            // Each band its own tensor: candle's quantizer reads the storage from its start,
            // whatever a view's offset.
            let band = Tensor::from_slice(band, (band.len() / cols, cols), &Device::Cpu)?;
            Ok(QTensor::quantize(&band, quant.ggml())?.data()?.into_owned())
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(bands.concat())
}

/// What `write_quantized_checkpoint` wrote.
#[derive(Debug)]
pub struct QuantizedCheckpoint {
    pub quantized_tensors: usize,
    pub block_bytes: u64,
    pub float_tensors: usize,
    pub float_bytes: u64,
}

/// Writes `ckpt` to `out` with the LLM's linear layers and lm_head in `quant` blocks
/// (`llm.gguf`, the published tensor names) and every other tensor as it was
/// (`model.safetensors`); the other files of the snapshot are copied.
pub fn write_quantized_checkpoint(
    ckpt: &super::Checkpoint,
    out: &Path,
    quant: LlmQuant,
) -> anyhow::Result<QuantizedCheckpoint> {
    if ckpt.quantized_llm.is_some() {
        anyhow::bail!("{} is quantized already", ckpt.dir.display());
    }
    if out.canonicalize().ok() == ckpt.dir.canonicalize().ok() {
        anyhow::bail!("--out must differ from the checkpoint directory");
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let quantized: Vec<(String, [usize; 2])> =
        super::Llama::quantized_weights(&ckpt.config.text_config)
            .into_iter()
            .map(|(name, shape)| (format!("language_model.{name}"), shape))
            .collect();
    let blocks = quantize_tensors(ckpt, &quantized, quant)?;
    let value = gguf_file::Value::String(quant.as_str().to_string());
    let tensors: Vec<(&str, &QTensor)> = quantized
        .iter()
        .zip(&blocks)
        .map(|((name, _), t)| (name.as_str(), t))
        .collect();
    let gguf = out.join(GGUF_FILE);
    let mut file = std::io::BufWriter::new(
        File::create(&gguf).with_context(|| format!("cannot create {}", gguf.display()))?,
    );
    gguf_file::write(&mut file, &[(GGUF_QUANT_KEY, &value)], &tensors)
        .with_context(|| format!("cannot write {}", gguf.display()))?;
    let skip: std::collections::HashSet<&str> = quantized.iter().map(|(n, _)| n.as_str()).collect();
    let (float_tensors, float_bytes) =
        copy_float_tensors(ckpt, &skip, &out.join("model.safetensors"))?;
    copy_other_files(ckpt, out)?;
    Ok(QuantizedCheckpoint {
        quantized_tensors: blocks.len(),
        block_bytes: blocks
            .iter()
            .map(|b| b.storage_size_in_bytes() as u64)
            .sum(),
        float_tensors,
        float_bytes,
    })
}

/// Each weight read in f32 and quantized in turn (one float weight in memory at a time).
fn quantize_tensors(
    ckpt: &super::Checkpoint,
    names: &[(String, [usize; 2])],
    quant: LlmQuant,
) -> anyhow::Result<Vec<QTensor>> {
    let (vb, _) = ckpt.var_builder(DType::F32, &Device::Cpu)?;
    let progress = indicatif::ProgressBar::new(names.len() as u64);
    let fallback_said = Once::new();
    let blocks = names
        .iter()
        .map(|(name, [rows, cols])| {
            let weight = vb.get((*rows, *cols), name)?;
            progress.inc(1);
            say_fallback(&fallback_said, quant, *cols);
            quantize_rows(&weight, quant.for_width(*cols)).with_context(|| format!("tensor {name}"))
        })
        .collect();
    progress.finish_and_clear();
    blocks
}

/// The tensors not in `skip`, bytes as they were, into one safetensors file.
fn copy_float_tensors(
    ckpt: &super::Checkpoint,
    skip: &std::collections::HashSet<&str>,
    path: &Path,
) -> anyhow::Result<(usize, u64)> {
    let files = ckpt.weight_files()?;
    let maps = files
        .iter()
        .map(|f| {
            let file = File::open(f).with_context(|| format!("cannot open {}", f.display()))?;
            // SAFETY: the shards are not modified while this copy runs.
            unsafe { memmap2::Mmap::map(&file) }
                .with_context(|| format!("cannot map {}", f.display()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut views = Vec::new();
    for (map, file) in maps.iter().zip(files) {
        let st = safetensors::SafeTensors::deserialize(map)
            .with_context(|| format!("{}: bad safetensors", file.display()))?;
        views.extend(
            st.tensors()
                .into_iter()
                .filter(|(name, _)| !skip.contains(name.as_str())),
        );
    }
    let count = views.len();
    let bytes = views.iter().map(|(_, v)| v.data().len() as u64).sum();
    safetensors::serialize_to_file(views, None, path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok((count, bytes))
}

/// Everything in the snapshot but its weight shards and their index (config, tokenizer,
/// statistics, OFT's heads).
fn copy_other_files(ckpt: &super::Checkpoint, out: &Path) -> anyhow::Result<()> {
    let weight_files = ckpt.weight_files()?;
    for entry in std::fs::read_dir(&ckpt.dir)? {
        let path = entry?.path();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        if !path.is_file() || weight_files.contains(&path) || name == "model.safetensors.index.json"
        {
            continue;
        }
        std::fs::copy(&path, out.join(name))
            .with_context(|| format!("cannot copy {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn banded_quantization_equals_whole_tensor() -> Result<()> {
        let w = Tensor::randn(0f32, 1., (600, 256), &Device::Cpu)?;
        for quant in LlmQuant::ALL {
            let banded = quantize_rows(&w, quant)?;
            let whole = QTensor::quantize(&w, quant.ggml())?;
            assert_eq!(banded.data()?, whole.data()?, "{quant}");
            assert_eq!(banded.shape().dims(), &[600, 256]);
        }
        Ok(())
    }

    #[test]
    fn q4k_falls_back_to_q8_0_where_its_super_blocks_do_not_fit() {
        assert_eq!(LlmQuant::Q4k.for_width(96), LlmQuant::Q8_0);
        assert_eq!(LlmQuant::Q4k.for_width(512), LlmQuant::Q4k);
        assert_eq!(LlmQuant::Q8_0.for_width(96), LlmQuant::Q8_0);
        // The blocks themselves still refuse a width they do not divide.
        let w = Tensor::zeros((4, 96), DType::F32, &Device::Cpu).unwrap();
        let err = quantize_rows(&w, LlmQuant::Q4k).unwrap_err().to_string();
        assert!(
            err.contains("not a multiple of q4k's block of 256"),
            "{err}"
        );
        let w = Tensor::zeros((4, 100), DType::F32, &Device::Cpu).unwrap();
        let err = quantize_rows(&w, LlmQuant::Q8_0).unwrap_err().to_string();
        assert!(
            err.contains("not a multiple of q8_0's block of 32"),
            "{err}"
        );
    }

    #[test]
    fn names_round_trip() {
        for q in LlmQuant::ALL {
            assert_eq!(q.as_str().parse::<LlmQuant>().unwrap(), q);
        }
        assert!("q5".parse::<LlmQuant>().is_err());
    }
}
