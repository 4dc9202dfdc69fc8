//! What a replay writes once its runs end: report.json and report.md, the plots, the
//! output bag (after the overlays streamed into it, if any) and the contact sheets, and
//! timing.json. steps.jsonl is on disk already.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::out_bag::OutBag;
use super::overlays::Overlays;
use super::report::{self, OverlayTiming, Report, RunResult, Timing};
use super::{plots, ReplayOptions};

pub fn write_timing(out: &Path, timing: &Timing) -> Result<PathBuf> {
    let path = out.join("timing.json");
    std::fs::write(&path, serde_json::to_string_pretty(timing)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path)
}

/// report.json/md, the plots (when anything was replayed), the output bag and the
/// overlays' contact sheets; the paths written and the overlays' timing.
pub fn write(
    opts: &ReplayOptions,
    bag_dir: &Path,
    report: &Report,
    runs: &[RunResult],
    overlays: Option<Overlays>,
) -> Result<(Vec<PathBuf>, Option<OverlayTiming>)> {
    report::write(&opts.out, report)?;
    let mut files: Vec<PathBuf> = ["report.json", "report.md", "steps.jsonl"]
        .iter()
        .map(|f| opts.out.join(f))
        .collect();
    if report.frames_replayed > 0 {
        files.extend(plots::write(
            &opts.out,
            &report.episodes,
            runs,
            &report.runs,
            opts.trace_threshold,
        )?);
    }
    let (mut bag, sheets, timing) = match overlays {
        Some(o) => {
            let (bag, sheets, timing) = o.finish();
            (bag, sheets, Some(timing))
        }
        None => (OutBag::create(bag_dir)?, Vec::new(), None),
    };
    bag.add_runs(runs)?;
    files.push(bag.finish()?);
    files.extend(sheets);
    Ok((files, timing))
}
