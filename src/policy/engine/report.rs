//! The step report: what a pass decided, decoded and cost, as [`StepReport`].

use image::RgbImage;

use super::{Decoded, Engine, Pass, SequenceLayout};
use crate::policy::step_report::{reuse_age_histogram, Latency, StepReport};

impl Engine {
    /// The last step's frames as the towers saw them (after the pipeline's resize and
    /// crop, at the tower's input size; OFT: third-person, then wrist), without a copy:
    /// what an overlay draws on. None before a step, or after one that failed.
    pub fn prepared_frames(&self) -> Option<&[RgbImage]> {
        let previous = self.episode.as_ref().and_then(|e| e.previous.as_ref());
        previous
            .map(|p| p.frames.as_slice())
            .or(self.last_frames.as_deref())
    }

    /// Verify mode's report: the full pass's, costing the cached pass too (all of it but the
    /// vision towers and projector, whose output both passes share).
    pub(super) fn add_verified_pass(
        &self,
        report: &mut StepReport,
        first: &Pass,
        layout: &SequenceLayout,
    ) {
        let computed: Vec<usize> = first.layer_positions.iter().map(Vec::len).collect();
        let (logit_rows, decode_steps) = self.logit_rows_and_decode_steps(layout, &first.decoded);
        report.recomputed = true;
        report.tflops += self.cost.paper_tflops(&computed);
        report.tflops_complete +=
            self.cost
                .complete_tflops(&computed, layout.len, logit_rows, decode_steps)
                - self.cost.vision_tflops();
    }

    /// OpenVLA decodes all but its first token one by one; OFT reads its chunk from one pass.
    fn logit_rows_and_decode_steps(
        &self,
        layout: &SequenceLayout,
        decoded: &Decoded,
    ) -> (usize, usize) {
        if layout.action_rows > 0 {
            (layout.action_rows, 0)
        } else {
            (1, decoded.token_ids.len() - 1)
        }
    }

    pub(super) fn report(&self, pass: &Pass, layout: &SequenceLayout, theta: f32) -> StepReport {
        let (plan, layer_positions, decoded) = (&pass.plan, &pass.layer_positions, &pass.decoded);
        let depth = layer_positions.len();
        let computed: Vec<usize> = layer_positions.iter().map(Vec::len).collect();
        let full = vec![layout.len; depth];
        let (logit_rows, decode_steps) = self.logit_rows_and_decode_steps(layout, decoded);
        let action_chunk = match &decoded.regressed {
            Some(rows) => rows
                .iter()
                .map(|r| self.decoder.unnormalize(r.iter().map(|&a| a as f64)))
                .collect(),
            None => decoded
                .token_ids
                .chunks(self.decoder.action_dim())
                .map(|tokens| self.decoder.decode(tokens))
                .collect::<Vec<_>>(),
        };
        let total_patches = (layout.images * layout.patches_per_image) as f32;
        let ep = self.episode.as_ref();
        StepReport {
            episode: ep.map_or(0, |e| e.index),
            step: ep.map_or(0, |e| e.step),
            action: action_chunk.first().cloned().unwrap_or_default(),
            action_chunk,
            token_ids: decoded.token_ids.clone(),
            margin: pass.margin,
            token_margins: decoded.token_margins.clone(),
            margin_threshold: theta,
            mode: self.cache.mode,
            gate_fired: plan.gate_fired,
            scene_signal: plan.scene_signal,
            reused_age_histogram: reuse_age_histogram(&plan.reused_ages),
            recomputed: false,
            cache_state: plan.cache_state,
            static_patches: plan.static_patches,
            task_relevant_patches: plan.task_relevant_patches,
            reused_patches: plan.reused.len(),
            reused_patch_ids: plan
                .reused
                .iter()
                .filter_map(|&p| layout.patch_of(p))
                .map(|(image, patch)| image * layout.patches_per_image + patch)
                .collect(),
            reused_patch_ages: plan.reused_ages.clone(),
            task_relevant_patch_ids: plan.task_relevant.clone(),
            layer_reuse: plan
                .dropped
                .iter()
                .map(|d| d.len() as f32 / total_patches)
                .collect(),
            tflops: self.cost.paper_tflops(&computed),
            tflops_full: self.cost.paper_tflops(&full),
            tflops_complete: self.cost.complete_tflops(
                &computed,
                layout.len,
                logit_rows,
                decode_steps,
            ),
            tflops_complete_full: self.cost.complete_tflops(
                &full,
                layout.len,
                logit_rows,
                decode_steps,
            ),
            latency_ms: Latency::default(),
            batch_size: 1,
        }
    }
}
