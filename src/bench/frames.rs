//! What each image pipeline costs per frame, at the sizes cameras publish: the median of
//! repeated runs on synthetic tabletop frames, one table row per pipeline, crop and size.

use std::time::Instant;

use anyhow::Result;
use serde::Serialize;

use crate::preprocess::{prepare_frame, ImagePipeline, Preprocessing};
use crate::synthetic::SyntheticEpisode;

/// The frame sizes timed: already the model's, LIBERO's render, a VGA camera.
pub const SIZES: [(u32, u32); 3] = [(224, 224), (256, 256), (640, 480)];

#[derive(Debug, Clone, Serialize)]
pub struct FrameCost {
    pub pipeline: ImagePipeline,
    pub center_crop: bool,
    pub width: u32,
    pub height: u32,
    /// Median over the runs, in milliseconds.
    pub median_ms: f64,
}

/// Times every pipeline x crop x size `runs` times (each run on the episode's next frame).
pub fn run(runs: usize, model_size: u32) -> Result<Vec<FrameCost>> {
    let mut costs = Vec::new();
    for (width, height) in SIZES {
        let episode = SyntheticEpisode::new(width, height, runs, 7);
        let frames: Vec<_> = (0..runs).map(|t| episode.frame(t)).collect();
        for pipeline in [ImagePipeline::HfProcessor, ImagePipeline::TfEval] {
            for center_crop in [false, true] {
                let preprocessing = Preprocessing {
                    pipeline,
                    center_crop,
                };
                let mut times = Vec::with_capacity(runs);
                for frame in &frames {
                    let start = Instant::now();
                    std::hint::black_box(prepare_frame(frame, model_size, preprocessing)?);
                    times.push(start.elapsed().as_secs_f64() * 1e3);
                }
                times.sort_by(f64::total_cmp);
                costs.push(FrameCost {
                    pipeline,
                    center_crop,
                    width,
                    height,
                    median_ms: times[times.len() / 2],
                });
            }
        }
    }
    Ok(costs)
}

/// One markdown row per measurement.
pub fn markdown(costs: &[FrameCost]) -> String {
    let mut out = String::from(
        "| pipeline | center crop | frame | ms / frame (median) |\n|---|---|---|---|\n",
    );
    for c in costs {
        out += &format!(
            "| {} | {} | {}x{} | {:.3} |\n",
            c.pipeline.as_str(),
            if c.center_crop { "yes" } else { "no" },
            c.width,
            c.height,
            c.median_ms
        );
    }
    out
}
