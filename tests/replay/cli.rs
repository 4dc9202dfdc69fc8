//! Running `gvla` and launch_scripts/make_bag.py, and reading what they write, for the replay
//! suite's tests.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

pub const ROOT: &str = env!("CARGO_MANIFEST_DIR");
pub const GVLA: &str = env!("CARGO_BIN_EXE_gvla");

pub fn run(cmd: &mut Command) -> Output {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    out
}

pub fn ok(cmd: &mut Command) -> Output {
    let out = run(cmd);
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

pub fn make_bag(py: &Path, out: &Path, args: &[&str]) {
    ok(Command::new(py)
        .arg(Path::new(ROOT).join("launch_scripts/make_bag.py"))
        .arg(out)
        .args(args));
}

pub fn replay(bag: &Path, out: &Path, args: &[&str]) -> Output {
    run(Command::new(GVLA)
        .args(["replay", "--bag"])
        .arg(bag)
        .arg("--out")
        .arg(out)
        .args(args)
        .env("RUST_LOG", "warn"))
}

pub fn json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

pub fn steps(out: &Path, run: &str) -> Vec<Value> {
    std::fs::read_to_string(out.join("steps.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|s| s["run"] == run)
        .collect()
}

pub fn run_summary<'a>(report: &'a Value, name: &str) -> &'a Value {
    report["runs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["name"] == name)
        .unwrap_or_else(|| panic!("no run {name}"))
}

/// `gvla predict` on one episode's frame files: the token ids per frame.
pub fn predict(
    frames_dir: &Path,
    files: &[Value],
    instruction: &str,
    extra: &[&str],
) -> Vec<Value> {
    let out = ok(Command::new(GVLA)
        .args(["predict", "--instruction", instruction])
        .args(extra)
        .args(files.iter().map(|f| frames_dir.join(f.as_str().unwrap())))
        .env("RUST_LOG", "warn"));
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap()["token_ids"].clone())
        .collect()
}

pub fn tokens(steps: &[Value]) -> Vec<Value> {
    steps.iter().map(|s| s["token_ids"].clone()).collect()
}
