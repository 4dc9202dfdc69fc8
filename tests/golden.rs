//! Golden parity with the PyTorch reference (timm + transformers), on the committed fixtures
//! made by `tests/reference/make_fixtures.py`.

mod common;

use candle_core::{DType, Device, Tensor};
use common::*;
use gated_vla::model::{KvStore, LlamaPass};
use gated_vla::policy::CacheMode;
use gated_vla::preprocess::normalized_pixels;

/// max |a - b| / max |b|.
fn relative_error(ours: &Tensor, reference: &Tensor) -> f32 {
    let ours = ours.to_dtype(DType::F32).unwrap().flatten_all().unwrap();
    let reference = reference.flatten_all().unwrap();
    assert_eq!(ours.dims(), reference.dims(), "shapes differ");
    let diff = (ours - &reference).unwrap().abs().unwrap().max(0).unwrap();
    let scale = reference.abs().unwrap().max(0).unwrap();
    diff.to_scalar::<f32>().unwrap() / scale.to_scalar::<f32>().unwrap()
}

fn intermediates(variant: &str) -> std::collections::HashMap<String, Tensor> {
    let path = fixtures()
        .join(variant)
        .join("reference/intermediates.safetensors");
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

#[test]
fn full_inference_reproduces_reference_tokens_margins_and_actions() {
    for variant in VARIANTS {
        let reference = reference(variant);
        let mut engine = engine(variant, mode(CacheMode::Full));
        let frames = frames(&reference);
        assert_eq!(
            frames.len(),
            reference.steps.len(),
            "{variant}: frames vs steps"
        );
        for (i, (frame, expected)) in frames.iter().zip(&reference.steps).enumerate() {
            let report = engine.step(frame, &reference.instruction).unwrap();
            assert_eq!(
                report.token_margins.len(),
                expected.step_margins.len(),
                "{variant} frame {i}"
            );
            assert_eq!(
                report.action.len(),
                expected.action.len(),
                "{variant} frame {i}"
            );
            assert_eq!(
                report.token_ids, expected.token_ids,
                "{variant} frame {i}: tokens"
            );
            assert!(
                (report.margin - expected.margin).abs() < 1e-3,
                "{variant} frame {i}: margin {} vs {}",
                report.margin,
                expected.margin
            );
            for (ours, theirs) in report.token_margins.iter().zip(&expected.step_margins) {
                assert!(
                    (ours - theirs).abs() < 1e-3,
                    "{variant} frame {i}: token margin"
                );
            }
            for (ours, theirs) in report.action.iter().zip(&expected.action) {
                assert!(
                    (ours - theirs).abs() < 1e-9,
                    "{variant} frame {i}: action {ours} vs {theirs}"
                );
            }
        }
    }
}

#[test]
fn decoded_tokens_follow_the_image() {
    // A golden test on a model that always decodes the same tokens would prove nothing.
    for variant in VARIANTS {
        let reference = reference(variant);
        let distinct: std::collections::BTreeSet<_> =
            reference.steps.iter().map(|s| &s.token_ids).collect();
        assert!(
            distinct.len() >= 4,
            "{variant}: only {} distinct token tuples",
            distinct.len()
        );
    }
}

#[test]
fn prompt_matches_reference_tokenization() {
    for variant in VARIANTS {
        let reference = reference(variant);
        let (_, model) = load(variant, DType::F32);
        let ids = model.tokenizer.encode(&reference.instruction).unwrap();
        assert_eq!(ids, reference.input_ids, "{variant}");
        assert_eq!(
            ids.iter().filter(|&&id| id == 1).count(),
            1,
            "BOS exactly once"
        );
        assert_eq!(ids[0], 1);
        assert_eq!(ids.last(), Some(&model.tokenizer.space_id()));
    }
}

#[test]
fn intermediates_match_reference_in_f32() {
    for variant in VARIANTS {
        let reference = reference(variant);
        let expected = intermediates(variant);
        let (_, model) = load(variant, DType::F32);
        let frame = &frames(&reference)[0];
        let features = model.vision_features(frame).unwrap();
        for (i, tower) in features.iter().enumerate() {
            let err = relative_error(tower, &expected[&format!("features.{i}")]);
            eprintln!("{variant} tower {i} features: relative error {err:.2e}");
            assert!(err < 1e-4, "{variant} tower {i}: relative error {err}");
        }
        let vision = Tensor::cat(&features, 1).unwrap();
        let err = relative_error(&vision, &expected["vision_features"]);
        assert!(err < 1e-4, "{variant} vision features: {err}");
        let patches = model.patch_embeddings(frame).unwrap();
        let err = relative_error(&patches, &expected["projector"]);
        assert!(err < 1e-4, "{variant} projector: {err}");

        let embeddings = model
            .prompt_embeddings(&patches, &reference.input_ids)
            .unwrap();
        let len = embeddings.dim(0).unwrap();
        let store = KvStore::new(model.llm.config(), len, DType::F32, &Device::Cpu).unwrap();
        let positions: Vec<u32> = (0..len as u32).collect();
        let last = [len as u32 - 1];
        let out = model
            .llm
            .forward(
                &LlamaPass {
                    embeddings: &embeddings,
                    positions: &positions,
                    layer_positions: None,
                    kv_len: len,
                    causal: true,
                    logits_at: &last,
                    attention_rows: None,
                    hidden_at: &[],
                },
                &store,
            )
            .unwrap();
        let err = relative_error(&out.logits, &expected["prefill_logits"]);
        eprintln!("{variant} prefill logits: relative error {err:.2e}");
        assert!(err < 1e-4, "{variant} prefill logits: {err}");
    }
}

#[test]
fn pixel_normalization_matches_reference() {
    let reference = reference("tiny-sharded");
    let expected = &intermediates("tiny-sharded")["pixel_values"];
    let (_, model) = load("tiny-sharded", DType::F32);
    let frame = &frames(&reference)[0];
    let towers = model.tower_configs();
    let pixels: Vec<Tensor> = towers
        .iter()
        .map(|t| {
            normalized_pixels(frame, t.image_mean, t.image_std, DType::F32, &Device::Cpu)
                .unwrap()
                .squeeze(0)
                .unwrap()
        })
        .collect();
    let ours = Tensor::cat(&pixels, 0).unwrap();
    assert!(relative_error(&ours, expected) < 1e-6);
}

#[test]
fn f16_compute_stays_close_to_reference() {
    let reference = reference("tiny-sharded");
    let expected = intermediates("tiny-sharded");
    let (_, model) = load("tiny-sharded", DType::F16);
    let patches = model.patch_embeddings(&frames(&reference)[0]).unwrap();
    let err = relative_error(&patches, &expected["projector"]);
    assert!(err < 2e-2, "f16 projector output: relative error {err}");
}

#[test]
fn f16_weights_load_and_compute_in_f32() {
    let dir = tempfile::tempdir().unwrap();
    let source = fixtures().join("tiny-gqa");
    for name in [
        "config.json",
        "tokenizer.json",
        "preprocessor_config.json",
        "dataset_statistics.json",
    ] {
        std::fs::copy(source.join(name), dir.path().join(name)).unwrap();
    }
    let tensors =
        candle_core::safetensors::load(source.join("model.safetensors"), &Device::Cpu).unwrap();
    let halved: std::collections::HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| (k, v.to_dtype(DType::F16).unwrap()))
        .collect();
    candle_core::safetensors::save(&halved, dir.path().join("model.safetensors")).unwrap();
    let (_, model) = load_at(dir.path(), DType::F32);
    let reference = reference("tiny-gqa");
    let patches = model.patch_embeddings(&frames(&reference)[0]).unwrap();
    let err = relative_error(&patches, &intermediates("tiny-gqa")["projector"]);
    assert!(
        err < 1e-2,
        "f16-stored weights: projector relative error {err}"
    );
}
