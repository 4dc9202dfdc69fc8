//! `gvla calibrate` on a bag: the θ_m each target names, the stale-cache grid beside it, and
//! the params file the node loads.

use std::path::Path;
use std::process::{Command, Output};

use gated_vla::node::params::Settings;
use gated_vla::node::ros::args::{read_params_file, Assignment};
use serde_json::Value;

use super::cli::{json, make_bag, run, GVLA};
use super::rosbags_venv::python;

/// `gvla calibrate` of `bag` into `out`.
fn calibrate(bag: &Path, out: &Path, args: &[&str]) -> Output {
    run(Command::new(GVLA)
        .args(["calibrate", "--bag"])
        .arg(bag)
        .arg("--out")
        .arg(out)
        .args(args)
        .env("RUST_LOG", "warn"))
}

/// A calibration of `bag` over the θ_m of `grid` that must succeed: its calibration.json.
fn calibration(bag: &Path, grid: &str, out: &Path, args: &[&str]) -> Value {
    let r = calibrate(bag, out, &[&["--thresholds", grid][..], args].concat());
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    json(&out.join("calibration.json"))
}

/// The node's settings from the params file calibration wrote into `out`, every value
/// applied, and the values it held.
fn calibrated_settings(out: &Path) -> (Settings, Vec<Assignment>) {
    let assignments = read_params_file(&out.join("calibrated.yaml"), "/gated_vla_node").unwrap();
    let mut settings = Settings::default();
    for a in &assignments {
        settings.apply(&a.name, &a.value).unwrap();
    }
    (settings, assignments)
}

/// The stale-cache knobs of calibration's `selection` reached the node's settings.
fn assert_stale_knobs_carried(settings: &Settings, selection: &serde_json::Value) {
    assert_eq!(
        settings.cache.static_reference.as_str(),
        selection["static_reference"].as_str().unwrap()
    );
    assert_eq!(
        settings.cache.max_reuse_age as u64,
        selection["max_reuse_age"].as_u64().unwrap()
    );
    assert_eq!(
        settings.cache.scene_gate.as_str(),
        selection["scene_gate"].as_str().unwrap()
    );
}

#[test]
fn calibration_picks_the_theta_its_target_names_and_writes_a_params_file() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    make_bag(
        &py,
        &bag,
        &["--episodes", "3", "--frames", "6", "--topics", "raw"],
    );
    let grid = "0,0.2,0.4,0.6,0.8,1";
    let out = tmp.path().join("agreement");
    let c = calibration(&bag, grid, &out, &["--target-agreement", "1"]);
    let curve = c["curve"].as_array().unwrap();
    assert_eq!(curve.len(), 6);
    // θ_m = 1 fires the gate on every step after an episode's first: full inference.
    assert_eq!(curve[5]["token_agreement"], 1.0);
    assert_eq!(curve[0]["gate_rate"], 0.0);
    let chosen = c["margin_threshold"].as_f64().unwrap();
    for p in curve {
        let (t, agreement) = (
            p["margin_threshold"].as_f64().unwrap(),
            p["token_agreement"].as_f64().unwrap(),
        );
        if t < chosen - 1e-6 {
            assert!(
                agreement < 1.0,
                "θ_m {t} below the chosen {chosen} already agrees"
            );
        }
        if (t - chosen).abs() < 1e-6 {
            assert_eq!(agreement, 1.0);
        }
    }
    let histogram: u64 = c["full_margins"]["histogram"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_u64().unwrap())
        .sum();
    assert_eq!((histogram, c["steps"].as_u64().unwrap()), (18, 18));
    // The node reads the params file, every value applies, and it carries the patch
    // selection the θ_m was chosen under, not only θ_m.
    let (settings, assignments) = calibrated_settings(&out);
    assert_eq!(settings.cache.margin_threshold, chosen as f32);
    let selection = &c["selection"];
    assert_eq!(
        settings.cache.reuse_layers.as_deref().map(|l| l.to_vec()),
        Some(
            selection["reuse_layers"]
                .as_array()
                .unwrap()
                .iter()
                .map(|l| l.as_u64().unwrap() as usize)
                .collect()
        )
    );
    assert_eq!(
        settings.cache.similarity_threshold,
        selection["similarity_threshold"].as_f64().unwrap() as f32
    );
    // ...and the frames' preparation the margins were measured on.
    assert_eq!(
        settings.preprocessing.pipeline.as_str(),
        selection["image_pipeline"].as_str().unwrap()
    );
    assert_eq!(
        settings.preprocessing.center_crop,
        selection["center_crop"].as_bool().unwrap()
    );
    assert_stale_knobs_carried(&settings, selection);
    assert_eq!(assignments.len(), 14, "{assignments:?}");
    assert!(out.join("calibration.png").is_file() && out.join("calibration.md").is_file());

    // A gate-rate budget of 0 takes the highest θ_m whose gate never fires.
    let out = tmp.path().join("rate");
    let c = calibration(&bag, grid, &out, &["--max-gate-rate", "0"]);
    let chosen = c["margin_threshold"].as_f64().unwrap();
    for p in c["curve"].as_array().unwrap() {
        let (t, rate) = (
            p["margin_threshold"].as_f64().unwrap(),
            p["gate_rate"].as_f64().unwrap(),
        );
        if (t - chosen).abs() < 1e-6 {
            assert_eq!(rate, 0.0);
        } else if t > chosen {
            assert!(rate > 0.0, "θ_m {t} above the chosen {chosen} never fires");
        }
    }

    // The stale-cache knobs beside θ_m: every variant replayed, the cheapest one that meets
    // the target chosen, and its settings in the params file.
    let out = tmp.path().join("grid");
    let c = calibration(
        &bag,
        grid,
        &out,
        &[
            "--target-agreement",
            "0.9",
            "--static-references",
            "previous,anchor",
            "--max-reuse-ages",
            "0,2",
        ],
    );
    let variants = c["variants"].as_array().unwrap();
    assert_eq!(variants.len(), 4);
    let chosen_point = |v: &serde_json::Value| {
        let t = v["margin_threshold"].as_f64()?;
        v["curve"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| (p["margin_threshold"].as_f64().unwrap() - t).abs() < 1e-6)
            .cloned()
    };
    let tflops = |p: &serde_json::Value| p["tflops_ratio"].as_f64().unwrap();
    let cheapest = variants
        .iter()
        .filter_map(chosen_point)
        .map(|p| tflops(&p))
        .min_by(f64::total_cmp)
        .expect("a variant meets 0.9");
    let chosen = chosen_point(&c).expect("a θ_m is chosen");
    assert_eq!(tflops(&chosen), cheapest);
    let selection = &c["selection"];
    assert!(variants.iter().any(|v| {
        v["variant"]["static_reference"] == selection["static_reference"]
            && v["variant"]["max_reuse_age"] == selection["max_reuse_age"]
            && v["margin_threshold"] == c["margin_threshold"]
    }));
    let (settings, _) = calibrated_settings(&out);
    assert_stale_knobs_carried(&settings, selection);
    for dir in ["previous", "previous_age2", "anchor", "anchor_age2"] {
        assert!(
            out.join("replay").join(dir).join("report.json").is_file(),
            "{dir}"
        );
    }

    // Two targets at once is refused.
    let r = calibrate(
        &bag,
        &tmp.path().join("two"),
        &["--max-gate-rate", "0", "--target-agreement", "1"],
    );
    assert!(!r.status.success());
}
