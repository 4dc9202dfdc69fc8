//! One step record: the engine's report, the frame it came from, and what the guard let
//! out. The node's messages (Action, ActionChunk, CacheDiagnostics), replay's steps.jsonl,
//! output bag and plots, and the simulator's traces are all derived from it.

use serde::{Deserialize, Deserializer, Serialize};

use super::guard::{GuardedChunk, Refusal};
use crate::action::ACTION_DIM;
use crate::msgs::{self, Header, Time};
use crate::policy::{Latency, StepReport};

/// Where a step's camera frame came from.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameStamp {
    /// The frame's header stamp, nanoseconds.
    pub stamp_ns: i64,
    pub frame_id: String,
}

impl FrameStamp {
    pub fn of(header: &Header) -> Self {
        Self {
            stamp_ns: header.stamp.as_nanos(),
            frame_id: header.frame_id.clone(),
        }
    }

    pub fn header(&self) -> Header {
        Header {
            stamp: Time::from_nanos(self.stamp_ns),
            frame_id: self.frame_id.clone(),
        }
    }
}

/// What a serving node adds to a step's CacheDiagnostics.
#[derive(Debug, Clone)]
pub struct NodeState {
    pub dropped_frames: usize,
    pub rejected_frames: usize,
    /// The node's last fault (a refusal of this step among them).
    pub last_error: String,
    pub commands_enabled: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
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
    #[serde(serialize_with = "as_text", deserialize_with = "from_text")]
    pub refusal: Option<Refusal>,
}

fn as_text<S: serde::Serializer>(refusal: &Option<Refusal>, s: S) -> Result<S::Ok, S::Error> {
    match refusal {
        Some(r) => s.serialize_some(&r.to_string()),
        None => s.serialize_none(),
    }
}

/// A refusal read back from a file (replay's steps.jsonl) keeps the text, all the file
/// holds, as the one variant that is its text: it prints and serializes as it was.
fn from_text<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Refusal>, D::Error> {
    Ok(Option::<String>::deserialize(d)?.map(Refusal::Shape))
}

/// A record with its latency, which files that must be the same on every run (replay's)
/// leave out.
#[derive(Serialize)]
pub struct Timed<'a> {
    #[serde(flatten)]
    pub record: &'a StepRecord,
    pub latency_ms: &'a Latency,
}

impl StepRecord {
    pub fn new(
        source: FrameStamp,
        report: StepReport,
        guarded: Result<GuardedChunk, Refusal>,
    ) -> Self {
        let (published, clipped, refusal) = match guarded {
            Ok(chunk) => (chunk.rows, chunk.clipped, None),
            Err(refusal) => (Vec::new(), 0, Some(refusal)),
        };
        Self {
            source,
            report,
            published,
            clipped,
            refusal,
        }
    }

    /// The record with its latency, for output a person reads.
    pub fn timed(&self) -> Timed<'_> {
        Timed {
            record: self,
            latency_ms: &self.report.latency_ms,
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

    /// Row `row` of what the guard let out, as Action.msg; `None` past the rows (or when
    /// it let nothing out). Tokens are zero for a continuous head.
    pub fn action_msg(&self, row: usize) -> Option<msgs::Action> {
        let action = self.published.get(row)?.as_slice().try_into().ok()?;
        let token_ids = self
            .row_tokens(row)
            .and_then(|t| t.try_into().ok())
            .unwrap_or([0; ACTION_DIM]);
        Some(msgs::Action {
            header: self.source.header(),
            action,
            token_ids,
            margin: self.report.margin,
            step: self.report.step,
            episode: self.report.episode,
            chunk_index: row as u32,
        })
    }

    /// Every row the guard let out, as ActionChunk.msg; `None` when it let nothing out.
    pub fn chunk_msg(&self) -> Option<msgs::ActionChunk> {
        let dim = self.published.first()?.len();
        Some(msgs::ActionChunk {
            header: self.source.header(),
            chunk_size: self.published.len() as u32,
            action_dim: dim as u32,
            actions: self.published.iter().flatten().copied().collect(),
            margin: self.report.margin,
            step: self.report.step,
            episode: self.report.episode,
        })
    }

    /// The step as CacheDiagnostics.msg, whole: with the serving node's state, or (replay,
    /// the simulator) none: no frames dropped, the step's own refusal as its error.
    pub fn diagnostics_msg(&self, node: Option<&NodeState>) -> msgs::CacheDiagnostics {
        let sat = |n: usize| u32::try_from(n).unwrap_or(u32::MAX);
        let s = &self.report;
        let own_error = || {
            self.refusal
                .as_ref()
                .map(ToString::to_string)
                .unwrap_or_default()
        };
        msgs::CacheDiagnostics {
            header: self.source.header(),
            step: s.step,
            episode: s.episode,
            mode: s.mode.as_str().to_string(),
            margin: s.margin,
            margin_threshold: s.margin_threshold,
            gate_fired: s.gate_fired,
            recomputed: s.recomputed,
            cache_state: s.cache_state.as_str().to_string(),
            static_patches: sat(s.static_patches),
            task_relevant_patches: sat(s.task_relevant_patches),
            reused_patches: sat(s.reused_patches),
            layer_reuse: s.layer_reuse.clone(),
            tflops: s.tflops,
            tflops_full: s.tflops_full,
            latency_ms: s.latency_ms.total as f32,
            dropped_frames: node.map_or(0, |n| sat(n.dropped_frames)),
            rejected_frames: node.map_or(0, |n| sat(n.rejected_frames)),
            last_error: node.map_or_else(own_error, |n| n.last_error.clone()),
            commands_enabled: node.is_none_or(|n| n.commands_enabled),
            limited_values: sat(self.clipped),
            reused_age_histogram: s.reused_age_histogram.clone(),
            batch_size: sat(s.batch_size),
            queue_ms: s.latency_ms.queue as f32,
        }
    }
}
