//! What lets a replay that was stopped (SIGINT, SIGKILL, a lost machine) go on where it
//! stopped: `replay-state.json` in the output directory, written before the first step and
//! again as each run ends. It holds the command that started the replay (so `gvla replay
//! --resume OUT` runs the same one), a fingerprint of the bag (a changed bag is refused),
//! and the runs that ended with their counts and fault, which steps.jsonl does not carry.
//!
//! Runs that ended are read back from steps.jsonl; the run that was cut is computed again
//! from its first frame (its engine state, the K/V, reuse ages and the gate's window, is
//! the whole run's), every step checked against its line on disk, and appended from the
//! first line missing. So a resumed replay ends with the same steps.jsonl and report.json
//! as one never stopped, at the cost of at most one run computed twice.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use super::report::FaultInfo;
use super::RunLog;

pub const STATE_FILE: &str = "replay-state.json";
/// The layout of the state file; another one is refused.
const FORMAT: u32 = 1;

/// How a replay starts, and what stops it.
#[derive(Debug, Default)]
pub struct Session {
    pub start: Start,
    /// Set (on SIGINT) to stop after the step under way, with a partial report.
    pub stop: Arc<AtomicBool>,
}

impl Session {
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

#[derive(Debug)]
pub enum Start {
    /// Everything from the start; `command` is what the front end needs to run the same
    /// replay again (gvla's arguments; empty: it cannot be resumed from the command line).
    Fresh { command: Vec<String> },
    /// Where the state left it (read by [`State::read`], its bag checked).
    Resume(Box<State>),
}

impl Default for Start {
    fn default() -> Self {
        Self::Fresh {
            command: Vec::new(),
        }
    }
}

/// A run that ended (the bag's end or a fault), as a resumed replay needs it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EndedRun {
    pub name: String,
    pub steps: usize,
    pub log: RunLog,
    pub fault: Option<FaultInfo>,
}

/// replay-state.json.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct State {
    pub format: u32,
    /// The front end's arguments (gvla's, without the program name).
    pub command: Vec<String>,
    /// Where the command ran: its relative paths are from here.
    pub cwd: PathBuf,
    /// None when the bag could not be read at all (that replay ends at once).
    pub bag: Option<BagPrint>,
    /// In order, full first.
    pub runs: Vec<EndedRun>,
    /// The final report's status once the replay ended ("complete", "partial", "failed").
    pub ended: Option<String>,
}

impl State {
    pub fn new(command: Vec<String>, bag: &Path) -> Self {
        Self {
            format: FORMAT,
            command,
            cwd: std::env::current_dir().unwrap_or_default(),
            bag: BagPrint::of(bag).ok(),
            runs: Vec::new(),
            ended: None,
        }
    }

    /// The state a replay left in `out`.
    pub fn read(out: &Path) -> Result<Self> {
        let path = out.join(STATE_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => bail!(
                "{} holds no {STATE_FILE}: no replay to resume there (it was not written by \
                 `gvla replay`, or by one from before --resume)",
                out.display()
            ),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let state: Self = serde_json::from_str(&text)
            .with_context(|| format!("{} is damaged", path.display()))?;
        if state.format != FORMAT {
            bail!(
                "{} has format {}; this gvla resumes format {FORMAT} only",
                path.display(),
                state.format
            );
        }
        Ok(state)
    }

    /// Written whole to a temporary file then renamed over the old one, so a kill leaves
    /// the old state or the new, never half of one.
    pub fn write(&self, out: &Path) -> Result<()> {
        let path = out.join(STATE_FILE);
        let tmp = out.join(format!("{STATE_FILE}.tmp"));
        let text = serde_json::to_string_pretty(self)? + "\n";
        std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))
    }

    /// Refuses a bag that is not the one the replay started on.
    pub fn check_bag(&self, bag: &Path) -> Result<()> {
        let now = BagPrint::of(bag)
            .with_context(|| format!("cannot read the bag {} to resume", bag.display()))?;
        match &self.bag {
            Some(then) if *then == now => Ok(()),
            Some(then) => bail!(
                "the bag {} changed since the replay started ({}); replay it again without \
                 --resume",
                bag.display(),
                then.difference(&now)
            ),
            None => bail!(
                "the bag {} could not be read when the replay started; replay it again without \
                 --resume",
                bag.display()
            ),
        }
    }

    /// Run `index` (named `name`) when it ended before.
    pub fn ended_run(&self, index: usize, name: &str) -> Option<&EndedRun> {
        self.runs.get(index).filter(|r| r.name == name)
    }
}

/// Per file of the bag: its name, length and a hash of samples of its bytes (its head, its
/// tail and 32 blocks between), enough to tell a bag rewritten or replaced from the one a
/// replay started on without reading gigabytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BagPrint {
    pub files: Vec<FilePrint>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FilePrint {
    pub name: String,
    pub len: u64,
    /// FNV-1a 64 of the samples, hex (a fixed function, so the same on every build).
    pub samples: String,
}

impl BagPrint {
    /// A rosbag2 directory's files (not recursing), or the one bare file.
    pub fn of(bag: &Path) -> Result<Self> {
        let mut paths = if bag.is_dir() {
            let entries =
                std::fs::read_dir(bag).with_context(|| format!("cannot list {}", bag.display()))?;
            let mut paths = Vec::new();
            for entry in entries {
                let path = entry?.path();
                if path.is_file() {
                    paths.push(path);
                }
            }
            paths
        } else {
            vec![bag.to_path_buf()]
        };
        paths.sort();
        let files = paths
            .iter()
            .map(|p| FilePrint::of(p))
            .collect::<Result<_>>()?;
        Ok(Self { files })
    }

    /// The first file that differs, in words.
    fn difference(&self, now: &Self) -> String {
        for (a, b) in self.files.iter().zip(&now.files) {
            if a != b {
                return format!("{}: {} bytes then, {} now", a.name, a.len, b.len);
            }
        }
        format!("{} files then, {} now", self.files.len(), now.files.len())
    }
}

impl FilePrint {
    fn of(path: &Path) -> Result<Self> {
        const BLOCK: u64 = 64 * 1024;
        const ENDS: u64 = 1024 * 1024;
        const BETWEEN: u64 = 32;
        let mut file =
            File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
        let len = file.metadata()?.len();
        let mut hash = Fnv::default();
        let mut sample = |from: u64, n: u64| -> Result<()> {
            let mut buf = vec![0; n.min(len.saturating_sub(from)) as usize];
            file.seek(SeekFrom::Start(from))?;
            file.read_exact(&mut buf)
                .with_context(|| format!("cannot read {}", path.display()))?;
            hash.write(&buf);
            Ok(())
        };
        sample(0, ENDS)?;
        for i in 1..=BETWEEN {
            sample(len / (BETWEEN + 1) * i, BLOCK)?;
        }
        sample(len.saturating_sub(ENDS), ENDS)?;
        Ok(Self {
            name: path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            len,
            samples: format!("{:016x}", hash.0),
        })
    }
}

/// FNV-1a, 64 bits.
struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_changed_bag_is_refused_and_the_same_one_accepted() {
        let dir = tempfile::tempdir().unwrap();
        let bag = dir.path().join("bag");
        std::fs::create_dir(&bag).unwrap();
        let data: Vec<u8> = (0..3_000_000u32).map(|i| (i * 7 % 251) as u8).collect();
        std::fs::write(bag.join("bag.mcap"), &data).unwrap();
        std::fs::write(
            bag.join("metadata.yaml"),
            "rosbag2_bagfile_information: {}\n",
        )
        .unwrap();
        let state = State::new(vec!["replay".into()], &bag);
        state.write(dir.path()).unwrap();
        let back = State::read(dir.path()).unwrap();
        back.check_bag(&bag).unwrap();

        let mut changed = data.clone();
        changed[data.len() / 33 * 16 + 10] ^= 1; // in a block between the ends
        std::fs::write(bag.join("bag.mcap"), &changed).unwrap();
        let err = back.check_bag(&bag).unwrap_err().to_string();
        assert!(err.contains("changed since the replay started"), "{err}");

        let none = State::read(&bag).unwrap_err().to_string();
        assert!(none.contains("no replay-state.json"), "{none}");
    }
}
