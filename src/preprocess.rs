//! Frame -> 224x224 RGB -> per-tower normalized pixels.
//!
//! Resizing uses fast_image_resize's Catmull-Rom convolution, the same kernel as PIL's
//! BICUBIC (a = -0.5, support widened when downscaling); `tests/preprocess.rs` measures the
//! difference to PIL on a committed image.

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use fast_image_resize::{images::Image, FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::RgbImage;

/// LIBERO's evaluation crops the center 0.9 of the area before resizing back.
pub const CENTER_CROP_AREA: f64 = 0.9;

/// Resizes any RGB frame to `size` x `size`, optionally center-cropping 0.9 of its area first.
pub fn prepare_frame(frame: &RgbImage, size: u32, center_crop: bool) -> Result<RgbImage> {
    let (w, h) = frame.dimensions();
    if (w, h) == (size, size) && !center_crop {
        return Ok(frame.clone());
    }
    let mut options =
        ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::CatmullRom));
    if center_crop {
        let side = CENTER_CROP_AREA.sqrt();
        let (cw, ch) = (w as f64 * side, h as f64 * side);
        options = options.crop((w as f64 - cw) / 2.0, (h as f64 - ch) / 2.0, cw, ch);
    }
    let mut dst = Image::new(size, size, PixelType::U8x3);
    Resizer::new()
        .resize(frame, &mut dst, &options)
        .context("cannot resize the frame")?;
    RgbImage::from_raw(size, size, dst.into_vec()).context("resized buffer has the wrong size")
}

/// `[1, 3, H, W]` with `(x / 255 - mean) / std` per channel.
pub fn normalized_pixels(
    frame: &RgbImage,
    mean: [f32; 3],
    std: [f32; 3],
    dtype: DType,
    device: &Device,
) -> Result<Tensor> {
    let (w, h) = frame.dimensions();
    let plane = (w * h) as usize;
    let mut data = vec![0f32; 3 * plane];
    for (i, px) in frame.pixels().enumerate() {
        for c in 0..3 {
            data[c * plane + i] = (px[c] as f32 / 255.0 - mean[c]) / std[c];
        }
    }
    Ok(Tensor::from_vec(data, (1, 3, h as usize, w as usize), device)?.to_dtype(dtype)?)
}
