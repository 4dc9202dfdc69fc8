//! `gvla replay --overlays` on a bag written by the real `rosbags` library: every run's
//! cache overlays in the output bag (read back by rosbags: one a step, rgb8, the tower's
//! frame scaled up with its strip, stamped as its frame), a contact sheet per run but full
//! with one tile per frame where the gate fired or the tokens differed from full's, and
//! the reproducible files unchanged by it.
//!
//! Needs the Python venv of tests/replay.rs: $REPLAY_VENV (default /work/venvs/replay);
//! `. tests/replay/venv.sh` makes one and sets REPLAY_REQUIRE_VENV=1.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use gated_vla::plots::contact_sheet::{Layout, BACKGROUND};
use gated_vla::plots::overlay::STRIP;
use gated_vla::replay::overlays::MAX_TILES;
use serde_json::Value;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const GVLA: &str = env!("CARGO_BIN_EXE_gvla");
/// The embedded policy's tower input, at --overlay-scale 2.
const SIDE: u32 = 2 * 224;
const RUNS: [&str; 4] = ["full", "vla_cache", "gated_0_8", "gated_1"];
const STEPS: usize = 10;

#[path = "replay/rosbags_venv.rs"]
mod rosbags_venv;
use rosbags_venv::python;

fn ok(cmd: &mut Command) -> Vec<u8> {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

fn replay(bag: &Path, out: &Path, extra: &[&str]) {
    ok(Command::new(GVLA)
        .args(["replay", "--bag"])
        .arg(bag)
        .arg("--out")
        .arg(out)
        .args(["--thresholds", "0.8,1"])
        .args(extra)
        .env("RUST_LOG", "warn"));
}

fn steps(out: &Path) -> Vec<Value> {
    std::fs::read_to_string(out.join("steps.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Per topic, what rosbags reads: an Image's (width, height, encoding, bytes, stamp), a
/// CacheDiagnostics' stamp.
const READ_BACK: &str = r#"
import json, sys
from pathlib import Path
from rosbags.highlevel import AnyReader
got = {}
with AnyReader([Path(sys.argv[1])]) as reader:
    for conn, t, raw in reader.messages():
        msg = reader.deserialize(raw, conn.msgtype)
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        if conn.msgtype == 'sensor_msgs/msg/Image':
            row = [msg.width, msg.height, msg.encoding, len(msg.data), msg.step, stamp]
        else:
            row = [stamp]
        got.setdefault(conn.topic, []).append(row)
print(json.dumps(got))
"#;

/// Frames a run's contact sheet shows: where its gate fired or its tokens differ from
/// full's on the same frame.
fn expected_tiles(all: &[Value], run: &str) -> usize {
    let full: HashMap<u64, &Value> = all
        .iter()
        .filter(|s| s["run"] == "full")
        .map(|s| (s["frame"].as_u64().unwrap(), &s["token_ids"]))
        .collect();
    let n = all
        .iter()
        .filter(|s| s["run"] == run)
        .filter(|s| {
            let differs = full[&s["frame"].as_u64().unwrap()] != &s["token_ids"];
            differs || s["gate_fired"] == true
        })
        .count();
    n.min(MAX_TILES)
}

#[test]
fn overlays_stream_into_the_output_bag_and_each_run_gets_a_contact_sheet() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    ok(Command::new(&py)
        .arg(Path::new(ROOT).join("launch_scripts/make_bag.py"))
        .arg(&bag)
        .args(["--episodes", "2", "--frames", "5", "--topics", "raw"]));
    let (plain, drawn) = (tmp.path().join("plain"), tmp.path().join("drawn"));
    replay(&bag, &plain, &[]);
    replay(&bag, &drawn, &["--overlays", "--overlay-scale", "2"]);

    // Drawing changes no figure: the reproducible files are the same bytes.
    for f in ["report.json", "report.md", "steps.jsonl"] {
        assert_eq!(
            std::fs::read(plain.join(f)).unwrap(),
            std::fs::read(drawn.join(f)).unwrap(),
            "{f}"
        );
    }
    assert!(!plain.join("contact_vla_cache.png").exists());

    // One overlay a step for every run, rgb8, stamped as the step's diagnostics.
    let got: Value = serde_json::from_slice(&ok(Command::new(&py)
        .args(["-c", READ_BACK])
        .arg(drawn.join("bag"))))
    .unwrap();
    let h = SIDE + STRIP;
    for run in RUNS {
        let overlays = got[format!("/replay/{run}/overlay")].as_array().unwrap();
        assert_eq!(overlays.len(), STEPS, "{run}");
        let diag = got[format!("/replay/{run}/cache_diagnostics")]
            .as_array()
            .unwrap();
        for (o, d) in overlays.iter().zip(diag) {
            let bytes = SIDE * h * 3;
            let want = serde_json::json!([SIDE, h, "rgb8", bytes, SIDE * 3]);
            assert_eq!(
                o.as_array().unwrap()[..5],
                want.as_array().unwrap()[..],
                "{run}"
            );
            assert_eq!(o[5], d[0], "{run}: an overlay stamped as its frame");
        }
    }
    assert!(got.get("/replay/full/overlay").is_some());
    let timing: Value =
        serde_json::from_str(&std::fs::read_to_string(drawn.join("timing.json")).unwrap()).unwrap();
    assert_eq!(timing["overlays"]["overlays"], RUNS.len() * STEPS);

    // A contact sheet per run but full, a tile per frame where the gate fired or the
    // tokens differed; the gate at θ_m = 1 fires on every step after an episode's first.
    assert!(!drawn.join("contact_full.png").exists());
    let all = steps(&drawn);
    assert!(expected_tiles(&all, "gated_1") >= STEPS - 2);
    for run in &RUNS[1..] {
        let sheet = image::open(drawn.join(format!("contact_{run}.png")))
            .unwrap()
            .to_rgb8();
        let n = expected_tiles(&all, run);
        let layout = Layout::of(n, (SIDE, h), 3);
        assert_eq!(sheet.height(), layout.size().1, "{run}");
        let tiles = (0..(layout.columns * layout.rows) as usize)
            .filter(|&i| {
                let (x, y) = layout.origin(i);
                *sheet.get_pixel(x, y) != BACKGROUND
            })
            .count();
        assert_eq!(tiles, n, "{run}");
    }
}

/// assets/foxglove_layout.json: every panel of its layout tree configured, the overlay on
/// the image panel, and every plotted field one that CacheDiagnostics has.
#[test]
fn the_foxglove_layout_plots_fields_cache_diagnostics_has() {
    let layout: Value =
        serde_json::from_str(include_str!("../assets/foxglove_layout.json")).unwrap();
    let panels = layout["configById"].as_object().unwrap();
    fn leaves(node: &Value, out: &mut Vec<String>) {
        match node.as_str() {
            Some(id) => out.push(id.to_string()),
            None => {
                leaves(&node["first"], out);
                leaves(&node["second"], out);
            }
        }
    }
    let mut shown = Vec::new();
    leaves(&layout["layout"], &mut shown);
    shown.sort();
    let mut configured: Vec<String> = panels.keys().cloned().collect();
    configured.sort();
    assert_eq!(shown, configured);
    assert_eq!(
        panels["Image!cache_overlay"]["imageMode"]["imageTopic"],
        "/gated_vla_node/cache_overlay"
    );
    let msg = include_str!("../msg/CacheDiagnostics.msg");
    let prefix = format!("{}.", gated_vla::ros::CACHE_DIAGNOSTICS_TOPIC);
    let mut plotted = 0;
    for path in panels
        .values()
        .filter_map(|p| p["paths"].as_array())
        .flatten()
    {
        let field = path["value"]
            .as_str()
            .unwrap()
            .strip_prefix(&prefix)
            .unwrap();
        assert!(
            msg.lines()
                .any(|l| l.split_whitespace().nth(1) == Some(field)),
            "CacheDiagnostics has no {field}"
        );
        plotted += 1;
    }
    assert!(plotted >= 5);
}

/// The overlay renderer's cost on a mid-size step (224 px, 14-pixel patches: 256, the
/// paper's 120 reused of them at every age and 120 task-relevant, at scale 2), per overlay:
/// `cargo test --test replay_overlays overlay_cost -- --ignored --nocapture`.
#[test]
#[ignore = "a timing, printed"]
fn overlay_cost_on_a_mid_size_step() {
    use gated_vla::plots::overlay::{render, OverlayStep};
    use gated_vla::policy::{CacheMode, CacheState, StepReport};
    let frame = image::RgbImage::from_fn(224, 224, |x, y| image::Rgb([x as u8, y as u8, 90]));
    let report = StepReport {
        step: 7,
        mode: CacheMode::Gated,
        margin: 0.8,
        margin_threshold: 0.65,
        cache_state: CacheState::Reused,
        reused_patch_ids: (0..120).collect(),
        reused_patch_ages: (0..120).map(|i| 1 + i % 9).collect(),
        task_relevant_patch_ids: (136..256).collect(),
        ..StepReport::default()
    };
    let frames = [frame];
    let step = OverlayStep {
        frames: &frames,
        patch_size: 14,
        report: &report,
        gating_margin: Some(0.9),
    };
    render(&step, 2).unwrap();
    let n = 200;
    let t = std::time::Instant::now();
    for _ in 0..n {
        std::hint::black_box(render(&step, 2).unwrap());
    }
    let ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
    println!("overlay renderer: {ms:.3} ms per overlay (448x518, 120 reused, 120 task-relevant)");
}
