//! The embedded demo: a tiny checkpoint in the published layout and a short episode of
//! frames, so the tools run with no download. Written out once to a directory and then
//! loaded through the normal checkpoint loader.

use std::path::PathBuf;

use anyhow::{Context, Result};
use image::RgbImage;

const FILES: [(&str, &[u8]); 6] = [
    (
        "config.json",
        include_bytes!("../tests/fixtures/tiny-sharded/config.json"),
    ),
    (
        "model.safetensors.index.json",
        include_bytes!("../tests/fixtures/tiny-sharded/model.safetensors.index.json"),
    ),
    (
        "model-00001-of-00002.safetensors",
        include_bytes!("../tests/fixtures/tiny-sharded/model-00001-of-00002.safetensors"),
    ),
    (
        "model-00002-of-00002.safetensors",
        include_bytes!("../tests/fixtures/tiny-sharded/model-00002-of-00002.safetensors"),
    ),
    (
        "tokenizer.json",
        include_bytes!("../tests/fixtures/tiny-sharded/tokenizer.json"),
    ),
    (
        "preprocessor_config.json",
        include_bytes!("../tests/fixtures/tiny-sharded/preprocessor_config.json"),
    ),
];

const FRAMES: [&[u8]; 6] = [
    include_bytes!("../tests/fixtures/frames/frame_000.png"),
    include_bytes!("../tests/fixtures/frames/frame_001.png"),
    include_bytes!("../tests/fixtures/frames/frame_002.png"),
    include_bytes!("../tests/fixtures/frames/frame_003.png"),
    include_bytes!("../tests/fixtures/frames/frame_004.png"),
    include_bytes!("../tests/fixtures/frames/frame_005.png"),
];

/// The demo's Llama-like BPE tokenizer, also used by random-weight benchmark checkpoints.
pub const TOKENIZER_JSON: &[u8] = include_bytes!("../tests/fixtures/tiny-sharded/tokenizer.json");

pub const DEMO_INSTRUCTION: &str = "Pick up the Red block and place it in the bowl";

/// Writes the demo checkpoint (if not there yet) and returns its directory.
pub fn checkpoint_dir() -> Result<PathBuf> {
    let total: usize = FILES.iter().map(|(_, b)| b.len()).sum();
    let dir = std::env::temp_dir().join(format!("gated-vla-demo-{total:x}"));
    for (name, bytes) in FILES {
        let path = dir.join(name);
        if std::fs::metadata(&path).map(|m| m.len() as usize).ok() != Some(bytes.len()) {
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            let tmp = dir.join(format!(".{name}.{}", std::process::id()));
            std::fs::write(&tmp, bytes)
                .with_context(|| format!("cannot write {}", tmp.display()))?;
            std::fs::rename(&tmp, &path)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
    }
    Ok(dir)
}

/// The demo episode: a moving object on a static background, frame 3 repeats frame 2.
pub fn frames() -> Result<Vec<RgbImage>> {
    FRAMES
        .iter()
        .map(|bytes| Ok(image::load_from_memory(bytes)?.to_rgb8()))
        .collect()
}
