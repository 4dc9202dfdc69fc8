//! OpenVLA-OFT against the PyTorch reference (`tests/reference/make_oft_fixtures.py`):
//! parallel decoding with bidirectional attention, two images, proprio, both heads, and gated
//! caching per image.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{engine_at, fixtures, load_at};
use gated_vla::policy::engine::Observation;
use gated_vla::policy::{CacheConfig, CacheMode, CacheState, EngineConfig, StepReport};
use image::RgbImage;
use serde::Deserialize;

#[derive(Deserialize)]
struct Reference {
    instruction: String,
    unnorm_key: String,
    frames: Vec<String>,
    wrist_frames: Vec<String>,
    proprio: Vec<Vec<f64>>,
    proprio_normalized: Vec<Vec<f32>>,
    steps: Vec<Step>,
}

#[derive(Deserialize)]
struct Step {
    token_ids: Vec<u32>,
    margin: f32,
    discrete_actions: Vec<Vec<f64>>,
    l1_actions: Vec<Vec<f64>>,
}

fn reference() -> Reference {
    let path = fixtures().join("tiny-oft/reference/reference.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn images(reference: &Reference) -> Vec<[RgbImage; 2]> {
    let open = |f: &String| image::open(fixtures().join(f)).unwrap().to_rgb8();
    reference
        .frames
        .iter()
        .zip(&reference.wrist_frames)
        .map(|(a, b)| [open(a), open(b)])
        .collect()
}

/// The engine config of the reference's runs: `cache`, with its unnorm key.
fn config(cache: CacheConfig) -> EngineConfig {
    EngineConfig {
        cache,
        preprocessing: Default::default(),
        unnorm_key: Some(reference().unnorm_key),
    }
}

fn run(dir: &std::path::Path, cache: CacheConfig, frames: &[usize]) -> Vec<StepReport> {
    let reference = reference();
    let images = images(&reference);
    let mut engine = engine_at(dir, config(cache));
    frames
        .iter()
        .map(|&i| {
            let observation = Observation {
                images: &images[i],
                proprio: Some(&reference.proprio[i]),
            };
            engine
                .step_observation(&observation, &reference.instruction)
                .unwrap()
        })
        .collect()
}

fn mode(mode: CacheMode) -> CacheConfig {
    CacheConfig {
        mode,
        ..CacheConfig::oft_default()
    }
}

fn close(a: &[Vec<f64>], b: &[Vec<f64>], tol: f64) -> bool {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .all(|(x, y)| (x - y).abs() <= tol)
        && a.iter().flatten().count() == b.iter().flatten().count()
}

#[test]
fn parallel_decoding_reproduces_reference_tokens_margins_and_l1_actions() {
    let reference = reference();
    let dir = fixtures().join("tiny-oft");
    let reports = run(&dir, mode(CacheMode::Full), &[0, 1, 2, 3, 4, 5]);
    assert_eq!(
        reports.len(),
        reference.steps.len(),
        "steps vs reference steps"
    );
    for (i, (report, expected)) in reports.iter().zip(&reference.steps).enumerate() {
        assert_eq!(report.token_ids, expected.token_ids, "frame {i}: tokens");
        assert!(
            (report.margin - expected.margin).abs() < 1e-3,
            "frame {i}: margin"
        );
        assert!(
            close(&report.action_chunk, &expected.l1_actions, 1e-4),
            "frame {i}: L1 chunk {:?}",
            report.action_chunk
        );
        assert_eq!(report.action, report.action_chunk[0]);
    }
}

#[test]
fn discrete_head_detokenizes_the_chunk() {
    let reference = reference();
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixtures().join("tiny-oft")).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() {
            std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
        }
    }
    let oft_config = dir.path().join("oft_config.json");
    let text = std::fs::read_to_string(&oft_config)
        .unwrap()
        .replace("l1_regression", "discrete");
    std::fs::write(&oft_config, text).unwrap();
    let reports = run(dir.path(), mode(CacheMode::Full), &[0, 4]);
    for (report, expected) in reports
        .iter()
        .zip([&reference.steps[0], &reference.steps[4]])
    {
        assert_eq!(report.action_chunk.len(), 8);
        assert!(close(
            &report.action_chunk,
            &expected.discrete_actions,
            1e-9
        ));
    }
}

#[test]
fn intermediates_match_reference() {
    let reference = reference();
    let dir = fixtures().join("tiny-oft");
    let expected = candle_core::safetensors::load(
        dir.join("reference/intermediates.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let (_, model) = load_at(&dir, DType::F32);
    let [third, wrist] = &images(&reference)[0];
    let patches = Tensor::cat(
        &[
            model.patch_embeddings(third).unwrap(),
            model.patch_embeddings(wrist).unwrap(),
        ],
        0,
    )
    .unwrap();
    let rel = |ours: &Tensor, theirs: &Tensor| {
        let diff = (ours.flatten_all().unwrap() - theirs.flatten_all().unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max(0)
            .unwrap();
        diff.to_scalar::<f32>().unwrap()
            / theirs
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
    };
    assert!(rel(&patches, &expected["patches"]) < 1e-4);
    let proprio = model
        .proprio_embedding(&reference.proprio_normalized[0])
        .unwrap();
    assert!(rel(&proprio, &expected["proprio_embedding"]) < 1e-4);
}

#[test]
fn gated_caching_per_image() {
    let reference = reference();
    let dir = fixtures().join("tiny-oft");
    // Frame 3 repeats frame 2 in both cameras (and proprio): reuse is exact.
    let cached = run(&dir, mode(CacheMode::VlaCache), &[2, 3]);
    assert_eq!(cached[1].cache_state, CacheState::Reused);
    assert!(cached[1].reused_patches > 0);
    assert!(
        cached[1].reused_patch_ids.iter().any(|&p| p >= 256),
        "the wrist image is reused too"
    );
    assert!(cached[1].static_patches <= 2 * 150 && cached[1].task_relevant_patches == 2 * 100);
    assert_eq!(cached[1].token_ids, reference.steps[3].token_ids);
    assert!(cached[1].tflops < cached[1].tflops_full);
    // θ_m 1 always runs in full; OFT's default θ_m is 0.50.
    let always = CacheConfig {
        margin_threshold: 1.0,
        ..mode(CacheMode::Gated)
    };
    let frames = [0, 1, 2, 3, 4, 5];
    let gated = run(&dir, always, &frames);
    let full = run(&dir, mode(CacheMode::Full), &frames);
    for (g, f) in gated.iter().zip(&full) {
        assert_eq!(g.token_ids, f.token_ids);
    }
    assert_eq!(CacheConfig::oft_default().margin_threshold, 0.5);
}

/// OpenVLA-OFT's overlay: both cameras as the model saw them, side by side, each with its
/// own reused and task-relevant patches (the wrist camera's ids follow the first's).
#[test]
fn the_overlay_puts_both_cameras_side_by_side_with_their_own_patches() {
    use gated_vla::plots::overlay::{render, OverlayStep, GAP, STRIP};
    let reference = reference();
    let images = images(&reference);
    let cache = CacheConfig {
        mode: CacheMode::VlaCache,
        ..CacheConfig::default()
    };
    let mut engine = engine_at(&fixtures().join("tiny-oft"), config(cache));
    let mut wrist_marked = false;
    for (i, pair) in images.iter().enumerate() {
        let observation = Observation {
            images: pair,
            proprio: Some(&reference.proprio[i]),
        };
        let report = engine
            .step_observation(&observation, &reference.instruction)
            .unwrap();
        let seen = engine.prepared_frames().unwrap().to_vec();
        assert_eq!(seen.len(), 2);
        let step = OverlayStep {
            frames: &seen,
            patch_size: 14,
            report: &report,
            gating_margin: None,
        };
        let overlay = render(&step, 1).unwrap();
        assert_eq!(overlay.dimensions(), (2 * 224 + GAP, 224 + STRIP));
        let (tinted, outlined) = common::overlay_marks(&overlay, &seen, 14, 1);
        let mut relevant = report.task_relevant_patch_ids.clone();
        relevant.sort_unstable();
        assert_eq!(tinted, report.reused_patch_ids, "step {i}");
        assert_eq!(outlined, relevant, "step {i}");
        wrist_marked |= tinted.iter().chain(&outlined).any(|&id| id >= 256);
    }
    assert!(wrist_marked, "no step marked a wrist patch");
}
