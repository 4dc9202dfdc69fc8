//! One step record: the engine's report, the frame it came from, and what the guard let
//! out. The node's messages (Action, ActionChunk, CacheDiagnostics: `msgs`), replay's
//! steps.jsonl, output bag and plots, and the simulator's traces are all derived from it.

use serde::Serialize;

use super::guard::{GuardedChunk, Refusal};
use crate::policy::{Latency, StepReport};

/// Where a step's camera frame came from.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct FrameStamp {
    /// The frame's header stamp, nanoseconds.
    pub stamp_ns: i64,
    pub frame_id: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepRecord {
    #[serde(flatten)]
    pub source: FrameStamp,
    #[serde(flatten)]
    pub report: StepReport,
    /// The rows the guard let out, clipped (OpenVLA: one; OpenVLA-OFT: the chunk); empty
    /// when it refused them.
    pub published: Vec<Vec<f64>>,
    /// Values the guard's limits changed.
    pub clipped: usize,
    /// Why nothing was let out.
    pub refusal: Option<String>,
    /// Milliseconds; kept out of files that must be the same on every run (replay).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latency_ms: Option<Latency>,
}

impl StepRecord {
    pub fn new(
        source: FrameStamp,
        report: StepReport,
        guarded: &Result<GuardedChunk, Refusal>,
    ) -> Self {
        let (published, clipped, refusal) = match guarded {
            Ok(chunk) => (chunk.rows.clone(), chunk.clipped, None),
            Err(refusal) => (Vec::new(), 0, Some(refusal.to_string())),
        };
        let latency_ms = Some(report.latency_ms.clone());
        Self {
            source,
            report,
            published,
            clipped,
            refusal,
            latency_ms,
        }
    }

    /// The action executed now: the first row let out.
    pub fn action(&self) -> Option<&[f64]> {
        self.published.first().map(Vec::as_slice)
    }

    /// The action tokens of row `row` of the chunk (none for a continuous head).
    pub fn row_tokens(&self, row: usize) -> Option<&[u32]> {
        let dim = self.report.action_chunk.first().map_or(0, Vec::len);
        self.report.token_ids.get(dim * row..dim * (row + 1))
    }

    /// The same record without its latency, for reproducible files.
    pub fn without_latency(self) -> Self {
        Self {
            latency_ms: None,
            ..self
        }
    }
}
