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

/// The checkpoint in `dir` and its model, loaded in `dtype` on the CPU.
pub fn load_at(dir: &Path, dtype: DType) -> (Checkpoint, OpenVla) {
    let ckpt = Checkpoint::open(dir).unwrap();
    let model = OpenVla::load(
        &ckpt,
        &gated_vla::model::LoadOptions::float(dtype),
        &Device::Cpu,
    )
    .unwrap();
    (ckpt, model)
}

pub fn load(variant: &str, dtype: DType) -> (Checkpoint, OpenVla) {
    load_at(&fixtures().join(variant), dtype)
}

/// An f32 engine on the checkpoint in `dir`.
pub fn engine_at(dir: &Path, config: EngineConfig) -> Engine {
    let (ckpt, model) = load_at(dir, DType::F32);
    Engine::new(model, &ckpt, config).unwrap()
}

/// An f32 engine on a fixture, with its reference's unnorm key.
pub fn engine(variant: &str, cache: CacheConfig) -> Engine {
    let config = EngineConfig {
        cache,
        preprocessing: Default::default(),
        unnorm_key: Some(reference(variant).unnorm_key),
    };
    engine_at(&fixtures().join(variant), config)
}

pub fn mode(mode: CacheMode) -> CacheConfig {
    CacheConfig {
        mode,
        ..CacheConfig::default()
    }
}

/// Which patches of an overlay are tinted (a pixel of the tint moved off the frame the model saw)
/// and outlined (the corner is the outline's colour), as ids over all cameras.
pub fn overlay_marks(
    overlay: &RgbImage,
    frames: &[RgbImage],
    patch: u32,
    scale: u32,
) -> (Vec<usize>, Vec<usize>) {
    use gated_vla::plots::overlay::{patch_origin, tint_probe, GAP, OUTLINE};
    let fw = frames[0].width();
    let per_image = (fw / patch) * (frames[0].height() / patch);
    let (mut tinted, mut outlined) = (Vec::new(), Vec::new());
    for (image, frame) in frames.iter().enumerate() {
        let image = image as u32;
        for id in 0..per_image {
            let (cx, cy) = tint_probe(image, id, fw, patch, scale);
            let seen = frame.get_pixel((cx - image * (fw * scale + GAP)) / scale, cy / scale);
            if overlay.get_pixel(cx, cy) != seen {
                tinted.push((image * per_image + id) as usize);
            }
            let (ox, oy) = patch_origin(image, id, fw, patch, scale);
            if *overlay.get_pixel(ox, oy) == OUTLINE {
                outlined.push((image * per_image + id) as usize);
            }
        }
    }
    (tinted, outlined)
}
