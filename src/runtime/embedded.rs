//! The embedded default: the policy trained in this repository on the simulated tabletop
//! (`gvla sim demos` + `gvla train`, a few MB in the published layout), so the node and the
//! tools run with no download. It is written out once to a directory and then loaded
//! through the normal checkpoint loader. Its demo episode is the simulator's
//! ([`crate::sim::demo_episode`]).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result};

const FILES: [(&str, &[u8]); 3] = [
    (
        "config.json",
        include_bytes!("../../tests/fixtures/sim-policy/config.json"),
    ),
    (
        "model.safetensors",
        include_bytes!("../../tests/fixtures/sim-policy/model.safetensors"),
    ),
    (
        "tokenizer.json",
        include_bytes!("../../tests/fixtures/sim-policy/tokenizer.json"),
    ),
];

/// A Llama-like BPE tokenizer for random-weight benchmark checkpoints.
pub const TOKENIZER_JSON: &[u8] =
    include_bytes!("../../tests/fixtures/tiny-sharded/tokenizer.json");

/// FNV-1a over every embedded byte: retrained weights have the same sizes, so the
/// directory is named by content.
fn fingerprint() -> u64 {
    FILES
        .iter()
        .flat_map(|(_, bytes)| bytes.iter())
        .fold(0xcbf2_9ce4_8422_2325, |h, &b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        })
}

/// Writes the embedded checkpoint (if not there yet) and returns its directory.
pub fn checkpoint_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("gated-vla-sim-policy-{:016x}", fingerprint()));
    for (name, bytes) in FILES {
        let path = dir.join(name);
        if std::fs::metadata(&path).map(|m| m.len() as usize).ok() != Some(bytes.len()) {
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            // Unique per writer, so that threads writing at once never share a file; the
            // rename then makes whichever finishes last the one in place, whole.
            static WRITERS: AtomicU64 = AtomicU64::new(0);
            let writer = WRITERS.fetch_add(1, Ordering::Relaxed);
            let tmp = dir.join(format!(".{name}.{}.{writer}", std::process::id()));
            std::fs::write(&tmp, bytes)
                .with_context(|| format!("cannot write {}", tmp.display()))?;
            std::fs::rename(&tmp, &path)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
    }
    Ok(dir)
}
