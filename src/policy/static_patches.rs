//! Stage 1: static patches, from the cosine similarity of co-located patches in consecutive
//! preprocessed frames.

use image::RgbImage;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StaticPatch {
    /// Row-major patch index in the grid.
    pub index: usize,
    pub similarity: f32,
}

/// Cosine similarity (with +1e-8 in the denominator) of every `patch` x `patch` RGB block.
pub fn patch_similarities(previous: &RgbImage, current: &RgbImage, patch: usize) -> Vec<f32> {
    let (w, h) = current.dimensions();
    let (gw, gh) = (w as usize / patch, h as usize / patch);
    let (prev, cur) = (previous.as_raw(), current.as_raw());
    let stride = w as usize * 3;
    let mut sims = Vec::with_capacity(gw * gh);
    for gy in 0..gh {
        for gx in 0..gw {
            let (mut dot, mut n1, mut n2) = (0f32, 0f32, 0f32);
            for y in gy * patch..(gy + 1) * patch {
                let start = y * stride + gx * patch * 3;
                let row = start..start + patch * 3;
                for (&a, &b) in prev[row.clone()].iter().zip(&cur[row]) {
                    let (a, b) = (a as f32, b as f32);
                    dot += a * b;
                    n1 += a * a;
                    n2 += b * b;
                }
            }
            sims.push(dot / (n1.sqrt() * n2.sqrt() + 1e-8));
        }
    }
    sims
}

/// Patches with similarity >= `threshold`, most similar first (ties by index), at most `max`.
pub fn static_patches(
    previous: &RgbImage,
    current: &RgbImage,
    patch: usize,
    threshold: f32,
    max: usize,
) -> Vec<StaticPatch> {
    if previous.dimensions() != current.dimensions() {
        return Vec::new();
    }
    let mut patches: Vec<StaticPatch> = patch_similarities(previous, current, patch)
        .into_iter()
        .enumerate()
        .filter(|&(_, s)| s >= threshold)
        .map(|(index, similarity)| StaticPatch { index, similarity })
        .collect();
    patches.sort_by(|a, b| b.similarity.total_cmp(&a.similarity));
    patches.truncate(max);
    patches
}
