//! TensorFlow's image kernels that the LIBERO evaluation scripts run, reproduced to the float
//! operation: `tf.image.resize(method="lanczos3", antialias=True)` (the ScaleAndTranslate
//! kernel) and `tf.image.crop_and_resize` (bilinear), with `convert_image_dtype`'s scalings.
//! Every step computes in f32 in TensorFlow's order, so the pixels come out as TF's do.

use image::RgbImage;

/// `tf.image.convert_image_dtype(uint8 -> float32)`: a cast, then `* (1 / 255)`.
const U8_TO_UNIT: f32 = (1.0f64 / 255.0) as f32;
/// `convert_image_dtype(float32 -> uint8)` scales by `max + 0.5`, then truncates.
const UNIT_TO_U8: f32 = 255.5;

/// The resampling window of one output row or column: `weights[i]` applies to input
/// `start + i`.
struct Span {
    start: usize,
    weights: Vec<f32>,
}

/// TensorFlow's `LanczosKernelFunc` with radius 3.
fn lanczos3(x: f32) -> f32 {
    // TF's `constexpr float kPI = 3.14159265359` rounds to this f32.
    const PI: f32 = std::f32::consts::PI;
    const RADIUS: f32 = 3.0;
    let x = x.abs();
    if x > RADIUS {
        return 0.0;
    }
    if x <= 1e-3 {
        return 1.0;
    }
    RADIUS * (PI * x).sin() * (PI * x / RADIUS).sin() / (PI * PI * x * x)
}

/// `ComputeSpansCore` for an antialiased lanczos3 resize with no translation.
fn lanczos3_spans(output_size: usize, input_size: usize) -> Vec<Span> {
    // tf.image.resize: scale = float32(new) / float32(old); the kernel inverts it in double.
    let scale = output_size as f32 / input_size as f32;
    let inv_scale = (1.0f64 / scale as f64) as f32;
    let kernel_scale = inv_scale.max(1.0);
    let one_over_kernel_scale = 1.0f32 / kernel_scale;
    let reach = 3.0f32 * kernel_scale;
    let last = input_size as i64 - 1;
    (0..output_size)
        .map(|x| {
            let sample = (x as f32 + 0.5) * inv_scale;
            if sample < 0.0 || sample > input_size as f32 {
                return Span {
                    start: 0,
                    weights: Vec::new(),
                };
            }
            let start = ((sample - reach - 0.5).ceil() as i64).clamp(0, last);
            let end = ((sample + reach - 0.5).floor() as i64).clamp(0, last) + 1;
            let mut weights: Vec<f32> = (start..end)
                .map(|source| {
                    let position = source as f32 + 0.5 - sample;
                    lanczos3((position * one_over_kernel_scale).abs())
                })
                .collect();
            let total: f32 = weights.iter().fold(0.0, |sum, w| sum + w);
            if total.abs() >= 1000.0 * f32::MIN_POSITIVE {
                let one_over_total = 1.0f32 / total;
                weights.iter_mut().for_each(|w| *w *= one_over_total);
            } else {
                weights.iter_mut().for_each(|w| *w = 0.0);
            }
            Span {
                start: start as usize,
                weights,
            }
        })
        .collect()
}

/// `tf.cast(tf.clip_by_value(tf.round(x), 0, 255), tf.uint8)`; `tf.round` rounds half to even.
fn round_to_u8(x: f32) -> u8 {
    x.round_ties_even().clamp(0.0, 255.0) as u8
}

/// `tf.image.resize(image, (height, width), method="lanczos3", antialias=True)`, then round,
/// clip and cast to uint8, as `resize_image_for_policy` does.
pub fn resize_lanczos3(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (in_w, in_h) = (image.width() as usize, image.height() as usize);
    let (out_w, out_h) = (width as usize, height as usize);
    let rows = lanczos3_spans(out_h, in_h);
    let cols = lanczos3_spans(out_w, in_w);
    let src = image.as_raw();
    // GatherRows: the vertical pass first, into floats, input row by input row.
    let row_len = 3 * in_w;
    let mut intermediate = vec![0f32; out_h * row_len];
    for (span, out_row) in rows.iter().zip(intermediate.chunks_exact_mut(row_len)) {
        for (i, &w) in span.weights.iter().enumerate() {
            let in_row = &src[(span.start + i) * row_len..][..row_len];
            for (o, &v) in out_row.iter_mut().zip(in_row) {
                *o += w * v as f32;
            }
        }
    }
    // GatherColumns: then the horizontal pass, each output pixel summed over its span.
    let mut out = Vec::with_capacity(3 * out_w * out_h);
    for in_row in intermediate.chunks_exact(row_len) {
        for span in &cols {
            let mut sum = [0f32; 3];
            for (i, &w) in span.weights.iter().enumerate() {
                let px = &in_row[3 * (span.start + i)..][..3];
                for c in 0..3 {
                    sum[c] += w * px[c];
                }
            }
            out.extend(sum.map(round_to_u8));
        }
    }
    RgbImage::from_raw(width, height, out).expect("3 bytes for each output pixel")
}

/// The crop box of OpenVLA's `crop_and_resize`: side sqrt(scale), centred, in f32 as TF
/// computes it (`tf.sqrt`, `(1 - side) / 2`, `offset + side`).
fn center_box(crop_scale: f32) -> (f32, f32) {
    let side = crop_scale.sqrt().clamp(0.0, 1.0);
    let offset = (1.0 - side) / 2.0;
    (offset, offset + side)
}

/// Where each output row (or column) samples its input: the index below, above, and the
/// fraction between, as CropAndResize's bilinear path computes them.
fn bilinear_samples(
    lo: f32,
    hi: f32,
    input_size: usize,
    output_size: usize,
) -> Vec<(usize, usize, f32)> {
    let extent = (input_size - 1) as f32;
    let step = if output_size > 1 {
        (hi - lo) * extent / (output_size - 1) as f32
    } else {
        0.0
    };
    (0..output_size)
        .map(|i| {
            let at = if output_size > 1 {
                lo * extent + i as f32 * step
            } else {
                0.5 * (lo + hi) * extent
            };
            // The centred box never leaves the image: `at` stays in [0, extent].
            let below = at.floor();
            (below as usize, at.ceil() as usize, at - below)
        })
        .collect()
}

/// OpenVLA's / OFT's `center_crop_image`: uint8 -> float32, `tf.image.crop_and_resize` of the
/// centred box of area `crop_scale` to `size` x `size` (bilinear), clip to [0, 1], and back
/// to uint8 (saturating).
pub fn center_crop(image: &RgbImage, crop_scale: f32, size: u32) -> RgbImage {
    let centred = center_box(crop_scale);
    crop_and_resize(image, centred, centred, size)
}

/// The square crop of OpenVLA's training augmentation (`random_resized_crop`, area
/// `crop_scale`, aspect 1) at `(ty, tx)` in [0, 1] across the room it has to move, resized
/// as `center_crop` resizes: at (0.5, 0.5) it is the centre crop the evaluation takes.
pub fn shifted_crop(
    image: &RgbImage,
    crop_scale: f32,
    (ty, tx): (f32, f32),
    size: u32,
) -> RgbImage {
    let side = crop_scale.sqrt().clamp(0.0, 1.0);
    let span = |t: f32| {
        let lo = (1.0 - side) * t.clamp(0.0, 1.0);
        (lo, lo + side)
    };
    crop_and_resize(image, span(ty), span(tx), size)
}

/// `tf.image.crop_and_resize` of the box (rows `ys`, columns `xs`, in [0, 1]) to `size` x
/// `size`, bilinear, in TF's arithmetic.
fn crop_and_resize(image: &RgbImage, ys: (f32, f32), xs: (f32, f32), size: u32) -> RgbImage {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let ys = bilinear_samples(ys.0, ys.1, h, size as usize);
    let xs = bilinear_samples(xs.0, xs.1, w, size as usize);
    let src = image.as_raw();
    let row = |y: usize| &src[3 * w * y..][..3 * w];
    let unit = |v: u8| v as f32 * U8_TO_UNIT;
    let mut out = Vec::with_capacity(3 * xs.len() * ys.len());
    for &(top, bottom, y_lerp) in &ys {
        let (top, bottom) = (row(top), row(bottom));
        for &(left, right, x_lerp) in &xs {
            let (l, r) = (3 * left, 3 * right);
            for c in 0..3 {
                let (tl, tr) = (unit(top[l + c]), unit(top[r + c]));
                let (bl, br) = (unit(bottom[l + c]), unit(bottom[r + c]));
                let upper = tl + (tr - tl) * x_lerp;
                let lower = bl + (br - bl) * x_lerp;
                let v = (upper + (lower - upper) * y_lerp).clamp(0.0, 1.0);
                out.push((v * UNIT_TO_U8).clamp(0.0, 255.0) as u8);
            }
        }
    }
    RgbImage::from_raw(size, size, out).expect("3 bytes for each output pixel")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shifted_crop_centred_is_the_centre_crop_and_at_a_corner_keeps_that_corner() {
        let img = RgbImage::from_fn(224, 224, |x, y| {
            image::Rgb([(x * 255 / 223) as u8, (y * 255 / 223) as u8, 90])
        });
        assert_eq!(
            shifted_crop(&img, 0.9, (0.5, 0.5), 224),
            center_crop(&img, 0.9, 224)
        );
        // Pushed to the top-left corner, it starts at the frame's first pixel.
        let corner = shifted_crop(&img, 0.9, (0.0, 0.0), 224);
        assert_eq!(corner.get_pixel(0, 0), img.get_pixel(0, 0));
        let far = shifted_crop(&img, 0.9, (1.0, 1.0), 224);
        assert_eq!(far.get_pixel(223, 223), img.get_pixel(223, 223));
    }

    #[test]
    fn lanczos_weights_are_normalized_and_symmetric() {
        for (out, inp) in [(224, 256), (224, 640), (224, 224), (224, 100)] {
            for span in lanczos3_spans(out, inp) {
                let total: f32 = span.weights.iter().sum();
                assert!((total - 1.0).abs() < 1e-5, "{out} <- {inp}: {total}");
            }
        }
        // 256 -> 224 is symmetric about the centre: the first and last spans mirror.
        let spans = lanczos3_spans(224, 256);
        let (first, last) = (&spans[0], &spans[223]);
        assert_eq!(first.start, 0);
        assert_eq!(last.start + last.weights.len(), 256);
    }

    #[test]
    fn same_size_resize_is_the_identity() {
        let img = RgbImage::from_fn(31, 17, |x, y| {
            image::Rgb([(x * 8) as u8, (y * 15) as u8, 200])
        });
        assert_eq!(resize_lanczos3(&img, 31, 17), img);
    }

    #[test]
    fn a_flat_frame_stays_flat() {
        let img = RgbImage::from_pixel(300, 200, image::Rgb([12, 130, 251]));
        let resized = resize_lanczos3(&img, 224, 224);
        assert!(resized.pixels().all(|p| p.0 == [12, 130, 251]));
        let cropped = center_crop(&img, 0.9, 224);
        assert!(cropped.pixels().all(|p| p.0 == [12, 130, 251]));
    }

    #[test]
    fn the_crop_box_is_centred_with_area_point_nine() {
        let (lo, hi) = center_box(0.9);
        assert!((lo - 0.025658).abs() < 1e-5 && (hi - 0.974342).abs() < 1e-5);
        assert!(((hi - lo).powi(2) - 0.9).abs() < 1e-6);
    }
}
