//! A checkpoint's weight files: the VLA's in `model.safetensors`, OFT's proprio projector in
//! its own file (as OFT publishes it), read back for resuming and fine-tuning.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use super::net;

/// The files of a trained checkpoint that fine-tuning starts from: its weights, and the
/// config and tokenizer whose vocabulary the new dataset must fit.
pub(super) fn copy_trained(from: &Path, out: &Path) -> Result<()> {
    if out.join("train_state.json").is_file() {
        bail!(
            "{} already holds a training run: fine-tune into a new directory, or --resume it",
            out.display()
        );
    }
    for file in ["config.json", "tokenizer.json", "model.safetensors"] {
        std::fs::copy(from.join(file), out.join(file))
            .with_context(|| format!("cannot copy {} from {}", file, from.display()))?;
    }
    if from.join(net::PROPRIO_FILE).is_file() {
        std::fs::copy(from.join(net::PROPRIO_FILE), out.join(net::PROPRIO_FILE))?;
    }
    Ok(())
}

/// Sets the var map's variables from `dir`'s `model.safetensors` (and OFT's proprio
/// projector file); returns the proprio variables it had no value for (a checkpoint trained
/// without proprio). A missing VLA tensor is an error.
pub(super) fn load_weights(varmap: &VarMap, dir: &Path) -> Result<Vec<String>> {
    let read = |file: &str| -> Result<HashMap<String, Tensor>> {
        let path = dir.join(file);
        if !path.is_file() {
            return Ok(HashMap::new());
        }
        candle_core::safetensors::load(&path, &Device::Cpu)
            .with_context(|| format!("cannot read {}", path.display()))
    };
    let model = read("model.safetensors")?;
    let proprio = read(net::PROPRIO_FILE)?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    let mut fresh = Vec::new();
    for (name, var) in data.iter() {
        let value =
            match name.strip_prefix(net::PROPRIO_PREFIX) {
                Some(short) => proprio.get(short),
                None => Some(model.get(name).with_context(|| {
                    format!("{}/model.safetensors has no {name}", dir.display())
                })?),
            };
        match value {
            Some(v) => var.set(v).with_context(|| format!("{name}: shape"))?,
            None => fresh.push(name.clone()),
        }
    }
    fresh.sort();
    Ok(fresh)
}

/// The VLA's variables to `model.safetensors`, OFT's proprio projector's (without the
/// prefix) to its own file, as OFT's checkpoints have them.
pub(super) fn save_weights(varmap: &VarMap, dir: &Path) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("var map lock poisoned"))?;
    let (mut model, mut proprio) = (HashMap::new(), HashMap::new());
    for (name, var) in data.iter() {
        match name.strip_prefix(net::PROPRIO_PREFIX) {
            Some(short) => proprio.insert(short.to_string(), var.as_tensor().clone()),
            None => model.insert(name.clone(), var.as_tensor().clone()),
        };
    }
    candle_core::safetensors::save(&model, dir.join("model.safetensors"))?;
    if !proprio.is_empty() {
        candle_core::safetensors::save(&proprio, dir.join(net::PROPRIO_FILE))?;
    }
    Ok(())
}
