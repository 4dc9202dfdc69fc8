//! Frame -> 224x224 RGB -> per-tower normalized pixels.
//!
//! Two published pipelines turn a camera frame into the 224x224 picture the towers see
//! ([`ImagePipeline`]): the Hugging Face processor's (PIL bicubic, what `predict_action` with
//! PrismaticProcessor and `deploy.py` do) and the LIBERO evaluation scripts' (the RLDS
//! builder's JPEG round trip and TensorFlow's antialiased lanczos3). Both center-crop with
//! TensorFlow's `crop_and_resize` when asked, as every published script does.

pub mod jpeg;
mod pil;
mod tf_image;

pub use tf_image::shifted_crop;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// The fraction of the frame's area that `center_crop` keeps (`crop_scale` in the sources:
/// each side is scaled by its square root).
pub const CENTER_CROP_AREA: f32 = 0.9;

/// Which published code path prepares the frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImagePipeline {
    /// PrismaticImageProcessor (`resize-naive`, bicubic): `Image.resize((224, 224), BICUBIC)`.
    #[default]
    HfProcessor,
    /// LIBERO's `resize_image` / OFT's `resize_image_for_policy`: a frame not at the model's
    /// size goes through a JPEG round trip (quality 95, as the RLDS builder stored training
    /// frames) and `tf.image.resize(lanczos3, antialias=True)`.
    TfEval,
}

snake_case_from_str!(
    ImagePipeline,
    "image pipeline",
    "hf_processor" => ImagePipeline::HfProcessor,
    "tf_eval" => ImagePipeline::TfEval
);

/// How frames become the model's input: the pipeline, and the center crop on top of it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Preprocessing {
    pub pipeline: ImagePipeline,
    /// Crop the centred 0.9 of the area and resize it back (LIBERO checkpoints trained with
    /// random crops are evaluated this way).
    pub center_crop: bool,
}

/// Prepares one frame as `preprocessing` says, at `size` x `size`.
pub fn prepare_frame(
    frame: &RgbImage,
    size: u32,
    preprocessing: Preprocessing,
) -> Result<RgbImage> {
    let at_size = frame.dimensions() == (size, size);
    match preprocessing.pipeline {
        // get_vla_action crops the frame straight to 224x224, then the processor resizes.
        ImagePipeline::HfProcessor => {
            if preprocessing.center_crop {
                return Ok(tf_image::center_crop(frame, CENTER_CROP_AREA, size));
            }
            if at_size {
                return Ok(frame.clone());
            }
            Ok(pil::resize_bicubic(frame, size, size))
        }
        // prepare_images_for_vla resizes a frame not at 224x224, then crops the result.
        ImagePipeline::TfEval => {
            let resized = if at_size {
                None
            } else {
                let decoded = jpeg::round_trip(frame)?;
                Some(tf_image::resize_lanczos3(&decoded, size, size))
            };
            Ok(match (resized, preprocessing.center_crop) {
                (resized, true) => {
                    tf_image::center_crop(resized.as_ref().unwrap_or(frame), CENTER_CROP_AREA, size)
                }
                (Some(resized), false) => resized,
                (None, false) => frame.clone(),
            })
        }
    }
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
