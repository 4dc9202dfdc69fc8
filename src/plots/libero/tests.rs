//! The LIBERO plots on an evaluation folder laid out as `libero_bridge.py` writes it.

use std::fs;
use std::path::Path;

use serde_json::json;

use super::{suite_names, write, Evaluation};
use crate::plots::GATE_COLOR;

fn episode(dir: &Path, mode: &str, init: usize, success: bool, margins: &[f64], gated: bool) {
    let key = format!("{mode}/libero_spatial/0/suite/{init}");
    let trace_rel = format!("traces/{}.json", key.replace('/', "_"));
    let steps: Vec<_> = margins
        .iter()
        .enumerate()
        .map(|(i, &m)| {
            json!({
                "step": i, "margin": m, "margin_threshold": 0.5,
                // The paper's gate: step i runs in full when step i-1's margin was under θ_m.
                "gate_fired": gated && i > 0 && margins[i - 1] < 0.5,
                "env_gripper": if i >= 3 { 1.0 } else { -1.0 },
            })
        })
        .collect();
    fs::write(dir.join(&trace_rel), json!(steps).to_string()).unwrap();
    let fired = steps.iter().filter(|s| s["gate_fired"] == true).count();
    let record = json!({
        "key": key, "mode": mode, "task": 0, "init": init, "init_source": "suite",
        "success": success, "gate_fired": fired, "instruction": "pick up the bowl",
        "trace": trace_rel,
    });
    let mut lines = fs::read_to_string(dir.join("episodes.jsonl")).unwrap_or_default();
    lines += &format!("{record}\n");
    fs::write(dir.join("episodes.jsonl"), lines).unwrap();
}

fn evaluation() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    fs::create_dir(dir.path().join("traces")).unwrap();
    let run = |mode: &str, successes: usize, ratio: f64| {
        json!({"mode": mode, "episodes": 2, "successes": successes, "ci95": [0.1, 0.9],
               "ratio_to_full": ratio, "gate_rate": 0.25})
    };
    let table = json!({"suite": "libero_spatial",
                       "runs": [run("full", 2, 1.0), run("gated", 1, 0.8)]});
    fs::write(dir.path().join("table.json"), table.to_string()).unwrap();
    let margins = [0.9, 0.3, 0.8, 0.2, 0.7, 0.9];
    episode(dir.path(), "full", 0, true, &margins, false);
    episode(dir.path(), "full", 1, true, &margins, false);
    episode(dir.path(), "gated", 0, false, &margins, true);
    episode(dir.path(), "gated", 1, true, &margins, true);
    // A line cut short by a kill: the bridge reruns that episode, the plots skip it.
    let mut lines = fs::read_to_string(dir.path().join("episodes.jsonl")).unwrap();
    lines += "{\"key\": \"gated/libero_spat";
    fs::write(dir.path().join("episodes.jsonl"), lines).unwrap();
    dir
}

#[test]
fn the_trace_shows_a_gated_success_against_full_from_its_start_state() {
    let dir = evaluation();
    let eval = Evaluation::load(dir.path()).unwrap();
    assert_eq!(eval.episodes.len(), 4);
    let shown = eval.traced_episode().unwrap();
    assert_eq!((shown.mode.as_str(), shown.init), ("gated", 1));
    assert_eq!(shown.gate_fired, 2);

    let out = dir.path().join("plots");
    let files = write(&[eval], &out).unwrap();
    let names: Vec<_> = files.iter().map(|f| f.file_name().unwrap()).collect();
    assert_eq!(names, ["accuracy_compute.png", "gating_trace.png"]);
    let trace = image::open(out.join("gating_trace.png")).unwrap().to_rgb8();
    let red = trace
        .pixels()
        .filter(|p| p.0 == [GATE_COLOR.0, GATE_COLOR.1, GATE_COLOR.2])
        .count();
    assert!(
        red > 100,
        "{red} pixels of the gate's colour: its events are drawn"
    );
}

#[test]
fn a_folder_without_a_table_says_what_it_expected() {
    let dir = tempfile::tempdir().unwrap();
    let err = format!("{:#}", Evaluation::load(dir.path()).err().unwrap());
    assert!(
        err.contains("table.json") && err.contains("libero_eval.sh"),
        "{err}"
    );
}

#[test]
fn a_table_without_its_episodes_plots_accuracy_alone() {
    let dir = evaluation();
    fs::remove_file(dir.path().join("episodes.jsonl")).unwrap();
    let eval = Evaluation::load(dir.path()).unwrap();
    assert!(eval.episodes.is_empty());
    let files = write(&[eval], &dir.path().join("plots")).unwrap();
    let names: Vec<_> = files.iter().map(|f| f.file_name().unwrap()).collect();
    assert_eq!(names, ["accuracy_compute.png"]);
}

#[test]
fn two_evaluations_of_one_suite_name_it_once() {
    let dir = evaluation();
    let evals = [
        Evaluation::load(dir.path()).unwrap(),
        Evaluation::load(dir.path()).unwrap(),
    ];
    assert_eq!(suite_names(&evals), "libero_spatial");
}
