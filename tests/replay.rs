//! `gvla replay` on bags written by the real `rosbags` library (launch_scripts/make_bag.py):
//! figures against `gvla predict` on the same frames, the gate at θ_m = 1, determinism,
//! the output bag read back by `rosbags`, and each kind of bad bag.
//!
//! Needs a Python venv with rosbags, numpy and pillow: $REPLAY_VENV (default
//! /work/venvs/replay); tests/replay/run.sh makes one and sets REPLAY_REQUIRE_VENV=1, which
//! turns a missing venv from a loud skip into a failure.
//! The calibration on such bags is in tests/replay/calibration.rs.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

#[path = "replay/calibration.rs"]
mod calibration;
#[path = "replay/cli.rs"]
mod cli;
#[path = "replay/rosbags_venv.rs"]
mod rosbags_venv;
use cli::{json, make_bag, ok, predict, replay, run_summary, steps, tokens, ROOT};
use rosbags_venv::python;

#[test]
fn raw_bag_matches_predict_gate_at_one_is_full_and_reports_are_deterministic() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (bag, frames) = (tmp.path().join("bag"), tmp.path().join("frames"));
    make_bag(
        &py,
        &bag,
        &[
            "--episodes",
            "3",
            "--frames",
            "6",
            "--frames-dir",
            frames.to_str().unwrap(),
        ],
    );
    let manifest = json(&frames.join("manifest.json"));
    let episodes = manifest["episodes"].as_array().unwrap();

    // Two image topics: replay must be told which.
    let out = tmp.path().join("ambiguous");
    let r = replay(&bag, &out, &[]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        err.contains("several image topics") && err.contains("--image-topic"),
        "{err}"
    );

    let args = [
        "--image-topic",
        "/camera/image_raw",
        "--thresholds",
        "0.5,1",
    ];
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let r = replay(&bag, &a, &args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let report = json(&a.join("report.json"));
    assert_eq!(report["status"], "complete");
    assert_eq!(report["frames_in_bag"], 18);
    assert_eq!(report["frames_replayed"], 18);
    let names: Vec<&str> = report["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["full", "vla_cache", "gated_0_5", "gated_1"]);
    for (i, ep) in episodes.iter().enumerate() {
        assert_eq!(report["episodes"][i]["instruction"], ep["instruction"]);
        assert_eq!(report["episodes"][i]["steps"], 6);
    }

    // Full and gated runs give exactly what gvla predict gives on the same frames.
    let (mut agree, mut total) = (0, 0);
    for (i, ep) in episodes.iter().enumerate() {
        let instruction = ep["instruction"].as_str().unwrap();
        let files = ep["raw"].as_array().unwrap();
        let of = |run: &str| -> Vec<Value> {
            tokens(
                &steps(&a, run)
                    .into_iter()
                    .filter(|s| s["episode"] == i)
                    .collect::<Vec<_>>(),
            )
        };
        let full = predict(&frames, files, instruction, &[]);
        assert_eq!(of("full"), full, "episode {i}: full");
        let gated = predict(
            &frames,
            files,
            instruction,
            &["--mode", "gated", "--margin-threshold", "0.5"],
        );
        assert_eq!(of("gated_0_5"), gated, "episode {i}: gated 0.5");
        let cached = predict(&frames, files, instruction, &["--mode", "vla_cache"]);
        assert_eq!(of("vla_cache"), cached, "episode {i}: vla_cache");
        agree += full.iter().zip(&gated).filter(|(f, g)| f == g).count();
        total += full.len();
    }
    let g05 = run_summary(&report, "gated_0_5");
    assert_eq!(g05["steps_agreeing"], agree);
    assert_eq!(
        g05["token_agreement"].as_f64().unwrap(),
        agree as f64 / total as f64
    );

    // θ_m = 1: the margin stays below it, the gate fires on every step after the first of
    // an episode, and the run is full inference.
    let g = run_summary(&report, "gated_1");
    assert_eq!(g["token_agreement"], 1.0);
    assert_eq!(g["gate_events"], 15);
    assert_eq!(g["tflops"]["ratio_to_full"], 1.0);
    assert_eq!(g["action_mad"], serde_json::json!(vec![0.0; 7]));
    let full = run_summary(&report, "full");
    assert_eq!(
        (full["token_agreement"].as_f64(), full["gate_rate"].as_f64()),
        (Some(1.0), Some(0.0))
    );
    let vla = run_summary(&report, "vla_cache");
    assert!(vla["reuse_rate"].as_f64().unwrap() > 0.5, "{vla}");
    let ages = vla["reused_age_histogram"].as_array().unwrap();
    let reused: u64 = ages.iter().map(|n| n.as_u64().unwrap()).sum();
    let vla_steps = vla["steps"].as_f64().unwrap();
    let mean = vla["mean_reused_patches"].as_f64().unwrap();
    assert_eq!(reused as f64, (mean * vla_steps).round(), "{vla}");
    assert_eq!(full["reused_age_histogram"], serde_json::json!([]));
    assert!(
        vla["tflops"]["ratio_to_full"].as_f64().unwrap() < 1.0,
        "{vla}"
    );

    // The same bag again: byte-identical reports.
    let r = replay(&bag, &b, &args);
    assert!(r.status.success());
    for f in ["report.json", "report.md", "steps.jsonl"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
    let md = std::fs::read_to_string(a.join("report.md")).unwrap();
    assert!(md.contains("| gated_1 | 1 | 18 | 3 |"), "{md}");
    let timing = json(&a.join("timing.json"));
    assert!(timing["frames_per_s"].as_f64().unwrap() > 0.0);

    for stem in ["gating_trace", "threshold_sensitivity", "accuracy_compute"] {
        let png = image::open(a.join(format!("{stem}.png")))
            .unwrap()
            .to_rgb8();
        assert!(png.width() >= 1000, "{stem}");
        // Not a blank picture: lines and labels in several colors.
        let distinct: std::collections::BTreeSet<[u8; 3]> = png.pixels().map(|p| p.0).collect();
        assert!(
            distinct.len() > 20,
            "{stem}.png has {} colors",
            distinct.len()
        );
        let svg = std::fs::read_to_string(a.join(format!("{stem}.svg"))).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("<text"),
            "{stem}.svg"
        );
    }

    // The output bag, read back by rosbags: every run's actions and diagnostics.
    let check = r#"
import json, sys
from rosbags.highlevel import AnyReader
from pathlib import Path
got = {}
with AnyReader([Path(sys.argv[1])]) as reader:
    for conn, t, raw in reader.messages():
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.msgtype.endswith('Action'):
            got.setdefault(conn.topic, []).append([int(x) for x in msg.token_ids])
        else:
            got.setdefault(conn.topic, []).append([msg.mode, msg.gate_fired, msg.cache_state, float(msg.margin_threshold)])
print(json.dumps(got))
"#;
    let out = ok(Command::new(&py).args(["-c", check]).arg(a.join("bag")));
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    for name in names {
        assert_eq!(
            got[format!("/replay/{name}/action")],
            Value::Array(tokens(&steps(&a, name))),
            "{name}"
        );
        let diag = got[format!("/replay/{name}/cache_diagnostics")]
            .as_array()
            .unwrap();
        assert_eq!(diag.len(), 18, "{name}");
    }
    let diag = &got["/replay/gated_1/cache_diagnostics"];
    assert_eq!(
        diag[0],
        serde_json::json!(["gated", false, "cold", 1.0f32 as f64])
    );
    assert_eq!(
        diag[1],
        serde_json::json!(["gated", true, "invalidated", 1.0f32 as f64])
    );
}

#[test]
fn compressed_topic_matches_predict_on_the_same_jpeg_frames() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (bag, frames, out) = (
        tmp.path().join("bag"),
        tmp.path().join("frames"),
        tmp.path().join("out"),
    );
    make_bag(
        &py,
        &bag,
        &[
            "--episodes",
            "2",
            "--frames",
            "4",
            "--topics",
            "compressed",
            "--frames-dir",
            frames.to_str().unwrap(),
        ],
    );
    let mcap = bag.join("bag.mcap");
    assert!(mcap.exists());
    // The bare .mcap file works as well as the directory; one image topic needs no flag.
    let r = replay(&mcap, &out, &["--modes", "full"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let report = json(&out.join("report.json"));
    assert_eq!(report["image_type"], "sensor_msgs/msg/CompressedImage");
    assert_eq!(report["runs"].as_array().unwrap().len(), 1);
    let manifest = json(&frames.join("manifest.json"));
    for (i, ep) in manifest["episodes"].as_array().unwrap().iter().enumerate() {
        let files = ep["compressed"].as_array().unwrap();
        let expected = predict(&frames, files, ep["instruction"].as_str().unwrap(), &[]);
        let got: Vec<Value> = steps(&out, "full")
            .into_iter()
            .filter(|s| s["episode"] == i)
            .collect();
        assert_eq!(tokens(&got), expected, "episode {i}");
    }
}

#[test]
fn sqlite3_bag_gives_the_same_replay_as_mcap() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let args = ["--episodes", "2", "--frames", "3", "--topics", "raw"];
    let (mcap, sqlite) = (tmp.path().join("mcap"), tmp.path().join("sqlite"));
    make_bag(&py, &mcap, &args);
    make_bag(
        &py,
        &sqlite,
        &[&args[..], &["--storage", "sqlite3"]].concat(),
    );
    let db3 = sqlite.join("sqlite.db3");
    assert!(db3.exists());
    let flags = ["--thresholds", "0.5"];
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    for (bag, out) in [(&mcap, &a), (&sqlite, &b), (&db3, &c)] {
        let r = replay(bag, out, &flags);
        assert!(
            r.status.success(),
            "{}: {}",
            bag.display(),
            String::from_utf8_lossy(&r.stderr)
        );
    }
    let steps_a = std::fs::read(a.join("steps.jsonl")).unwrap();
    assert!(!steps_a.is_empty());
    assert_eq!(steps_a, std::fs::read(b.join("steps.jsonl")).unwrap());
    assert_eq!(steps_a, std::fs::read(c.join("steps.jsonl")).unwrap());
    let (ra, rb) = (json(&a.join("report.json")), json(&b.join("report.json")));
    assert_eq!(ra["runs"], rb["runs"]);
    assert_eq!(ra["episodes"], rb["episodes"]);
    assert_eq!(rb["frames_replayed"], 6);
}

/// A frame already older than stale_image_timeout when it came gets no step, as in the
/// node: the engine's episode goes on from the frame before.
#[test]
fn frames_stale_on_arrival_are_left_out_as_the_node_leaves_them() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("late");
    let args = ["--episodes", "2", "--frames", "4", "--topics", "raw"];
    make_bag(&py, &bag, &[&args[..], &["--late-every", "2"]].concat());
    let (strict, lenient) = (tmp.path().join("strict"), tmp.path().join("lenient"));
    for (out, timeout) in [(&strict, "0.5"), (&lenient, "0")] {
        let r = replay(
            &bag,
            out,
            &["--thresholds", "0.5", "--stale-image-timeout", timeout],
        );
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    }
    let report = json(&strict.join("report.json"));
    assert_eq!(report["frames_stale"], 4);
    assert_eq!(run_summary(&report, "full")["steps"], 4);
    assert_eq!(run_summary(&report, "full")["refused"], 0);
    let md = std::fs::read_to_string(strict.join("report.md")).unwrap();
    assert!(md.contains("past stale_image_timeout on arrival"), "{md}");
    let report = json(&lenient.join("report.json"));
    assert!(report.get("frames_stale").is_none());
    assert_eq!(run_summary(&report, "full")["steps"], 8);
}

/// Each bad bag: its own error, and a report of what came before the fault.
#[test]
fn bad_bags_give_their_error_and_keep_the_partial_report() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    // (fault, error text, kind, status, frames replayed: None = some but not all)
    let cases: [(&str, &str, &str, &str, Option<u64>); 4] = [
        (
            "truncated",
            "damaged or truncated MCAP",
            "corrupt_or_truncated",
            "partial",
            None,
        ),
        (
            "no-image",
            "no image topic in the bag",
            "no_image_topic",
            "failed",
            Some(0),
        ),
        (
            "wrong-type",
            "message 5 on /camera/image_raw has type \"std_msgs/msg/String\", expected sensor_msgs/msg/Image",
            "wrong_message_type",
            "partial",
            Some(5),
        ),
        (
            "unknown-compression",
            "image 5 on /camera/image_raw/compressed: unsupported compressed format \"webp\"",
            "unknown_compression",
            "partial",
            Some(5),
        ),
    ];
    for (fault, text, kind, status, replayed) in cases {
        let bag = tmp.path().join(fault);
        let out = tmp.path().join(format!("{fault}-out"));
        make_bag(
            &py,
            &bag,
            &[
                "--fault",
                fault,
                "--episodes",
                "3",
                "--frames",
                "8",
                "--fault-after",
                "5",
            ],
        );
        let r = replay(&bag, &out, &["--thresholds", "0.5"]);
        assert!(!r.status.success(), "{fault}: replay succeeded");
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(err.contains(text), "{fault}: {err}");
        assert!(
            err.contains(&format!("the {status} report is in")) || status == "failed",
            "{fault}: {err}"
        );
        let report = json(&out.join("report.json"));
        assert_eq!(report["status"], status, "{fault}");
        assert_eq!(report["fault"]["kind"], kind, "{fault}");
        let n = report["frames_replayed"].as_u64().unwrap();
        match replayed {
            Some(k) => assert_eq!(n, k, "{fault}"),
            None => assert!(n > 0 && n < 24, "{fault}: {n} frames"),
        }
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(
            md.contains(&format!("**Status: {}.**", status.to_uppercase())),
            "{fault}: {md}"
        );
        if n > 0 {
            // Every run covers the same frames before the fault.
            for run in report["runs"].as_array().unwrap() {
                assert_eq!(run["steps"].as_u64(), Some(n), "{fault}: {}", run["name"]);
            }
            assert_eq!(steps(&out, "gated_0_5").len() as u64, n, "{fault}");
            assert!(out.join("gating_trace.png").exists(), "{fault}");
            assert!(out.join("bag/metadata.yaml").exists(), "{fault}");
        }
    }
}

#[test]
fn two_camera_bag_with_proprio_matches_predict_for_openvla_oft() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (bag, frames, out) = (
        tmp.path().join("bag"),
        tmp.path().join("frames"),
        tmp.path().join("out"),
    );
    let frames_arg = frames.to_str().unwrap();
    let args = [
        "--oft",
        "--episodes",
        "2",
        "--frames",
        "4",
        "--topics",
        "raw",
    ];
    make_bag(
        &py,
        &bag,
        &[&args[..], &["--frames-dir", frames_arg]].concat(),
    );
    let oft = Path::new(ROOT).join("tests/fixtures/tiny-oft");
    let oft = oft.to_str().unwrap();
    let checkpoint = ["--checkpoint", oft];
    let r = replay(
        &bag,
        &out,
        &[&checkpoint[..], &["--thresholds", "0.5"]].concat(),
    );
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let report = json(&out.join("report.json"));
    // The wrist camera is not taken for the main one, though the bag has two image topics.
    assert_eq!(report["image_topic"], "/camera/image_raw");
    assert_eq!(report["wrist_topic"], "/camera/wrist/image_raw");
    assert_eq!(report["proprio_topic"], "/vla/proprio");
    assert_eq!(
        (
            report["frames_replayed"].as_u64(),
            report["frames_incomplete"].as_u64()
        ),
        (Some(8), Some(0))
    );
    assert!(
        run_summary(&report, "vla_cache")["mean_reused_patches"]
            .as_f64()
            .unwrap()
            > 0.0
    );

    let manifest = json(&frames.join("manifest.json"));
    for (i, ep) in manifest["episodes"].as_array().unwrap().iter().enumerate() {
        let mut extra = checkpoint.map(String::from).to_vec();
        for (wrist, proprio) in ep["wrist"]
            .as_array()
            .unwrap()
            .iter()
            .zip(ep["proprio"].as_array().unwrap())
        {
            extra.push("--wrist".into());
            extra.push(frames.join(wrist.as_str().unwrap()).display().to_string());
            let values: Vec<String> = proprio
                .as_array()
                .unwrap()
                .iter()
                .map(Value::to_string)
                .collect();
            extra.push(format!("--proprio={}", values.join(",")));
        }
        let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
        let files = ep["raw"].as_array().unwrap();
        let expected = predict(&frames, files, ep["instruction"].as_str().unwrap(), &extra);
        let got: Vec<Value> = steps(&out, "full")
            .into_iter()
            .filter(|s| s["episode"] == i)
            .collect();
        assert_eq!(tokens(&got), expected, "episode {i}");
        assert_eq!(
            got[0]["token_ids"].as_array().unwrap().len(),
            8 * 7,
            "the whole chunk's tokens"
        );
    }

    // A camera-only bag cannot feed this checkpoint: a clear error naming the missing topic.
    let plain = tmp.path().join("plain");
    make_bag(
        &py,
        &plain,
        &["--episodes", "1", "--frames", "2", "--topics", "raw"],
    );
    let r = replay(&plain, &tmp.path().join("plain-out"), &checkpoint);
    assert!(!r.status.success());
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(
        stderr.contains("takes a wrist image: topic /camera/wrist/image_raw is not in the bag"),
        "{stderr}"
    );
}
#[test]
fn replay_runs_the_verify_and_quantile_gates_beside_the_papers() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    make_bag(
        &py,
        &bag,
        &["--episodes", "2", "--frames", "8", "--topics", "raw"],
    );
    let out = tmp.path().join("out");
    let args = [
        "--thresholds",
        "0.5",
        "--verify-thresholds",
        "0.5",
        "--target-gate-rates",
        "0.5",
    ];
    let r = replay(&bag, &out, &args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let report = json(&out.join("report.json"));
    let names: Vec<&str> = report["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "full",
            "vla_cache",
            "gated_0_5",
            "verify_0_5",
            "quantile_0_5"
        ]
    );
    for s in steps(&out, "verify_0_5") {
        if s["margin"].as_f64().unwrap() < 0.5 {
            assert_ne!(s["cache_state"], "reused", "{s}");
        }
    }
    let quantile = run_summary(&report, "quantile_0_5");
    assert_eq!(quantile["gate"]["gate"], "quantile");
    assert_eq!(quantile["gate"]["target_gate_rate"], 0.5);
}
