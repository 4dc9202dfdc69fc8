//! The image pipelines against the published code's own output: TensorFlow 2 and PIL
//! (`tests/reference/make_pipeline_goldens.py` writes tests/fixtures/pipelines), the camera
//! encodings against OpenCV as cv_bridge calls it (tests/fixtures/encodings), and the tiny
//! OpenVLA / OFT fixtures' actions on TF-prepared frames against our own preparation.

mod common;

use std::path::{Path, PathBuf};

use gated_vla::msgs::Image;
use gated_vla::policy::{CacheConfig, CacheMode, Engine, EngineConfig};
use gated_vla::preprocess::{jpeg, prepare_frame, ImagePipeline, Preprocessing};
use gated_vla::runtime::image::decode_image;
use image::RgbImage;

const INPUTS: [&str; 4] = ["scene_224", "scene_256", "photo_480x640", "pattern_256"];

fn dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn open(path: PathBuf) -> RgbImage {
    image::open(&path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8()
}

fn input(name: &str) -> RgbImage {
    open(dir("pipelines").join(format!("{name}.png")))
}

/// Largest and mean absolute difference, and the share of identical values.
struct Agreement {
    max: u8,
    mean: f64,
    identical: f64,
}

fn agreement(ours: &[u8], theirs: &[u8]) -> Agreement {
    assert_eq!(ours.len(), theirs.len(), "sizes differ");
    let diffs: Vec<u8> = ours
        .iter()
        .zip(theirs)
        .map(|(a, b)| a.abs_diff(*b))
        .collect();
    let n = diffs.len() as f64;
    Agreement {
        max: *diffs.iter().max().unwrap(),
        mean: diffs.iter().map(|&d| d as f64).sum::<f64>() / n,
        identical: diffs.iter().filter(|&&d| d == 0).count() as f64 / n,
    }
}

fn preprocessing(pipeline: ImagePipeline, center_crop: bool) -> Preprocessing {
    Preprocessing {
        pipeline,
        center_crop,
    }
}

#[test]
fn each_pipeline_matches_tensorflow_and_pil() {
    let mut failures = Vec::new();
    for name in INPUTS {
        let frame = input(name);
        for pipeline in [ImagePipeline::HfProcessor, ImagePipeline::TfEval] {
            for crop in [false, true] {
                let suffix = if crop { "crop" } else { "full" };
                let golden = open(
                    dir("pipelines").join(format!("{name}.{}.{suffix}.png", pipeline.as_str())),
                );
                let ours = prepare_frame(&frame, 224, preprocessing(pipeline, crop)).unwrap();
                let a = agreement(ours.as_raw(), golden.as_raw());
                eprintln!(
                    "{name:>14} {:>12} {suffix}: max {} mean {:.4} identical {:.3}%",
                    pipeline.as_str(),
                    a.max,
                    a.mean,
                    100.0 * a.identical
                );
                if a.max > 1 || a.identical < 0.99 {
                    failures.push(format!("{name} {} {suffix}", pipeline.as_str()));
                }
            }
        }
    }
    assert!(
        failures.is_empty(),
        "beyond 1 level or < 99% identical: {failures:?}"
    );
}

#[test]
fn jpeg_round_trip_gives_tensorflows_bytes_and_pixels() {
    for name in ["scene_256", "photo_480x640", "pattern_256"] {
        let frame = input(name);
        let ours = jpeg::encode(&frame).unwrap();
        let theirs = std::fs::read(dir("pipelines").join(format!("{name}.tf.jpg"))).unwrap();
        assert!(
            ours == theirs,
            "{name}: the encoded bytes differ from tf.image.encode_jpeg's"
        );
        let decoded = jpeg::round_trip(&frame).unwrap();
        let golden = open(dir("pipelines").join(format!("{name}.jpeg_round_trip.png")));
        assert!(
            decoded == golden,
            "{name}: decoded pixels differ from tf.io.decode_image's"
        );
    }
}

#[test]
fn a_corrupt_jpeg_is_an_error() {
    let mut data = jpeg::encode(&input("scene_224")).unwrap();
    data.truncate(40);
    let err = jpeg::decode(&data).unwrap_err().to_string();
    assert!(err.starts_with("libjpeg-turbo cannot"), "{err}");
}

fn raw(encoding: &str, width: u32, height: u32, bytes_per_pixel: u32, data: Vec<u8>) -> Image {
    Image {
        width,
        height,
        encoding: encoding.into(),
        step: width * bytes_per_pixel,
        data,
        ..Default::default()
    }
}

fn gray(path: PathBuf) -> image::GrayImage {
    image::open(path).unwrap().to_luma8()
}

#[test]
fn camera_encodings_convert_as_cv_bridge_does() {
    let enc = dir("encodings");
    let bayer = gray(enc.join("bayer_input.png"));
    let (w, h) = bayer.dimensions();
    for encoding in ["bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8"] {
        let msg = raw(encoding, w, h, 1, bayer.as_raw().clone());
        let ours = decode_image(&msg, u64::MAX).unwrap();
        let opencv = open(enc.join(format!("{encoding}.png")));
        assert!(ours == opencv, "{encoding}: differs from cv::cvtColor");
    }
    let packed = gray(enc.join("yuv422_input.png"));
    let (w, h) = (packed.width() / 2, packed.height());
    for (encoding, golden) in [
        ("uyvy", "uyvy"),
        ("yuv422", "uyvy"),
        ("yuv422_yuy2", "yuv422_yuy2"),
        ("yuyv", "yuv422_yuy2"),
    ] {
        let msg = raw(encoding, w, h, 2, packed.as_raw().clone());
        let ours = decode_image(&msg, u64::MAX).unwrap();
        let opencv = open(enc.join(format!("{golden}.png")));
        assert!(ours == opencv, "{encoding}: differs from cv::cvtColor");
    }
}

/// The tiny fixture's step on `frames`, prepared by `preprocessing`.
fn step(engine: &mut Engine, frames: &[RgbImage], proprio: Option<&[f64]>) -> Vec<Vec<f64>> {
    let observation = gated_vla::policy::engine::Observation {
        images: frames,
        proprio,
    };
    engine
        .step_observation(&observation, "put the block in the bowl")
        .unwrap()
        .action_chunk
}

fn largest_difference(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    assert_eq!(a.iter().flatten().count(), b.iter().flatten().count());
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn tiny_engine(variant: &str, preprocessing: Preprocessing) -> Engine {
    let (ckpt, model) = common::load(variant, candle_core::DType::F32);
    let reference: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir(variant).join("reference/reference.json")).unwrap(),
    )
    .unwrap();
    let defaults = if ckpt.oft.is_some() {
        CacheConfig::oft_default()
    } else {
        CacheConfig::default()
    };
    let config = EngineConfig {
        cache: CacheConfig {
            mode: CacheMode::Full,
            ..defaults
        },
        preprocessing,
        unnorm_key: reference["unnorm_key"].as_str().map(String::from),
    };
    Engine::new(model, &ckpt, config).unwrap()
}

#[test]
fn tiny_models_act_the_same_on_tensorflow_prepared_frames() {
    let raw = input("photo_480x640");
    let wrist = input("scene_256");
    for (variant, cameras) in [("tiny-sharded", 1), ("tiny-oft", 2)] {
        let proprio =
            (cameras == 2).then_some(&[0.001, -0.002, 0.003, 0.0, 0.01, -0.01, 0.02, 0.0][..]);
        for crop in [false, true] {
            let suffix = if crop { "crop" } else { "full" };
            let prepared =
                |name: &str| open(dir("pipelines").join(format!("{name}.tf_eval.{suffix}.png")));
            let tf_frames = [prepared("photo_480x640"), prepared("scene_256")];
            let raw_frames = [raw.clone(), wrist.clone()];
            let passthrough = preprocessing(ImagePipeline::TfEval, false);
            let mut on_tf = tiny_engine(variant, passthrough);
            let expected = step(&mut on_tf, &tf_frames[..cameras], proprio);
            let mut ours = tiny_engine(variant, preprocessing(ImagePipeline::TfEval, crop));
            let got = step(&mut ours, &raw_frames[..cameras], proprio);
            let worst = largest_difference(&expected, &got);
            // The other pipeline's pixels move the action: the check above can fail.
            let mut other = tiny_engine(variant, preprocessing(ImagePipeline::HfProcessor, crop));
            let moved = largest_difference(
                &expected,
                &step(&mut other, &raw_frames[..cameras], proprio),
            );
            eprintln!(
                "{variant} tf_eval {suffix}: largest action difference {worst:.2e} \
                 (hf_processor's pixels instead: {moved:.2e})"
            );
            assert!(worst <= 1e-4, "{variant} {suffix}: {expected:?} vs {got:?}");
            assert!(
                moved > 1e-3,
                "{variant} {suffix}: the action ignores the pixels"
            );
        }
    }
}

#[test]
fn processor_resize_is_pils_bicubic_to_the_bit() {
    let source = open(dir("resize").join("source.png"));
    let pil = open(dir("resize").join("pil_bicubic_224.png"));
    let ours = prepare_frame(&source, 224, Preprocessing::default()).unwrap();
    let a = agreement(ours.as_raw(), pil.as_raw());
    eprintln!(
        "320x240 vs PIL bicubic: max {} identical {:.3}%",
        a.max,
        100.0 * a.identical
    );
    assert!(
        ours == pil,
        "PIL's Image.resize((224, 224), BICUBIC) differs"
    );
}
