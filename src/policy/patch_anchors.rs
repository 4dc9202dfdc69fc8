//! What each image patch's keys and values in the store were computed from: its anchor, the
//! pixels of the frame at which the patch was last computed at every layer, and its age, the
//! steps since. A patch reused at some layers and computed at others keeps its anchor: its
//! oldest K/V still date from it, and a drift is measured against the oldest.

use image::RgbImage;

#[derive(Debug, Clone)]
pub struct PatchAnchors {
    /// Per image: each patch's block from its anchor frame.
    frames: Vec<RgbImage>,
    /// Per image and patch (row-major in the grid): steps reused in a row.
    ages: Vec<Vec<u32>>,
    patch: usize,
}

fn grid(frame: &RgbImage, patch: usize) -> (usize, usize) {
    let (w, h) = frame.dimensions();
    (w as usize / patch, h as usize / patch)
}

/// Copies patch `index` of `from` into `to`.
fn copy_patch(from: &RgbImage, to: &mut RgbImage, index: usize, patch: usize) {
    let (gw, _) = grid(from, patch);
    let (gx, gy) = (index % gw, index / gw);
    let stride = from.width() as usize * 3;
    let (src, dst) = (from.as_raw(), &mut **to);
    for y in gy * patch..(gy + 1) * patch {
        let start = y * stride + gx * patch * 3;
        let row = start..start + patch * 3;
        dst[row.clone()].copy_from_slice(&src[row]);
    }
}

impl PatchAnchors {
    /// Every patch computed from `frames` now.
    pub fn fresh(frames: &[RgbImage], patch: usize) -> Self {
        let ages = frames
            .iter()
            .map(|f| {
                let (gw, gh) = grid(f, patch);
                vec![0; gw * gh]
            })
            .collect();
        Self {
            frames: frames.to_vec(),
            ages,
            patch,
        }
    }

    /// After a step that reused `reused[image]` (patch indices, at one layer or more): those
    /// age by one step; every other patch was computed from `frames`, its anchor now.
    pub fn advance(mut self, frames: &[RgbImage], reused: &[Vec<usize>]) -> Self {
        let same_shape = self.frames.len() == frames.len()
            && self
                .frames
                .iter()
                .zip(frames)
                .all(|(a, b)| a.dimensions() == b.dimensions());
        if !same_shape {
            return Self::fresh(frames, self.patch);
        }
        for (image, frame) in frames.iter().enumerate() {
            let (ages, anchor) = (&mut self.ages[image], &mut self.frames[image]);
            let mut was_reused = vec![false; ages.len()];
            for &index in &reused[image] {
                was_reused[index] = true;
            }
            for (index, age) in ages.iter_mut().enumerate() {
                if was_reused[index] {
                    *age += 1;
                } else {
                    *age = 0;
                    copy_patch(frame, anchor, index, self.patch);
                }
            }
        }
        self
    }

    /// Image `image` as its patches' K/V were computed from.
    pub fn frame(&self, image: usize) -> &RgbImage {
        &self.frames[image]
    }

    /// Steps each patch of image `image` has been reused in a row.
    pub fn ages(&self, image: usize) -> &[u32] {
        &self.ages[image]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(value: u8) -> RgbImage {
        RgbImage::from_pixel(28, 28, image::Rgb([value, value, value]))
    }

    #[test]
    fn reused_patches_keep_their_anchor_and_age_the_others_take_the_new_frame() {
        let anchors = PatchAnchors::fresh(&[flat(10)], 14);
        assert_eq!(anchors.ages(0), &[0, 0, 0, 0]);
        let anchors = anchors.advance(&[flat(20)], &[vec![1, 3]]);
        assert_eq!(anchors.ages(0), &[0, 1, 0, 1]);
        let anchors = anchors.advance(&[flat(30)], &[vec![3]]);
        assert_eq!(anchors.ages(0), &[0, 0, 0, 2]);
        let anchor = anchors.frame(0);
        // Patch 3 (bottom right) still shows the first frame; patch 1 the third.
        assert_eq!(anchor.get_pixel(20, 20)[0], 10);
        assert_eq!(anchor.get_pixel(20, 5)[0], 30);
        assert_eq!(anchor.get_pixel(5, 20)[0], 30);
    }

    #[test]
    fn a_new_frame_size_starts_fresh() {
        let anchors = PatchAnchors::fresh(&[flat(10)], 14).advance(&[flat(20)], &[vec![0]]);
        let resized = RgbImage::from_pixel(42, 28, image::Rgb([5, 5, 5]));
        let anchors = anchors.advance(&[resized], &[vec![0]]);
        assert_eq!(anchors.ages(0), &[0; 6]);
    }
}
