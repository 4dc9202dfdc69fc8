//! Bad checkpoints and images: one clear error line naming the file and key, a non-zero exit
//! code, never a panic.

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::Device;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A writable copy of a fixture checkpoint.
fn copy_checkpoint(name: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture(name)).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() {
            std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
        }
    }
    dir
}

fn predict(checkpoint: &Path, extra: &[&str]) -> (bool, String) {
    let frame = fixture("frames/frame_000.png");
    let out = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .arg("predict")
        .arg("--checkpoint")
        .arg(checkpoint)
        .args(["--instruction", "pick up the block"])
        .args(extra)
        .arg(frame)
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).trim().to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (out.status.success(), stderr)
}

fn assert_error(checkpoint: &Path, extra: &[&str], needles: &[&str]) {
    let (ok, stderr) = predict(checkpoint, extra);
    assert!(!ok, "expected a failure");
    assert_eq!(stderr.lines().count(), 1, "one error line: {stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    for needle in needles {
        assert!(stderr.contains(needle), "{needle:?} missing in: {stderr}");
    }
}

fn edit_config(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("config.json");
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut config);
    std::fs::write(path, serde_json::to_string(&config).unwrap()).unwrap();
}

#[test]
fn the_fixture_itself_loads() {
    let dir = copy_checkpoint("tiny-sharded");
    let (ok, stderr) = predict(dir.path(), &[]);
    assert!(ok, "{stderr}");
}

#[test]
fn missing_directory_and_files_are_named() {
    assert_error(
        Path::new("/nonexistent/ckpt"),
        &[],
        &["/nonexistent/ckpt", "does not exist"],
    );
    let dir = copy_checkpoint("tiny-sharded");
    std::fs::remove_file(dir.path().join("config.json")).unwrap();
    assert_error(dir.path(), &[], &["config.json"]);
    let dir = copy_checkpoint("tiny-sharded");
    std::fs::remove_file(dir.path().join("model-00002-of-00002.safetensors")).unwrap();
    assert_error(
        dir.path(),
        &[],
        &["model-00002-of-00002.safetensors", "index"],
    );
    let dir = copy_checkpoint("tiny-sharded");
    std::fs::remove_file(dir.path().join("tokenizer.json")).unwrap();
    assert_error(dir.path(), &[], &["tokenizer.json"]);
}

#[test]
fn config_key_missing_or_of_wrong_type_is_named() {
    let dir = copy_checkpoint("tiny-sharded");
    edit_config(dir.path(), |c| {
        c.as_object_mut().unwrap().remove("timm_model_ids");
    });
    assert_error(dir.path(), &[], &["config.json", "timm_model_ids"]);
    let dir = copy_checkpoint("tiny-sharded");
    edit_config(dir.path(), |c| {
        c["text_config"]["hidden_size"] = "big".into()
    });
    assert_error(dir.path(), &[], &["config.json", "text_config.hidden_size"]);
    let dir = copy_checkpoint("tiny-sharded");
    edit_config(dir.path(), |c| {
        c.as_object_mut().unwrap().remove("vision_configs");
    });
    assert_error(
        dir.path(),
        &[],
        &["config.json", "tiny_vit_dinov2_reg4", "vision_configs"],
    );
}

#[test]
fn unsupported_activation_is_named() {
    let dir = copy_checkpoint("tiny-sharded");
    edit_config(dir.path(), |c| {
        c["vision_configs"][1]["act_layer"] = "relu".into()
    });
    assert_error(dir.path(), &[], &["config.json", "act_layer", "relu"]);
}

#[test]
fn missing_or_misshapen_tensor_is_named() {
    let dir = copy_checkpoint("tiny-gqa");
    let weights = dir.path().join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    let name = "language_model.model.layers.2.mlp.up_proj.weight";
    tensors.remove(name).unwrap();
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    assert_error(dir.path(), &["--unnorm-key", "fixture_dataset"], &[name]);

    let dir = copy_checkpoint("tiny-gqa");
    let weights = dir.path().join("model.safetensors");
    let mut tensors = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    let name = "projector.fc2.weight";
    let wrong = candle_core::Tensor::zeros((3, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
    tensors.insert(name.to_string(), wrong);
    candle_core::safetensors::save(&tensors, &weights).unwrap();
    assert_error(
        dir.path(),
        &["--unnorm-key", "fixture_dataset"],
        &[name, "shape"],
    );
}

#[test]
fn unknown_unnorm_key_lists_the_keys() {
    let dir = copy_checkpoint("tiny-gqa");
    assert_error(
        dir.path(),
        &["--unnorm-key", "libero_spatial"],
        &["libero_spatial", "bridge_orig", "fixture_dataset"],
    );
}

#[test]
fn unreadable_image_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.png");
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\n not really").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_gvla"))
        .args(["predict", "--checkpoint"])
        .arg(fixture("tiny-sharded"))
        .args(["--instruction", "pick"])
        .arg(&bad)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("broken.png") && !stderr.contains("panicked"),
        "{stderr}"
    );
}

#[test]
fn proprio_statistics_of_mismatched_lengths_are_refused_at_load() {
    let dir = copy_checkpoint("tiny-oft");
    edit_config(dir.path(), |c| {
        let stats = &mut c["norm_stats"]["libero_spatial_no_noops"]["proprio"];
        stats["q99"].as_array_mut().unwrap().pop();
    });
    assert_error(
        dir.path(),
        &[],
        &["libero_spatial_no_noops", "proprio", "differ in length"],
    );
}
