//! A replay killed midway keeps every step it computed, and `gvla replay --resume OUT`
//! ends it with the report.json, report.md and steps.jsonl of a replay never stopped: the
//! `gvla` binary over a bag written by the real `rosbags` library, killed with SIGKILL at
//! a step drawn from a seeded generator (its last line then cut short, as a kill mid-write
//! leaves it) and stopped with SIGINT.
//!
//! Needs the Python venv of tests/replay.rs: $REPLAY_VENV (default /work/venvs/replay);
//! tests/replay/run.sh makes one and sets REPLAY_REQUIRE_VENV=1.

use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const GVLA: &str = env!("CARGO_BIN_EXE_gvla");
/// Three episodes of 20 frames, four runs: 240 steps (10-40 ms each here), each of whose
/// lines is kept.
const BAG: [&str; 6] = ["--episodes", "3", "--frames", "20", "--topics", "raw"];
const FLAGS: [&str; 2] = ["--thresholds", "0.5,0.8"];
const STEPS: usize = 240;
const SAME: [&str; 3] = ["report.json", "report.md", "steps.jsonl"];

#[path = "replay/rosbags_venv.rs"]
mod rosbags_venv;
use rosbags_venv::python;

fn ok(out: Output, what: &str) -> Output {
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn make_bag(py: &Path, out: &Path, args: &[&str]) {
    let made = Command::new(py)
        .arg(Path::new(ROOT).join("launch_scripts/make_bag.py"))
        .arg(out)
        .args(args)
        .output()
        .unwrap();
    ok(made, "make_bag.py");
}

fn gvla() -> Command {
    let mut cmd = Command::new(GVLA);
    cmd.env("RUST_LOG", "warn");
    cmd
}

fn replay(bag: &Path, out: &Path) -> Command {
    let mut cmd = gvla();
    cmd.args(["replay", "--bag"])
        .arg(bag)
        .arg("--out")
        .arg(out)
        .args(FLAGS);
    cmd
}

fn resume(out: &Path) -> Output {
    gvla()
        .env("RUST_LOG", "info")
        .args(["replay", "--resume"])
        .arg(out)
        .output()
        .unwrap()
}

fn json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

fn lines(out: &Path) -> usize {
    std::fs::read_to_string(out.join("steps.jsonl")).map_or(0, |t| t.matches('\n').count())
}

/// splitmix64: a seeded step to stop at, the same on every machine.
fn drawn(seed: u64, range: std::ops::Range<usize>) -> usize {
    let mut z = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    range.start + ((z ^ (z >> 31)) % (range.end - range.start) as u64) as usize
}

/// Started, and left to run until steps.jsonl holds `at` lines.
fn started_until(bag: &Path, out: &Path, at: usize) -> Child {
    let mut child = replay(bag, out).stderr(Stdio::null()).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(300);
    while lines(out) < at {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the replay ended before step {at}"
        );
        assert!(Instant::now() < deadline, "no step {at} in 300 s");
        std::thread::sleep(Duration::from_millis(2));
    }
    child
}

/// The uninterrupted replay every stopped one must end as.
fn reference(bag: &Path, out: &Path) -> Duration {
    let t = Instant::now();
    ok(
        replay(bag, out).output().unwrap(),
        "the uninterrupted replay",
    );
    let took = t.elapsed();
    assert_eq!(lines(out), STEPS);
    assert_eq!(json(&out.join("report.json"))["status"], "complete");
    took
}

fn assert_same(a: &Path, b: &Path) {
    for f in SAME {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{f} differs from the uninterrupted replay's"
        );
    }
}

/// A kill mid-write leaves the last line cut short: so does this.
fn cut_last_line(out: &Path) {
    let path = out.join("steps.jsonl");
    let len = std::fs::metadata(&path).unwrap().len();
    let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    file.set_len(len - 40).unwrap();
}

#[test]
fn killed_replay_resumes_to_the_files_of_one_never_stopped() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    make_bag(&py, &bag, &BAG);
    let (whole, cut) = (tmp.path().join("whole"), tmp.path().join("cut"));
    let whole_took = reference(&bag, &whole);

    // Past the first run's end, so one run is read back and one is cut.
    let at = drawn(38, 70..170);
    let t = Instant::now();
    let mut child = started_until(&bag, &cut, at);
    child.kill().unwrap();
    child.wait().unwrap();
    let killed_after = t.elapsed();
    let kept = lines(&cut);
    assert!(kept >= at, "{kept} lines kept, {at} seen");
    let report = json(&cut.join("report.json"));
    assert_eq!(report["status"], "partial", "{report}");
    assert_eq!(report["fault"]["kind"], "interrupted", "{report}");
    let before = std::fs::read_to_string(cut.join("steps.jsonl")).unwrap();
    let whole_steps = std::fs::read_to_string(whole.join("steps.jsonl")).unwrap();
    assert!(
        whole_steps.starts_with(&before),
        "the lines kept are the uninterrupted replay's"
    );
    cut_last_line(&cut);

    let t = Instant::now();
    let resumed = ok(resume(&cut), "--resume");
    let resume_took = t.elapsed();
    assert_same(&whole, &cut);
    // The run that ended before the kill is read back, not computed again.
    let said = String::from_utf8_lossy(&resumed.stderr);
    assert!(said.contains("read back from steps.jsonl"), "{said}");
    let state = json(&cut.join("replay-state.json"));
    assert_eq!(state["ended"], "complete");
    eprintln!(
        "uninterrupted: {whole_took:.2?}; killed at step {kept} of {STEPS} after {killed_after:.2?}; \
         resumed in {resume_took:.2?}; report.json, report.md and steps.jsonl identical"
    );

    // Resuming a replay that ended does nothing, and says so.
    let again = ok(resume(&cut), "--resume of an ended replay");
    let said = String::from_utf8_lossy(&again.stderr);
    assert!(
        said.contains("has ended (complete); nothing to resume"),
        "{said}"
    );
    assert_same(&whole, &cut);
}

#[test]
fn interrupted_replay_writes_its_partial_report_and_resumes() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    make_bag(&py, &bag, &BAG);
    let (whole, stopped) = (tmp.path().join("whole"), tmp.path().join("stopped"));
    reference(&bag, &whole);

    // Inside the first run: the report's figures cover its steps done.
    let at = drawn(7, 3..40);
    let child = started_until(&bag, &stopped, at);
    let sent = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(sent.success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130), "{}", out.status);
    let report = json(&stopped.join("report.json"));
    assert_eq!(report["status"], "partial", "{report}");
    assert_eq!(report["fault"]["kind"], "interrupted");
    let message = report["fault"]["message"].as_str().unwrap();
    assert!(message.contains("interrupted after"), "{message}");
    // Every step computed is on disk, and the report covers every one.
    let steps: u64 = report["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["steps"].as_u64().unwrap())
        .sum();
    assert_eq!(steps as usize, lines(&stopped));
    assert!(steps as usize >= at);
    assert_eq!(report["frames_replayed"], report["runs"][0]["steps"]);
    assert_eq!(
        json(&stopped.join("replay-state.json"))["ended"],
        Value::Null
    );

    ok(resume(&stopped), "--resume");
    assert_same(&whole, &stopped);
}

#[test]
fn resume_is_refused_without_a_state_a_bag_unchanged_or_with_other_options() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let nothing = tmp.path().join("nothing");
    std::fs::create_dir(&nothing).unwrap();
    let refused = resume(&nothing);
    assert!(!refused.status.success());
    let said = String::from_utf8_lossy(&refused.stderr);
    assert!(
        said.contains("holds no replay-state.json: no replay to resume there"),
        "{said}"
    );
    assert_eq!(said.trim().lines().count(), 1, "one line: {said}");

    let bag = tmp.path().join("bag");
    make_bag(&py, &bag, &BAG);
    let out = tmp.path().join("out");
    let mut child = started_until(&bag, &out, 2);
    child.kill().unwrap();
    child.wait().unwrap();

    let with_flags = gvla()
        .args(["replay", "--modes", "full", "--resume"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!with_flags.status.success());
    let said = String::from_utf8_lossy(&with_flags.stderr);
    assert!(said.contains("--modes cannot be given with it"), "{said}");

    // A step computed again that is not its line on disk stops the resume, saying so.
    let path = out.join("steps.jsonl");
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replacen("\"margin\":", "\"margin\":1", 1)).unwrap();
    let differs = resume(&out);
    assert!(!differs.status.success());
    let said = String::from_utf8_lossy(&differs.stderr);
    assert!(
        said.contains("line 1 of") && said.contains("differs from the same step computed again"),
        "{said}"
    );

    // The same bag rewritten with more frames is not the bag the replay started on.
    std::fs::remove_dir_all(&bag).unwrap();
    make_bag(
        &py,
        &bag,
        &["--episodes", "2", "--frames", "9", "--topics", "raw"],
    );
    let changed = resume(&out);
    assert!(!changed.status.success());
    let said = String::from_utf8_lossy(&changed.stderr);
    assert!(said.contains("changed since the replay started"), "{said}");
    assert_eq!(said.trim().lines().count(), 1, "one line: {said}");
}
