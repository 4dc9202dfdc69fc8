//! PIL's `Image.resize(size, BICUBIC)` for RGB, reproduced to the bit (Pillow's Resample.c):
//! a bicubic kernel (a = -0.5) widened by the scale when downsampling, coefficients in f64
//! rounded to 22-bit fixed point, a horizontal pass to uint8 over the rows the vertical
//! pass needs, then the vertical pass, each sum rounded half up and clipped.

use image::RgbImage;

const PRECISION_BITS: u32 = 32 - 8 - 2;
const SUPPORT: f64 = 2.0;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// The inputs one output row or column reads, from `start`, with fixed-point weights.
struct Window {
    start: usize,
    weights: Vec<i32>,
}

/// `precompute_coeffs` + `normalize_coeffs_8bpc` for the whole input extent.
fn windows(input_size: usize, output_size: usize) -> Vec<Window> {
    let scale = input_size as f64 / output_size as f64;
    let filter_scale = scale.max(1.0);
    let support = SUPPORT * filter_scale;
    let one = (1i64 << PRECISION_BITS) as f64;
    (0..output_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) cast truncates toward zero.
            let start = ((center - support + 0.5) as i64).max(0) as usize;
            let end = ((center + support + 0.5) as i64).min(input_size as i64) as usize;
            let raw: Vec<f64> = (start..end)
                .map(|x| bicubic((x as f64 - center + 0.5) / filter_scale))
                .collect();
            let total: f64 = raw.iter().sum();
            let weights = raw
                .iter()
                .map(|&w| {
                    let w = if total != 0.0 { w / total } else { w };
                    if w < 0.0 {
                        (-0.5 + w * one) as i32
                    } else {
                        (0.5 + w * one) as i32
                    }
                })
                .collect();
            Window { start, weights }
        })
        .collect()
}

/// A fixed-point sum back to uint8: `clip8`.
fn clip8(sum: i32) -> u8 {
    (sum >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes `frame` to `width` x `height` as Pillow does.
pub fn resize_bicubic(frame: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (in_w, in_h) = (frame.width() as usize, frame.height() as usize);
    let (out_w, out_h) = (width as usize, height as usize);
    let src = frame.as_raw();
    let rows = windows(in_h, out_h);
    // Pillow skips a pass whose size does not change.
    let horizontal = if in_w != out_w {
        let cols = windows(in_w, out_w);
        let first = rows.first().map_or(0, |w| w.start);
        let last = rows.last().map_or(0, |w| w.start + w.weights.len());
        let mut out = vec![0u8; 3 * out_w * in_h];
        for y in first..last {
            let in_row = &src[3 * in_w * y..][..3 * in_w];
            let out_row = &mut out[3 * out_w * y..][..3 * out_w];
            for (window, px) in cols.iter().zip(out_row.chunks_exact_mut(3)) {
                let mut sums = [1i32 << (PRECISION_BITS - 1); 3];
                for (i, &k) in window.weights.iter().enumerate() {
                    let at = 3 * (window.start + i);
                    for c in 0..3 {
                        sums[c] += in_row[at + c] as i32 * k;
                    }
                }
                px.copy_from_slice(&sums.map(clip8));
            }
        }
        Some(out)
    } else {
        None
    };
    let across = horizontal.as_deref().unwrap_or(src);
    if in_h == out_h {
        return RgbImage::from_raw(width, height, across.to_vec()).expect("3 bytes a pixel");
    }
    // The same sums as Pillow's, accumulated a whole row at a time (integer adds commute).
    let row_len = 3 * out_w;
    let mut out = vec![0u8; row_len * out_h];
    let mut sums = vec![0i32; row_len];
    for (window, out_row) in rows.iter().zip(out.chunks_exact_mut(row_len)) {
        sums.fill(1 << (PRECISION_BITS - 1));
        for (i, &k) in window.weights.iter().enumerate() {
            let in_row = &across[(window.start + i) * row_len..][..row_len];
            for (sum, &v) in sums.iter_mut().zip(in_row) {
                *sum += v as i32 * k;
            }
        }
        for (value, &sum) in out_row.iter_mut().zip(&sums) {
            *value = clip8(sum);
        }
    }
    RgbImage::from_raw(width, height, out).expect("3 bytes a pixel")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for (inp, out) in [(256, 224), (640, 224), (480, 224), (100, 224)] {
            for w in windows(inp, out) {
                let total: i32 = w.weights.iter().sum();
                assert!(
                    (total - (1 << PRECISION_BITS)).abs() <= 4,
                    "{inp} -> {out}: {total}"
                );
            }
        }
    }

    #[test]
    fn a_flat_frame_stays_flat() {
        let img = RgbImage::from_pixel(320, 240, image::Rgb([3, 128, 254]));
        let out = resize_bicubic(&img, 224, 224);
        assert!(out.pixels().all(|p| p.0 == [3, 128, 254]));
    }
}
