//! The LIBERO evaluation's pictures, from what `launch_scripts/libero_eval.sh` writes in its
//! folder (`table.json`, `episodes.jsonl`, `traces/`): success against compute with each
//! mode's 95% interval (the paper's Fig. 4, on LIBERO through the node), and the gating
//! trace of one episode against full inference from the same start state, the steps where
//! the gripper is closed as a band.

use std::fs;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use plotters::prelude::*;
use serde::Deserialize;

use super::gating_trace::{draw as draw_trace, Band, GatingTrace, Panel, Series, TracePoint};
use super::{compute_chart, draw_legend, mode_color, register_font, save_png, Area, DrawResult};
use crate::policy::CacheMode;

/// `table.json`: the evaluation's settings and one run per mode.
#[derive(Debug, Deserialize)]
pub struct EvalTable {
    pub suite: String,
    pub runs: Vec<ModeRun>,
    #[serde(default)]
    pub node_params: NodeParams,
}

/// What the node was told beyond its defaults, of what the plots name.
#[derive(Debug, Default, Deserialize)]
pub struct NodeParams {
    pub margin_threshold: Option<f64>,
}

#[derive(Debug, Deserialize)]
pub struct ModeRun {
    pub mode: CacheMode,
    pub episodes: usize,
    pub successes: usize,
    pub ci95: [f64; 2],
    /// The mode's TFLOPs over what the same steps cost in full (none before a step ran).
    pub ratio_to_full: Option<f64>,
    pub gate_rate: Option<f64>,
}

/// A line of `episodes.jsonl`.
#[derive(Debug, Deserialize)]
pub struct EpisodeRecord {
    pub mode: CacheMode,
    pub task: usize,
    pub init: usize,
    pub init_source: String,
    pub success: bool,
    pub gate_fired: usize,
    pub instruction: String,
    /// The trace's path, relative to the evaluation's folder.
    pub trace: Option<String>,
}

/// A query of a trace: what the node said of it and the env's gripper when it was asked.
#[derive(Debug, Deserialize)]
pub struct TraceStep {
    pub step: usize,
    pub margin: Option<f64>,
    pub margin_threshold: Option<f64>,
    #[serde(default)]
    pub gate_fired: bool,
    /// The env's gripper command: -1 open, +1 closed.
    pub env_gripper: Option<f64>,
}

/// One `libero_eval.sh` folder, read.
pub struct Evaluation {
    pub dir: PathBuf,
    pub table: EvalTable,
    pub episodes: Vec<EpisodeRecord>,
}

impl Evaluation {
    pub fn load(dir: &Path) -> Result<Self> {
        let table_path = dir.join("table.json");
        let text = fs::read_to_string(&table_path).with_context(|| {
            format!(
                "cannot read {} (a libero_eval.sh --out folder?)",
                table_path.display()
            )
        })?;
        let table: EvalTable = serde_json::from_str(&text)
            .with_context(|| format!("{} is not libero_eval.sh's table", table_path.display()))?;
        // A table kept without its folder (docs/libero/table_*.json) still plots its
        // accuracy; only the gating trace needs the episodes.
        let episodes_path = dir.join("episodes.jsonl");
        let text = match fs::read_to_string(&episodes_path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            read => read.with_context(|| format!("cannot read {}", episodes_path.display()))?,
        };
        // A line cut short by a kill is rerun by the bridge; skip it here as it does.
        let episodes = text
            .lines()
            .filter_map(|line| serde_json::from_str(line).ok())
            .collect();
        Ok(Self {
            dir: dir.to_path_buf(),
            table,
            episodes,
        })
    }

    fn trace(&self, episode: &EpisodeRecord) -> Result<Vec<TraceStep>> {
        let rel = episode
            .trace
            .as_deref()
            .context("the episode has no trace")?;
        let path = self.dir.join(rel);
        let text =
            fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{} is not a trace", path.display()))
    }

    /// The same start state in another mode.
    fn twin(&self, episode: &EpisodeRecord, mode: CacheMode) -> Option<&EpisodeRecord> {
        self.episodes.iter().find(|e| {
            e.mode == mode
                && e.task == episode.task
                && e.init == episode.init
                && e.init_source == episode.init_source
        })
    }

    /// The episode the gating trace shows: a gated one whose gate fired, a success with full
    /// on the same start state preferred (it shows every phase of the task and what full did).
    pub fn traced_episode(&self) -> Option<&EpisodeRecord> {
        let gated = || {
            self.episodes
                .iter()
                .filter(|e| e.mode == CacheMode::Gated && e.trace.is_some())
        };
        let score = |e: &EpisodeRecord| {
            (
                e.success,
                self.twin(e, CacheMode::Full).is_some(),
                e.gate_fired > 0,
            )
        };
        let best = gated().map(score).max()?;
        gated().find(|e| score(e) == best)
    }
}

/// The suites plotted, each once (several evaluations of one suite are one suite's runs).
fn suite_names(evals: &[Evaluation]) -> String {
    let mut suites: Vec<&str> = Vec::new();
    for e in evals {
        if !suites.contains(&e.table.suite.as_str()) {
            suites.push(&e.table.suite);
        }
    }
    suites.join(", ")
}

/// Each mode of each evaluation: its success with the 95% interval as a bar, at its TFLOPs
/// per step as a share of full's.
fn accuracy_compute(root: &Area, evals: &[Evaluation]) -> DrawResult {
    let runs = || {
        evals.iter().flat_map(|e| {
            e.table
                .runs
                .iter()
                .filter(|r| r.episodes > 0)
                .map(move |r| (&e.table, r))
        })
    };
    let x = |r: &ModeRun| 100.0 * r.ratio_to_full.unwrap_or(1.0);
    let x_lo = runs().map(|(_, r)| x(r)).fold(100.0, f64::min);
    let mut chart = compute_chart(
        root,
        &format!(
            "LIBERO through the node: success against compute ({})",
            suite_names(evals)
        ),
        ((x_lo - 10.0).max(0.0)..105f64, -4f64..108f64),
        "success rate, % (bars: 95% interval)",
    )?;
    let mut gated = 0;
    for (table, r) in runs() {
        let (x, color) = (x(r), mode_color(Some(r.mode), &mut gated));
        let (lo, hi) = (100.0 * r.ci95[0], 100.0 * r.ci95[1]);
        let y = 100.0 * r.successes as f64 / r.episodes as f64;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(x, lo), (x, hi)],
            color.stroke_width(2),
        )))?;
        let (theta, gate) = match (r.mode, r.gate_rate) {
            (CacheMode::Gated, Some(g)) => (
                table
                    .node_params
                    .margin_threshold
                    .map(|t| format!(" θ_m {t}"))
                    .unwrap_or_default(),
                format!(", gate rate {:.0}%", 100.0 * g),
            ),
            _ => Default::default(),
        };
        chart
            .draw_series(std::iter::once(Circle::new((x, y), 6, color.filled())))?
            .label(format!(
                "{} {}{theta}: {}/{} ({y:.0}%), {x:.1}% TFLOPs{gate}",
                table.suite,
                r.mode.as_str(),
                r.successes,
                r.episodes
            ))
            .legend(move |(lx, ly)| Circle::new((lx + 10, ly), 5, color.filled()));
    }
    draw_legend(&mut chart, SeriesLabelPosition::LowerLeft)
}

fn series(label: String, trace: &[TraceStep], gated: bool) -> Series {
    Series {
        label,
        points: trace
            .iter()
            .filter_map(|s| {
                s.margin.map(|margin| TracePoint {
                    step: s.step as f64,
                    margin,
                    gate_fired: s.gate_fired,
                    threshold: s.margin_threshold.filter(|_| gated),
                    recomputed: false,
                })
            })
            .collect(),
    }
}

/// The gated episode's margins and gate events over full's from the same start state.
fn episode_trace(eval: &Evaluation, shown: &EpisodeRecord) -> Result<GatingTrace> {
    let steps = eval.trace(shown)?;
    let reference = match eval.twin(shown, CacheMode::Full) {
        Some(full) => Some(series(
            format!("full (same start state, {})", outcome(full.success)),
            &eval.trace(full)?,
            false,
        )),
        None => None,
    };
    let closed = steps
        .iter()
        .filter(|s| s.env_gripper.is_some_and(|g| g > 0.0))
        .map(|s| s.step)
        .collect();
    Ok(GatingTrace {
        title: format!(
            "Gating trace: {} task {}, start state {} ({}, gate fired {} times)",
            eval.table.suite,
            shown.task,
            shown.init,
            outcome(shown.success),
            shown.gate_fired
        ),
        panels: vec![Panel {
            caption: format!("\"{}\" (a step: one query of the node)", shown.instruction),
            reference,
            shown: Some(series("gated".into(), &steps, true)),
            bands: vec![Band {
                label: "gripper closed".into(),
                steps: closed,
            }],
        }],
    })
}

fn outcome(success: bool) -> &'static str {
    if success {
        "success"
    } else {
        "failure"
    }
}

/// Writes `accuracy_compute.png` over every evaluation and `gating_trace.png` of the first
/// evaluation with a gated episode; returns the files written.
pub fn write(evals: &[Evaluation], out: &Path) -> Result<Vec<PathBuf>> {
    if evals
        .iter()
        .all(|e| e.table.runs.iter().all(|r| r.episodes == 0))
    {
        bail!("no episodes to plot");
    }
    register_font();
    fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let accuracy = out.join("accuracy_compute.png");
    save_png(&accuracy, (1000, 620), |root| accuracy_compute(root, evals))?;
    let mut files = vec![accuracy];
    if let Some((eval, shown)) = evals
        .iter()
        .find_map(|e| e.traced_episode().map(|shown| (e, shown)))
    {
        let trace = episode_trace(eval, shown)?;
        let path = out.join("gating_trace.png");
        save_png(&path, (1100, 520), |root| draw_trace(root, &trace))?;
        files.push(path);
    }
    Ok(files)
}

#[cfg(test)]
mod tests;
