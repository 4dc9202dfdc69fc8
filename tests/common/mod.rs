#![allow(dead_code)] // each test binary uses a different part of these helpers

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use gated_vla::model::{Checkpoint, OpenVla};
use gated_vla::policy::{CacheConfig, CacheMode, Engine, EngineConfig};
use image::RgbImage;
use serde::Deserialize;

pub const VARIANTS: [&str; 3] = ["tiny-sharded", "tiny-gqa", "tiny-bf16-single"];

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

#[derive(Deserialize)]
pub struct Reference {
    pub instruction: String,
    pub unnorm_key: String,
    pub input_ids: Vec<u32>,
    pub frames: Vec<String>,
    pub steps: Vec<ReferenceStep>,
}

#[derive(Deserialize)]
pub struct ReferenceStep {
    pub token_ids: Vec<u32>,
    pub margin: f32,
    pub step_margins: Vec<f32>,
    pub action: Vec<f64>,
}

pub fn reference(variant: &str) -> Reference {
    let path = fixtures().join(variant).join("reference/reference.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

pub fn frames(reference: &Reference) -> Vec<RgbImage> {
    reference
        .frames
        .iter()
        .map(|f| image::open(fixtures().join(f)).unwrap().to_rgb8())
        .collect()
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
