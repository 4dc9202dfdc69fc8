#![allow(dead_code)] // each test binary uses a different part of these helpers

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use gated_vla::model::{Checkpoint, OpenVla};
use gated_vla::policy::{CacheConfig, CacheMode, Engine, EngineConfig};
use image::RgbImage;

#[allow(unused_imports)] // each test binary uses a different part of these helpers
pub use gated_vla::bench::goldens::VARIANTS;

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

pub use gated_vla::bench::goldens::Reference;

pub fn reference(variant: &str) -> Reference {
    Reference::read(&fixtures(), variant).unwrap()
}

pub fn frames(reference: &Reference) -> Vec<RgbImage> {
    reference.frames(&fixtures()).unwrap()
}

pub fn load(variant: &str, dtype: DType) -> (Checkpoint, OpenVla) {
    let ckpt = Checkpoint::open(&fixtures().join(variant)).unwrap();
    let model = OpenVla::load(
        &ckpt,
        &gated_vla::model::LoadOptions::float(dtype),
        &Device::Cpu,
    )
    .unwrap();
    (ckpt, model)
}

pub fn engine(variant: &str, cache: CacheConfig) -> Engine {
    let (ckpt, model) = load(variant, DType::F32);
    let unnorm_key = reference(variant).unnorm_key;
    Engine::new(
        model,
        &ckpt,
        EngineConfig {
            cache,
            preprocessing: Default::default(),
            unnorm_key: Some(unnorm_key),
        },
    )
    .unwrap()
}

pub fn mode(mode: CacheMode) -> CacheConfig {
    CacheConfig {
        mode,
        ..CacheConfig::default()
    }
}
