//! steps.jsonl as a replay goes: each step's line is written when the step ends, so a
//! replay killed midway leaves every step it computed. A resumed replay walks the lines
//! already on disk with a cursor: a run finished before is read back from them, a step
//! computed again must give its line byte for byte, and lines past the end are appended.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::report::ReplayStep;

/// Where the cursor stands: a byte offset at the start of a line, and that line's number.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Mark {
    offset: u64,
    line: u64,
}

pub struct StepsLog {
    path: PathBuf,
    /// Appends the lines past the ones on disk.
    writer: File,
    /// Reads the lines on disk ahead of the cursor.
    reader: BufReader<File>,
    /// Bytes of whole lines on disk when the log was opened.
    on_disk: u64,
    cursor: Mark,
}

impl StepsLog {
    /// A new, empty steps.jsonl in `out` (a fresh replay).
    pub fn create(out: &Path) -> Result<Self> {
        let path = out.join("steps.jsonl");
        File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
        Self::open(path, 0)
    }

    /// The steps.jsonl a replay in `out` left, without a last line it did not finish
    /// writing (killed mid-write): that step is computed again.
    pub fn reopen(out: &Path) -> Result<Self> {
        let path = out.join("steps.jsonl");
        let whole = whole_lines_len(&path)?;
        let file = OpenOptions::new()
            .write(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        file.set_len(whole)
            .with_context(|| format!("cannot cut the unfinished line of {}", path.display()))?;
        Self::open(path, whole)
    }

    fn open(path: PathBuf, on_disk: u64) -> Result<Self> {
        let writer = OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open {} to append", path.display()))?;
        let reader =
            File::open(&path).with_context(|| format!("cannot read {}", path.display()))?;
        Ok(Self {
            path,
            writer,
            reader: BufReader::new(reader),
            on_disk,
            cursor: Mark::default(),
        })
    }

    pub fn mark(&self) -> Mark {
        self.cursor
    }

    /// Whole lines on disk ahead of the cursor (none once it passed them).
    pub fn lines_ahead(&self) -> bool {
        self.cursor.offset < self.on_disk
    }

    /// Back to `mark`, to walk the lines from there again.
    pub fn rewind(&mut self, mark: Mark) -> Result<()> {
        self.reader
            .seek(SeekFrom::Start(mark.offset))
            .with_context(|| format!("cannot seek in {}", self.path.display()))?;
        self.cursor = mark;
        Ok(())
    }

    /// The step just computed: checked against its line when one is on disk, else
    /// appended and flushed to the file at once.
    pub fn record(&mut self, step: &ReplayStep) -> Result<()> {
        let line = serde_json::to_string(step).context("cannot serialize a step")?;
        if !self.lines_ahead() {
            return self.append(&line);
        }
        let Some(on_disk) = self.next_line()? else {
            return self.append(&line);
        };
        if on_disk != line {
            bail!(
                "line {} of {} ({}, frame {}) differs from the same step computed again: the \
                 replay there ran with another checkpoint, build or device; replay it again \
                 without --resume",
                self.cursor.line,
                self.path.display(),
                step.run,
                step.frame
            );
        }
        Ok(())
    }

    fn append(&mut self, line: &str) -> Result<()> {
        let text = format!("{line}\n");
        // One write per line: a kill leaves whole lines, or a last one cut short.
        self.writer
            .write_all(text.as_bytes())
            .and_then(|()| self.writer.flush())
            .with_context(|| format!("cannot append to {}", self.path.display()))?;
        self.cursor.offset += text.len() as u64;
        self.cursor.line += 1;
        Ok(())
    }

    /// The next whole line on disk, without its newline; the cursor moves past it.
    fn next_line(&mut self) -> Result<Option<String>> {
        if !self.lines_ahead() {
            return Ok(None);
        }
        let mut line = String::new();
        let n = self
            .reader
            .read_line(&mut line)
            .with_context(|| format!("cannot read {}", self.path.display()))?;
        self.cursor.offset += n as u64;
        self.cursor.line += 1;
        Ok(line.strip_suffix('\n').map(str::to_string))
    }

    /// The `steps` lines of run `run` at the cursor, read back as they were written. `None`
    /// (the cursor back where it was) when they are not all there, name another run, or do
    /// not come back to the same line once parsed (e.g. a NaN written as null): the run is
    /// then computed again.
    pub fn read_back(&mut self, run: &str, steps: usize) -> Result<Option<Vec<ReplayStep>>> {
        let start = self.mark();
        let mut read = Vec::with_capacity(steps);
        while read.len() < steps {
            let Some(step) = self.next_line()?.and_then(|l| parse_exact(&l, run)) else {
                tracing::info!(
                    run,
                    "steps.jsonl does not hold the run whole: computing it again"
                );
                self.rewind(start)?;
                return Ok(None);
            };
            read.push(step);
        }
        Ok(Some(read))
    }
}

/// The step on `line` if it is one of run `run` and serializes back to the same bytes.
fn parse_exact(line: &str, run: &str) -> Option<ReplayStep> {
    let step: ReplayStep = serde_json::from_str(line).ok()?;
    let same = step.run == run && serde_json::to_string(&step).ok()? == line;
    same.then_some(step)
}

/// The length of the file up to its last newline (a last line without one was cut short).
fn whole_lines_len(path: &Path) -> Result<u64> {
    let mut file = File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let len = file.metadata()?.len();
    let mut end = len;
    let mut block = vec![0u8; 64 * 1024];
    while end > 0 {
        let start = end.saturating_sub(block.len() as u64);
        let buf = &mut block[..(end - start) as usize];
        file.seek(SeekFrom::Start(start))?;
        file.read_exact(buf)
            .with_context(|| format!("cannot read {}", path.display()))?;
        if let Some(i) = buf.iter().rposition(|&b| b == b'\n') {
            return Ok(start + i as u64 + 1);
        }
        end = start;
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{CacheState, StepReport};
    use crate::runtime::{FrameStamp, GuardedChunk, Refusal, StepRecord};

    fn step(run: &str, frame: u64, margin: f32) -> ReplayStep {
        let report = StepReport {
            step: frame,
            token_ids: vec![31_000 + frame as u32, 7],
            action: vec![0.1 * frame as f64, -1.0 / 3.0],
            action_chunk: vec![vec![0.1 * frame as f64, -1.0 / 3.0]],
            margin,
            token_margins: vec![margin, margin / 7.0],
            cache_state: CacheState::Reused,
            scene_signal: frame.is_multiple_of(2).then_some(0.123_456_79),
            layer_reuse: vec![0.25, 1.0 / 3.0],
            tflops: 1e-3 / 3.0,
            ..StepReport::default()
        };
        let guarded = if frame == 2 {
            Err(Refusal::NonFinite(f64::INFINITY))
        } else {
            Ok(GuardedChunk {
                rows: report.action_chunk.clone(),
                clipped: 1,
            })
        };
        ReplayStep {
            run: run.into(),
            frame,
            log_time: 1_700_000_000_000_000_000 + frame,
            record: StepRecord::new(
                FrameStamp {
                    stamp_ns: -5,
                    frame_id: "cam".into(),
                },
                report,
                guarded,
            ),
        }
    }

    #[test]
    fn a_step_read_back_serializes_to_the_same_line() {
        for (i, bits) in [0x3f80_0001u32, 0x0000_0001, 0x7f7f_ffff, 0x3eaa_aaab]
            .into_iter()
            .enumerate()
        {
            let s = step("full", i as u64, f32::from_bits(bits));
            let line = serde_json::to_string(&s).unwrap();
            assert!(parse_exact(&line, "full").is_some(), "{line}");
            assert!(parse_exact(&line, "vla_cache").is_none());
        }
    }

    /// serde_json parses a float to the one printed only with `float_roundtrip` (by default
    /// a 17-digit value may come back one unit in the last place off, and its run would be
    /// computed again instead of read back).
    #[test]
    fn every_float_comes_back_as_it_was_written() {
        let mut seed = 0x5eed_u64;
        let mut next = move || {
            seed = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let z = (seed ^ (seed >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            let z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        };
        for frame in 0..20_000 {
            let mut s = step("full", frame, f32::from_bits(next() as u32 & 0x7f7f_ffff));
            let mut unit = || (next() >> 11) as f64 / (1u64 << 53) as f64;
            let (a, b) = (unit() * 2.0 - 1.0, unit() * 1e-3);
            s.record.report.action = vec![a, b, f64::from_bits(next() & 0x7fef_ffff_ffff_ffff)];
            s.record.report.token_margins = vec![f32::from_bits(next() as u32 & 0x3fff_ffff)];
            s.record.published = vec![vec![a * 0.37, b / 3.0]];
            let line = serde_json::to_string(&s).unwrap();
            assert!(parse_exact(&line, "full").is_some(), "{line}");
        }
    }

    #[test]
    fn a_cut_last_line_is_dropped_and_lines_on_disk_are_checked_then_appended() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = StepsLog::create(dir.path()).unwrap();
        for frame in 0..3 {
            log.record(&step("full", frame, 0.5)).unwrap();
        }
        let path = dir.path().join("steps.jsonl");
        let whole = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, format!("{whole}{{\"run\":\"vla_")).unwrap();

        let mut log = StepsLog::reopen(dir.path()).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), whole);
        let back = log.read_back("full", 2).unwrap().unwrap();
        assert_eq!(back[1].frame, 1);
        assert!(log.read_back("full", 2).unwrap().is_none(), "one line left");
        log.record(&step("full", 2, 0.5)).unwrap();
        assert!(!log.lines_ahead());
        log.record(&step("vla_cache", 0, 0.5)).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().count(), 4);

        let mut log = StepsLog::reopen(dir.path()).unwrap();
        let err = log.record(&step("full", 0, 0.25)).unwrap_err().to_string();
        assert!(
            err.contains("line 1 of") && err.contains("differs"),
            "{err}"
        );
    }
}
