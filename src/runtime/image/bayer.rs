//! 8-bit Bayer mosaics -> RGB by bilinear interpolation, as cv_bridge and image_proc's
//! `debayer` (its default, `debayer: 0`) convert them: OpenCV's `COLOR_Bayer**2RGB`.
//! Inside, each pixel takes its own colour from its site, a colour its row or column
//! neighbours carry from their mean (rounded half up), and a colour only its diagonal or
//! cross neighbours carry from the mean of those four. The outermost rows and columns,
//! which lack neighbours, copy their inner neighbour, as OpenCV fills them.

/// The colour of the top-left 2x2 of the mosaic, in ROS's names (`bayer_rggb8`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pattern {
    Rggb,
    Bggr,
    Gbrg,
    Grbg,
}

const R: usize = 0;
const G: usize = 1;
const B: usize = 2;

impl Pattern {
    /// The colour sampled at (x, y).
    fn site(self, x: usize, y: usize) -> usize {
        let quad = match self {
            Pattern::Rggb => [R, G, G, B],
            Pattern::Bggr => [B, G, G, R],
            Pattern::Gbrg => [G, B, R, G],
            Pattern::Grbg => [G, R, B, G],
        };
        quad[(y % 2) * 2 + x % 2]
    }
}

/// Demosaics a `width` x `height` mosaic (rows `step` bytes apart) into packed RGB; both
/// sides are at least 3.
pub fn demosaic(
    data: &[u8],
    width: usize,
    height: usize,
    step: usize,
    pattern: Pattern,
) -> Vec<u8> {
    let at = |x: usize, y: usize| data[y * step + x] as u32;
    let mut out = vec![0u8; 3 * width * height];
    for y in 1..height - 1 {
        for x in 1..width - 1 {
            let px = &mut out[3 * (y * width + x)..][..3];
            let own = pattern.site(x, y);
            px[own] = at(x, y) as u8;
            let horizontal = (at(x - 1, y) + at(x + 1, y) + 1) >> 1;
            let vertical = (at(x, y - 1) + at(x, y + 1) + 1) >> 1;
            if own == G {
                px[pattern.site(x + 1, y)] = horizontal as u8;
                px[pattern.site(x, y + 1)] = vertical as u8;
            } else {
                let cross = at(x - 1, y) + at(x + 1, y) + at(x, y - 1) + at(x, y + 1);
                let diagonal =
                    at(x - 1, y - 1) + at(x + 1, y - 1) + at(x - 1, y + 1) + at(x + 1, y + 1);
                px[G] = ((cross + 2) >> 2) as u8;
                px[pattern.site(x + 1, y + 1)] = ((diagonal + 2) >> 2) as u8;
            }
        }
        let row = &mut out[3 * y * width..][..3 * width];
        row.copy_within(3..6, 0);
        row.copy_within(3 * (width - 2)..3 * (width - 1), 3 * (width - 1));
    }
    let row = 3 * width;
    out.copy_within(row..2 * row, 0);
    out.copy_within((height - 2) * row..(height - 1) * row, (height - 1) * row);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The mosaic a camera with `pattern` takes of a scene of one colour.
    fn mosaic(rgb: [u8; 3], width: usize, height: usize, pattern: Pattern) -> Vec<u8> {
        (0..height)
            .flat_map(|y| (0..width).map(move |x| rgb[pattern.site(x, y)]))
            .collect()
    }

    #[test]
    fn a_flat_scene_comes_back_in_its_colour_for_every_pattern() {
        for pattern in [Pattern::Rggb, Pattern::Bggr, Pattern::Gbrg, Pattern::Grbg] {
            let data = mosaic([200, 90, 30], 7, 5, pattern);
            let out = demosaic(&data, 7, 5, 7, pattern);
            assert!(
                out.chunks_exact(3).all(|p| p == [200, 90, 30]),
                "{pattern:?}: {out:?}"
            );
        }
    }

    #[test]
    fn row_padding_is_skipped() {
        let mut data = Vec::new();
        for row in mosaic([10, 20, 30], 4, 4, Pattern::Grbg).chunks(4) {
            data.extend_from_slice(row);
            data.extend_from_slice(&[255, 255]);
        }
        let out = demosaic(&data, 4, 4, 6, Pattern::Grbg);
        assert!(out.chunks_exact(3).all(|p| p == [10, 20, 30]));
    }
}
