//! The Python venv with the rosbags library that writes and reads the test bags
//! (tests/replay/venv.sh makes it), shared by the replay test suites.

use std::path::{Path, PathBuf};

/// Its python, or `None` with a loud SKIPPED line; REPLAY_REQUIRE_VENV=1 (CI) makes a missing
/// venv a failure instead.
pub fn python() -> Option<PathBuf> {
    let venv = std::env::var("REPLAY_VENV").unwrap_or_else(|_| "/work/venvs/replay".into());
    let py = Path::new(&venv).join("bin/python");
    if py.exists() {
        return Some(py);
    }
    if std::env::var("REPLAY_REQUIRE_VENV").is_ok_and(|v| v == "1") {
        panic!("REPLAY_REQUIRE_VENV=1 but {} does not exist", py.display());
    }
    eprintln!(
        "\n!!!!!!!! SKIPPED: no Python venv with rosbags at {venv} (set REPLAY_VENV, or run tests/replay/run.sh) !!!!!!!!\n"
    );
    None
}
