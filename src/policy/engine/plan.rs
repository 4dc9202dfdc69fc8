//! The reuse decision of one step: the margin gate (at the θ_m in force), then VLA-Cache's stages 1 and 2 per
//! image (static patches, less the task-relevant ones) and stage 3's layer schedule.

use image::RgbImage;

use super::{Engine, PreviousStep, SequenceLayout};
use crate::policy::gate::MarginGate;
use crate::policy::layer_schedule::dropped_per_layer;
use crate::policy::scene_gate::{ReusedPatches, SceneGate};
use crate::policy::static_patches::{patch_similarities, static_patches, StaticPatch};
use crate::policy::task_relevance::task_relevant_patches;
use crate::policy::{CacheMode, CacheState, StaticReference};

/// The reuse decision for one step.
#[derive(Clone)]
pub(super) struct Plan {
    pub cache_state: CacheState,
    pub gate_fired: bool,
    /// The scene gate's signal, when it is on and was asked.
    pub scene_signal: Option<f32>,
    /// Positions (ascending) reused at one layer or more: the longest dropped set, which
    /// holds every other (they are prefixes of one set).
    pub reused: Vec<usize>,
    /// Their runs of reuse, this step included.
    pub reused_ages: Vec<u32>,
    pub static_patches: usize,
    pub task_relevant_patches: usize,
    /// Stage 2's task-relevant patches, row-major over the images (as the report's ids).
    pub task_relevant: Vec<usize>,
    /// Positions (ascending) not computed at each layer.
    pub dropped: Vec<Vec<usize>>,
}

impl Engine {
    pub(super) fn full_plan(&self, cache_state: CacheState, gate_fired: bool) -> Plan {
        let depth = self.model.config.text_config.num_hidden_layers;
        Plan {
            cache_state,
            gate_fired,
            scene_signal: None,
            reused: Vec::new(),
            reused_ages: Vec::new(),
            static_patches: 0,
            task_relevant_patches: 0,
            task_relevant: Vec::new(),
            dropped: vec![Vec::new(); depth],
        }
    }

    /// Stages 1-3 and the gate; stages 1 and 2 run per image.
    pub(super) fn plan(
        &self,
        frames: &[RgbImage],
        previous: Option<&PreviousStep>,
        layout: &SequenceLayout,
        theta: f32,
    ) -> Plan {
        let previous = match (self.cache.mode, previous) {
            (CacheMode::Full, _) => return self.full_plan(CacheState::Disabled, false),
            (_, None) => return self.full_plan(CacheState::Cold, false),
            (mode, Some(prev)) => {
                let gate = MarginGate { threshold: theta };
                if mode == CacheMode::Gated && gate.fires(prev.margin) {
                    return self.full_plan(CacheState::Invalidated, true);
                }
                prev
            }
        };
        let mut statics = 0;
        let (mut reusable, mut task_relevant) = (Vec::new(), Vec::new());
        for (image, frame) in frames.iter().enumerate() {
            let static_ids = self.static_patches_of(previous, image, frame);
            let relevant_ids =
                task_relevant_patches(&previous.relevance[image], self.cache.task_relevant_patches);
            statics += static_ids.len();
            let first = image * layout.patches_per_image;
            task_relevant.extend(relevant_ids.iter().map(|&p| first + p));
            reusable.extend(
                static_ids
                    .iter()
                    .filter(|p| !relevant_ids.contains(&p.index))
                    .map(|p| layout.patch_position(image, p.index)),
            );
        }
        reusable.sort_unstable();
        let depth = self.model.config.text_config.num_hidden_layers;
        let counts = dropped_per_layer(&previous.reuse, &self.reuse_layers, reusable.len(), depth);
        // Prefixes of the ascending reusable set: every layer's dropped set is ascending.
        let dropped: Vec<Vec<usize>> = counts.iter().map(|&k| reusable[..k].to_vec()).collect();
        let reused = reusable[..counts.iter().copied().max().unwrap_or(0)].to_vec();
        let scene_signal = self.scene_signal(frames, previous, layout, &reused);
        if scene_signal.is_some_and(|s| s > self.cache.scene_gate_threshold) {
            return Plan {
                scene_signal,
                ..self.full_plan(CacheState::Invalidated, true)
            };
        }
        let reused_ages = reused
            .iter()
            .filter_map(|&p| layout.patch_of(p))
            .map(|(image, patch)| previous.anchors.ages(image)[patch] + 1)
            .collect();
        Plan {
            cache_state: CacheState::Reused,
            gate_fired: false,
            scene_signal,
            reused,
            reused_ages,
            static_patches: statics,
            task_relevant_patches: task_relevant.len(),
            task_relevant,
            dropped,
        }
    }
}

impl Engine {
    /// The scene gate's signal over the patches the step would reuse (sequence positions),
    /// in gated mode.
    fn scene_signal(
        &self,
        frames: &[RgbImage],
        previous: &PreviousStep,
        layout: &SequenceLayout,
        reused: &[usize],
    ) -> Option<f32> {
        if self.cache.mode != CacheMode::Gated || self.cache.scene_gate == SceneGate::Off {
            return None;
        }
        let mut patches = vec![Vec::new(); frames.len()];
        for (image, patch) in reused.iter().filter_map(|&p| layout.patch_of(p)) {
            patches[image].push(patch);
        }
        let similarities: Vec<Vec<f32>> = frames
            .iter()
            .enumerate()
            .map(|(image, frame)| {
                patch_similarities(
                    previous.anchors.frame(image),
                    frame,
                    self.model.patch_size(),
                )
            })
            .collect();
        let images: Vec<ReusedPatches> = (0..frames.len())
            .map(|image| ReusedPatches {
                patches: &patches[image],
                anchor_similarity: &similarities[image],
                relevance: &previous.relevance[image],
            })
            .collect();
        self.cache.scene_gate.signal(&images)
    }

    /// Stage 1 on image `image`: its patches like enough to the reference, less those
    /// reused `max_reuse_age` steps in a row already, most similar first, at most
    /// `max_reused_patches`.
    fn static_patches_of(
        &self,
        previous: &PreviousStep,
        image: usize,
        frame: &RgbImage,
    ) -> Vec<StaticPatch> {
        let reference = match self.cache.static_reference {
            StaticReference::Previous => &previous.frames[image],
            StaticReference::Anchor => previous.anchors.frame(image),
        };
        let ages = previous.anchors.ages(image);
        let max_age = self.cache.max_reuse_age;
        let young = |p: &StaticPatch| max_age == 0 || (ages[p.index] as usize) < max_age;
        static_patches(
            reference,
            frame,
            self.model.patch_size(),
            self.cache.similarity_threshold,
            usize::MAX,
        )
        .into_iter()
        .filter(young)
        .take(self.cache.max_reused_patches)
        .collect()
    }
}

/// Positions computed at each layer: the sequence minus that layer's dropped patches.
pub(super) fn layer_positions(plan: &Plan, len: usize) -> Vec<Vec<u32>> {
    plan.dropped
        .iter()
        .map(|dropped| {
            (0..len as u32)
                .filter(|&p| dropped.binary_search(&(p as usize)).is_err())
                .collect()
        })
        .collect()
}
