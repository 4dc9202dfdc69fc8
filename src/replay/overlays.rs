//! `gvla replay --overlays`: each step's cache overlay (the frame as the model saw it, the
//! reused patches tinted, the task-relevant ones outlined, the gate's decision) into the
//! output bag as sensor_msgs/Image rgb8 on `/replay/<run>/overlay` as the step ends, and per
//! run but full a contact sheet `contact_<run>.png` of the frames where the gate fired or
//! the run's action tokens differed from full inference's, each with both actions.
//!
//! Overlays need the frames, which only a computed step has: a resumed replay draws none
//! for the runs it reads back from steps.jsonl.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use plotters::style::RGBColor;

use super::bag::{to_cdr, IMAGE_TYPE};
use super::out_bag::{OutBag, TopicId};
use super::report::{OverlayTiming, ReplayStep, RunResult, RunSpec};
use crate::msgs::Image;
use crate::plots::contact_sheet::{self, Tile};
use crate::plots::overlay::{self, OverlayStep};

/// Most tiles on a contact sheet: disagreements with full first, then gate firings.
pub const MAX_TILES: usize = 24;

const GATE_BORDER: Rgb<u8> = Rgb([214, 39, 40]);
const DIFFER_BORDER: Rgb<u8> = Rgb([255, 127, 14]);
const BOTH_BORDER: Rgb<u8> = Rgb([148, 103, 189]);
const INK: RGBColor = RGBColor(20, 20, 20);
const RED_INK: RGBColor = RGBColor(190, 30, 30);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OverlayOptions {
    /// Each frame pixel drawn this many pixels wide.
    pub scale: u32,
}

/// Full inference's step on a frame: what the contact sheet compares with.
struct FullStep {
    tokens: Vec<u32>,
    action: Vec<f64>,
}

/// The run being drawn.
struct RunOverlays {
    name: String,
    topic: TopicId,
    /// The previous step (episode, step, margin): the margin the gate read.
    last: Option<(u64, u64, f32)>,
    differ: Vec<(u64, Tile)>,
    fired: Vec<(u64, Tile)>,
    /// Frames that qualified, tiles kept or not: (disagreed, gate fired).
    counts: (usize, usize),
    /// Compared with full: it gets a contact sheet.
    sheet: bool,
}

/// A replay's overlays: the output bag they stream into, and the run under way.
pub struct Overlays {
    options: OverlayOptions,
    patch_size: u32,
    bag: OutBag,
    full: HashMap<u64, FullStep>,
    run: Option<RunOverlays>,
    sheets: Vec<PathBuf>,
    rendered: usize,
    render_s: f64,
}

impl Overlays {
    /// Starts the output bag in `bag_dir`.
    pub fn new(options: OverlayOptions, bag_dir: &Path, patch_size: usize) -> Result<Self> {
        Ok(Self {
            options,
            patch_size: patch_size as u32,
            bag: OutBag::create(bag_dir)?,
            full: HashMap::new(),
            run: None,
            sheets: Vec::new(),
            rendered: 0,
            render_s: 0.0,
        })
    }

    /// Run `spec` starts; `full` is full inference's run over the same frames (none while
    /// full itself runs).
    pub fn begin_run(&mut self, spec: &RunSpec, full: Option<&RunResult>) -> Result<()> {
        let name = spec.name();
        self.full = full.map_or_else(HashMap::new, |f| {
            let of = |s: &ReplayStep| FullStep {
                tokens: s.record.report.token_ids.clone(),
                action: s.record.report.action.clone(),
            };
            f.steps.iter().map(|s| (s.frame, of(s))).collect()
        });
        let topic = self
            .bag
            .topic(format!("/replay/{name}/overlay"), IMAGE_TYPE)?;
        self.run = Some(RunOverlays {
            name,
            topic,
            last: None,
            differ: Vec::new(),
            fired: Vec::new(),
            counts: (0, 0),
            sheet: full.is_some(),
        });
        Ok(())
    }

    /// Draws `step` on `frames` (the engine's prepared frames) into the bag, and keeps it
    /// for the contact sheet if the gate fired or the tokens differ from full's.
    pub fn step(&mut self, step: &ReplayStep, frames: Option<&[RgbImage]>) -> Result<()> {
        let (Some(run), Some(frames)) = (self.run.as_mut(), frames) else {
            return Ok(());
        };
        let report = &step.record.report;
        let gating_margin = run
            .last
            .filter(|&(e, s, _)| e == report.episode && s + 1 == report.step)
            .map(|(_, _, m)| m);
        run.last = Some((report.episode, report.step, report.margin));
        let t = Instant::now();
        let drawn = overlay::render(
            &OverlayStep {
                frames,
                patch_size: self.patch_size,
                report,
                gating_margin,
            },
            self.options.scale,
        )?;
        self.render_s += t.elapsed().as_secs_f64();
        self.rendered += 1;
        let full = self.full.get(&step.frame);
        let differs = full.is_some_and(|f| f.tokens != report.token_ids);
        if differs || report.gate_fired {
            let tile = tile(&drawn, step, full, &run.name, differs);
            keep(run, step.frame, tile, differs, report.gate_fired);
        }
        let msg = Image::rgb8(step.record.source.header(), drawn);
        self.bag.message(run.topic, step.log_time, &to_cdr(&msg)?)
    }

    /// The run under way ended: its contact sheet (none for full, the reference) into `out`.
    pub fn end_run(&mut self, out: &Path) -> Result<()> {
        let Some(run) = self.run.take() else {
            return Ok(());
        };
        if !run.sheet {
            return Ok(());
        }
        let path = out.join(format!("contact_{}.png", run.name));
        let (title, tiles) = sheet_tiles(run);
        contact_sheet::render(&title, &tiles)?
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        self.sheets.push(path);
        Ok(())
    }

    /// The output bag, to take the runs' actions and diagnostics; the contact sheets
    /// written; the renderer's time.
    pub fn finish(self) -> (OutBag, Vec<PathBuf>, OverlayTiming) {
        let timing = OverlayTiming {
            overlays: self.rendered,
            render_ms_mean: if self.rendered > 0 {
                1e3 * self.render_s / self.rendered as f64
            } else {
                0.0
            },
        };
        (self.bag, self.sheets, timing)
    }
}

/// A tile kept while there is room: disagreements and gate firings apart, so that a run
/// whose gate fires often still shows where it disagreed.
fn keep(run: &mut RunOverlays, frame: u64, tile: Tile, differs: bool, fired: bool) {
    if differs {
        run.counts.0 += 1;
        if run.differ.len() < MAX_TILES {
            run.differ.push((frame, tile));
        }
    } else if fired {
        run.counts.1 += 1;
        if run.fired.len() < MAX_TILES {
            run.fired.push((frame, tile));
        }
    }
}

/// The sheet's title and tiles: the disagreements, then gate firings to `MAX_TILES`, in
/// frame order.
fn sheet_tiles(run: RunOverlays) -> (Vec<(String, RGBColor)>, Vec<Tile>) {
    let (differ, fired) = run.counts;
    let room = MAX_TILES - run.differ.len();
    let mut kept: Vec<(u64, Tile)> = run.differ;
    kept.extend(run.fired.into_iter().take(room));
    kept.sort_by_key(|(frame, _)| *frame);
    let title = vec![
        (
            format!(
                "{}: {} frames disagree with full (tokens), {} more where the gate fired; {} shown",
                run.name,
                differ,
                fired,
                kept.len()
            ),
            INK,
        ),
        (
            "frame: orange = tokens differ from full, red = gate fired, purple = both; \
             tint = reused patch, outline = task-relevant"
                .to_string(),
            INK,
        ),
    ];
    (title, kept.into_iter().map(|(_, t)| t).collect())
}

fn tile(
    overlay: &RgbImage,
    step: &ReplayStep,
    full: Option<&FullStep>,
    run: &str,
    differs: bool,
) -> Tile {
    let report = &step.record.report;
    let why = match (differs, report.gate_fired) {
        (true, true) => "tokens differ, gate fired",
        (true, false) => "tokens differ from full",
        _ => "gate fired",
    };
    let border = match (differs, report.gate_fired) {
        (true, true) => BOTH_BORDER,
        (true, false) => DIFFER_BORDER,
        _ => GATE_BORDER,
    };
    // Within rounding of 0 is +0.000, not -0.000.
    let action = |a: &[f64]| {
        a.iter()
            .map(|&v| format!("{:+.3}", if v.abs() < 5e-4 { 0.0 } else { v }))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let full_action = full.map_or_else(|| "-".to_string(), |f| action(&f.action));
    Tile {
        overlay: overlay.clone(),
        border,
        lines: vec![
            (
                format!(
                    "frame {} | episode {} step {} | {why}",
                    step.frame, report.episode, report.step
                ),
                INK,
            ),
            (format!("full: {full_action}"), INK),
            (
                format!("{run}: {}", action(&report.action)),
                if differs { RED_INK } else { INK },
            ),
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tile_of(k: u8) -> Tile {
        Tile {
            overlay: RgbImage::new(4, 4),
            border: GATE_BORDER,
            lines: vec![(k.to_string(), INK)],
        }
    }

    fn run() -> RunOverlays {
        RunOverlays {
            name: "gated_0_5".into(),
            topic: TopicId::default(),
            last: None,
            differ: Vec::new(),
            fired: Vec::new(),
            counts: (0, 0),
            sheet: true,
        }
    }

    #[test]
    fn disagreements_keep_their_place_when_the_gate_fires_often() {
        let mut r = run();
        for frame in 0..40u64 {
            let differs = frame % 10 == 3;
            keep(&mut r, frame, tile_of(frame as u8), differs, true);
        }
        let (title, tiles) = sheet_tiles(r);
        assert_eq!(tiles.len(), MAX_TILES);
        let shown: Vec<String> = tiles.iter().map(|t| t.lines[0].0.clone()).collect();
        for frame in [3, 13, 23, 33] {
            assert!(shown.contains(&frame.to_string()), "{shown:?}");
        }
        assert!(title[0].0.contains("4 frames disagree") && title[0].0.contains("36 more"));
    }
}
