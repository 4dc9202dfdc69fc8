//! A Hugging Face snapshot directory of an OpenVLA checkpoint.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use serde::Deserialize;

use super::config::{DatasetStatistics, OpenVlaConfig};
use super::oft::OftConfig;
use super::weights::ShardReader;

/// What a snapshot directory holds, validated but not yet loaded.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: OpenVlaConfig,
    pub weights: WeightSource,
    pub tokenizer_file: PathBuf,
    /// `config.json`'s `norm_stats`, overridden key by key by `dataset_statistics.json`.
    pub norm_stats: BTreeMap<String, DatasetStatistics>,
    /// Per-tower normalization from `preprocessor_config.json`, when present.
    pub preprocessor: Option<PreprocessorConfig>,
    /// `oft_config.json`: present for OpenVLA-OFT checkpoints.
    pub oft: Option<OftConfig>,
    /// The GGUF file of the LLM's quantized linear layers (a checkpoint `gvla quantize` wrote).
    pub quantized_llm: Option<PathBuf>,
}

/// Where the towers', projector's and LLM's tensors come from.
pub enum WeightSource {
    /// `model.safetensors` or the shards its index lists.
    Files(Vec<PathBuf>),
    /// Generated as they load (`gvla bench --weights in-memory`).
    Generated(Box<dyn GeneratedWeights>),
}

/// Weights generated as the model loads them rather than read from files (the fixtures'
/// seeded random weights, at shapes no file is kept of).
pub trait GeneratedWeights: Send + Sync {
    /// A backend that hands out the tensors on `device`, and its count of bytes handed out.
    fn backend(&self, device: &Device) -> Result<(Box<dyn SimpleBackend>, Arc<AtomicUsize>)>;
}

#[derive(Debug, Clone, Deserialize)]
pub struct PreprocessorConfig {
    pub means: Vec<[f32; 3]>,
    pub stds: Vec<[f32; 3]>,
}

#[derive(Deserialize)]
struct ShardIndex {
    weight_map: BTreeMap<String, String>,
}

impl Checkpoint {
    pub fn open(dir: &Path) -> Result<Self> {
        let files = if dir.is_dir() {
            find_weight_files(dir)?
        } else {
            Vec::new()
        };
        Self::open_with(dir, WeightSource::Files(files))
    }

    /// A snapshot whose weights are generated, not read (its config, tokenizer and OFT's
    /// heads are read as published).
    pub fn open_with_generated_weights(
        dir: &Path,
        weights: Box<dyn GeneratedWeights>,
    ) -> Result<Self> {
        Self::open_with(dir, WeightSource::Generated(weights))
    }

    fn open_with(dir: &Path, weights: WeightSource) -> Result<Self> {
        if !dir.is_dir() {
            bail!("checkpoint directory {} does not exist", dir.display());
        }
        let config = OpenVlaConfig::from_file(&dir.join("config.json"))?;
        let tokenizer_file = dir.join("tokenizer.json");
        if !tokenizer_file.is_file() {
            bail!("missing {}", tokenizer_file.display());
        }
        let mut norm_stats = config.norm_stats.clone();
        let stats_file = dir.join("dataset_statistics.json");
        if stats_file.is_file() {
            let overrides: BTreeMap<String, DatasetStatistics> = read_json(&stats_file)?;
            norm_stats.extend(overrides);
        }
        let pre_file = dir.join("preprocessor_config.json");
        let preprocessor = pre_file
            .is_file()
            .then(|| read_json::<PreprocessorConfig>(&pre_file))
            .transpose()?;
        let oft_file = dir.join("oft_config.json");
        let oft = oft_file
            .is_file()
            .then(|| read_json::<OftConfig>(&oft_file))
            .transpose()?;
        let gguf = dir.join(super::quant::GGUF_FILE);
        Ok(Self {
            quantized_llm: gguf.is_file().then_some(gguf),
            dir: dir.to_path_buf(),
            config,
            weights,
            tokenizer_file,
            norm_stats,
            preprocessor,
            oft,
        })
    }

    /// The weights, read and converted to `dtype` tensor by tensor as the model asks for them,
    /// with a counter of the bytes read so far.
    pub fn var_builder(
        &self,
        dtype: DType,
        device: &Device,
    ) -> Result<(VarBuilder<'static>, Arc<AtomicUsize>)> {
        let (backend, delivered): (Box<dyn SimpleBackend>, _) = match &self.weights {
            WeightSource::Files(files) => {
                let reader = ShardReader::open(files).with_context(|| {
                    format!("cannot read the safetensors of {}", self.dir.display())
                })?;
                let delivered = reader.delivered_bytes();
                (Box::new(reader), delivered)
            }
            WeightSource::Generated(weights) => weights.backend(device)?,
        };
        Ok((
            VarBuilder::from_backend(backend, dtype, device.clone()),
            delivered,
        ))
    }

    /// The safetensors files (a checkpoint of generated weights has none).
    pub fn weight_files(&self) -> Result<&[PathBuf]> {
        match &self.weights {
            WeightSource::Files(files) => Ok(files),
            WeightSource::Generated(_) => bail!(
                "{}: its weights are generated in memory, not stored",
                self.dir.display()
            ),
        }
    }
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    serde_path_to_error::deserialize(de)
        .map_err(|e| anyhow::anyhow!("{}: key `{}`: {}", path.display(), e.path(), e.inner()))
}

/// `model.safetensors`, or the shards listed by `model.safetensors.index.json`.
fn find_weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let index = dir.join("model.safetensors.index.json");
    if index.is_file() {
        let index: ShardIndex = read_json(&index)?;
        let shards: BTreeSet<&String> = index.weight_map.values().collect();
        let files: Vec<PathBuf> = shards.into_iter().map(|s| dir.join(s)).collect();
        if let Some(missing) = files.iter().find(|f| !f.is_file()) {
            bail!(
                "missing shard {} (listed in model.safetensors.index.json)",
                missing.display()
            );
        }
        return Ok(files);
    }
    let single = dir.join("model.safetensors");
    if single.is_file() {
        return Ok(vec![single]);
    }
    bail!(
        "no weights in {}: expected model.safetensors or model.safetensors.index.json with shards",
        dir.display()
    )
}
