//! What a finished step sends: the chunk, the action with its commands, the diagnostics
//! and, while someone watches, the cache overlay (after the rest, off the control path).

use std::sync::Arc;
use std::time::Instant;

use super::{Outputs, Worker};
use crate::msgs;
use crate::node::overlay::{CacheOverlay, PreparedFrames};
use crate::node::shared::lock;
use crate::runtime::{NodeState, StepRecord};

impl<O: Outputs> Worker<O> {
    /// The chunk message, and row `first` (when given) as the action sent now.
    pub(super) fn publish_chunk(&mut self, record: &StepRecord, first: Option<usize>) {
        if let Some(chunk) = record.chunk_msg() {
            if let Err(e) = self.outputs.chunk(chunk) {
                tracing::warn!("cannot publish the action chunk: {e}");
            }
        }
        if let Some(action) = first.and_then(|row| record.action_msg(row)) {
            self.ticks += 1;
            self.publish_action(action, None);
        }
    }

    /// The Action, and beside it every command configured; `covers`: the seconds until the
    /// next command on the control clock (frame-driven: the frame interval, measured).
    pub(super) fn publish_action(&mut self, action: msgs::Action, covers: Option<f64>) {
        let settings = Arc::clone(&self.settings);
        let ee_pose = self.shared.ee_pose().ok().flatten();
        let now = self.now();
        let goal_sent = self.commander.send(
            &self.outputs,
            &settings,
            &action,
            covers,
            ee_pose.as_ref(),
            now,
        );
        if let Err(e) = self.outputs.action(action) {
            tracing::warn!("cannot publish the action: {e}");
        }
        let mut status = lock(&self.shared.status);
        status.counters.actions_published += 1;
        status.counters.gripper_goals += u64::from(goal_sent);
        status.command_rate.sent(Instant::now());
    }

    pub(super) fn publish_diagnostics(&self, record: &StepRecord, commands_enabled: bool) {
        let mut status = lock(&self.shared.status);
        let node = NodeState {
            dropped_frames: status.counters.frames_dropped as usize,
            rejected_frames: status.counters.frames_rejected as usize,
            last_error: status.last_error.clone(),
            commands_enabled,
        };
        let diagnostics = record.diagnostics_msg(Some(&node));
        status.last_step = Some(diagnostics.clone());
        drop(status);
        if let Err(e) = self.outputs.diagnostics(diagnostics) {
            tracing::warn!("cannot publish cache diagnostics: {e}");
        }
    }

    /// The step's overlay to the overlay thread (it draws and publishes it).
    pub(super) fn publish_overlay(&mut self, record: &StepRecord, frames: Option<PreparedFrames>) {
        let gating_margin = self.margins.gating(&record.report);
        let Some(frames) = frames else { return };
        let overlay = CacheOverlay {
            frames,
            report: record.report.clone(),
            gating_margin,
            header: record.source.header(),
            scale: self.settings.overlay_scale,
        };
        match self.outputs.overlay(overlay) {
            Ok(sent) => lock(&self.shared.status).counters.overlays_published += u64::from(sent),
            Err(e) => tracing::warn!("cannot publish the cache overlay: {e}"),
        }
    }
}
