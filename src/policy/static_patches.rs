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

#[cfg(test)]
mod tests {
    use super::*;

    fn textured(seed: u8) -> RgbImage {
        RgbImage::from_fn(56, 56, |x, y| {
            image::Rgb([(x * 4) as u8 ^ seed, (y * 4) as u8, 128])
        })
    }

    #[test]
    fn changed_patches_are_not_static_and_order_is_most_similar_first() {
        let previous = textured(0);
        let mut current = previous.clone();
        // Brighten patch (1, 2) a lot and patch (3, 3) a little.
        for (x, y, px) in current.enumerate_pixels_mut() {
            if (14..28).contains(&x) && (28..42).contains(&y) {
                px[0] = 255 - px[0];
            }
            if x >= 42 && y >= 42 {
                px[2] = 129;
            }
        }
        let sims = patch_similarities(&previous, &current, 14);
        assert_eq!(sims.len(), 16);
        let statics = static_patches(&previous, &current, 14, 0.996, 16);
        let ids: Vec<usize> = statics.iter().map(|p| p.index).collect();
        assert!(!ids.contains(&(2 * 4 + 1)));
        assert!(
            ids.contains(&15),
            "a slight change stays above the threshold"
        );
        assert_eq!(
            *ids.last().unwrap(),
            15,
            "the least similar static patch comes last"
        );
        assert_eq!(static_patches(&previous, &current, 14, 0.996, 3).len(), 3);
    }
}
