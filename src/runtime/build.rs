//! One way to build the engine, for every front end: open the checkpoint (or the embedded
//! one), load the model, and resolve the cache settings — the model family's defaults, then
//! what the user set.

use std::path::PathBuf;
use std::sync::{Arc, Mutex, Weak};

use anyhow::{Context, Result};
use candle_core::Device;

use super::device::ComputeDevice;
use super::embedded;
use crate::model::{Checkpoint, LoadOptions, OpenVla};
use crate::policy::{CacheConfig, CacheOverrides, Engine, EngineConfig};
use crate::preprocess::Preprocessing;

/// Everything that decides which engine a front end gets.
#[derive(Debug, Clone, Default)]
pub struct EngineSpec {
    /// A checkpoint directory in the Hugging Face layout; `None`: the embedded policy.
    pub checkpoint: Option<PathBuf>,
    pub load: LoadOptions,
    pub device: ComputeDevice,
    pub cache: CacheOverrides,
    pub preprocessing: Preprocessing,
    pub unnorm_key: Option<String>,
}

/// The cache settings a model family starts from: OpenVLA's or OpenVLA-OFT's (θ_m 0.65 /
/// 0.50), with the patch counts scaled to the checkpoint's patch grid.
pub fn family_defaults(ckpt: &Checkpoint) -> Result<CacheConfig> {
    let towers = ckpt.config.vision_towers()?;
    let tower = towers
        .first()
        .context("the checkpoint has no vision tower")?;
    Ok(CacheConfig::for_model(
        ckpt.oft.is_some(),
        tower.num_patches(),
    ))
}

impl EngineSpec {
    pub fn checkpoint_dir(&self) -> Result<PathBuf> {
        match &self.checkpoint {
            Some(dir) => Ok(dir.clone()),
            None => embedded::checkpoint_dir(),
        }
    }

    /// Opens the device (first: a CPU-only binary asked for a GPU reads no weights) and the
    /// checkpoint, and builds the engine.
    pub fn build(&self) -> Result<Engine> {
        self.build_sharing(&ModelCache::default())
    }

    /// `build`, the model taken from `models` when one of the same checkpoint, load options
    /// and device is loaded already: the robots of one process share its weights.
    pub fn build_sharing(&self, models: &ModelCache) -> Result<Engine> {
        let device = self.device.open()?;
        let dir = self.checkpoint_dir()?;
        let ckpt = Checkpoint::open(&dir)?;
        let key = ModelKey {
            dir: dir.canonicalize().unwrap_or_else(|_| dir.clone()),
            load: self.load,
            device: self.device,
        };
        let mut loaded = models.lock();
        loaded.retain(|(_, model)| model.strong_count() > 0);
        if let Some(model) = loaded
            .iter()
            .find(|(k, _)| *k == key)
            .and_then(|(_, m)| m.upgrade())
        {
            tracing::info!(checkpoint = %dir.display(), "sharing the model already loaded");
            return self.engine_on(model, &ckpt);
        }
        let engine = self
            .build_from(&ckpt, &device)
            .with_context(|| format!("cannot load the model from {}", dir.display()))?;
        loaded.push((key, Arc::downgrade(&engine.shared_model())));
        tracing::info!(
            checkpoint = %dir.display(),
            device = %self.device,
            dtype = ?self.load.dtype,
            quantization = engine.model().quantization.map_or("none", |q| q.as_str()),
            "model loaded"
        );
        Ok(engine)
    }

    /// Builds an engine from an open checkpoint (the bench loads one checkpoint many times).
    pub fn build_from(&self, ckpt: &Checkpoint, device: &Device) -> Result<Engine> {
        // Refused before the weights are read: a bad knob should not cost a 7B load.
        self.cache_config(ckpt)?;
        let model = OpenVla::load(ckpt, &self.load, device)?;
        self.engine_on(Arc::new(model), ckpt)
    }

    /// An engine on a model already loaded from `ckpt`.
    pub fn engine_on(&self, model: Arc<OpenVla>, ckpt: &Checkpoint) -> Result<Engine> {
        Engine::new(
            model,
            ckpt,
            EngineConfig {
                cache: self.cache_config(ckpt)?,
                preprocessing: self.preprocessing,
                unnorm_key: self.unnorm_key.clone(),
            },
        )
    }

    fn cache_config(&self, ckpt: &Checkpoint) -> Result<CacheConfig> {
        let cache = self.cache.over(family_defaults(ckpt)?);
        cache.validate(ckpt.config.text_config.num_hidden_layers)?;
        Ok(cache)
    }
}

/// What makes two loads the same model.
#[derive(Debug, Clone, PartialEq, Eq)]
struct ModelKey {
    dir: PathBuf,
    load: LoadOptions,
    device: ComputeDevice,
}

type Loaded = Vec<(ModelKey, Weak<OpenVla>)>;

/// The models a process has loaded, while an engine holds them.
#[derive(Clone, Default)]
pub struct ModelCache {
    loaded: Arc<Mutex<Loaded>>,
}

impl ModelCache {
    /// Held across a load, so that two robots configured at once load it once.
    fn lock(&self) -> std::sync::MutexGuard<'_, Loaded> {
        self.loaded.lock().unwrap_or_else(|p| p.into_inner())
    }
}
