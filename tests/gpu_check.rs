//! `launch_scripts/gpu_check.sh --dry-run`: the GPU check's every step on the CPU at small
//! shapes, through the portable kernels (the code a GPU runs), so that the script a GPU
//! machine runs once in a while is known to work before it gets there.

use std::path::Path;
use std::process::Command;

#[test]
fn the_gpu_check_dry_run_passes_every_step_and_writes_its_table() {
    let out = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let status = Command::new(root.join("launch_scripts/gpu_check.sh"))
        .arg("--dry-run")
        .arg(env!("CARGO_BIN_EXE_gvla"))
        .env("OUT", out.path())
        .status()
        .unwrap();
    assert!(status.success(), "gpu_check.sh --dry-run: {status}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("gpu_check.json")).unwrap())
            .unwrap();
    let steps = summary["steps"].as_array().unwrap();
    let status_of = |name: &str| {
        steps
            .iter()
            .find(|s| s["step"] == name)
            .and_then(|s| s["status"].as_str())
            .unwrap_or("absent")
            .to_string()
    };
    for step in ["goldens", "openvla", "oft", "quantized", "fleet"] {
        assert_eq!(status_of(step), "ok", "{step}");
    }
    let peer = status_of("pytorch");
    if peer.starts_with("skipped") {
        eprintln!(
            "WARNING: the dry run's PyTorch step SKIPPED ({peer}): no Python with torch here"
        );
    } else {
        assert_eq!(peer, "ok", "pytorch");
        assert!(summary["pytorch"]["step_time_ratio"].as_f64().unwrap() > 0.0);
    }
    let fleet = summary["fleet"].as_array().unwrap();
    assert_eq!(fleet.len(), 3, "1, 2 and 4 robots");
    assert!(
        fleet.iter().all(|r| r["robot0_tokens_equal"] == 1.0),
        "batching changed robot 0's tokens: {fleet:?}"
    );
    let goldens = summary["goldens"].as_array().unwrap();
    assert_eq!(goldens.len(), 2, "f32 and bf16");
    assert!(goldens.iter().all(|g| g["passed"] == true), "{goldens:?}");
    let table = std::fs::read_to_string(out.path().join("gpu_check.md")).unwrap();
    for row in [
        "| tiny | gated |",
        "| oft-tiny | full |",
        "| tiny, LLM q8_0 | full |",
        "| 4 robots |",
    ] {
        assert!(table.contains(row), "no row {row:?} in\n{table}");
    }
}
