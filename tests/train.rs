//! Training: action tokenization, a loss that falls, a checkpoint the inference path loads and
//! agrees with, and resume.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device};
use gated_vla::action::ActionDecoder;
use gated_vla::model::config::DatasetStatistics;
use gated_vla::model::{Checkpoint, OpenVla, OpenVlaConfig};
use gated_vla::policy::{CacheConfig, CacheMode, Engine, EngineConfig};
use gated_vla::train::data::{
    action_tokens, write_dataset, Dataset, EpisodeInfo, ACTION_DIM, STATS_KEY,
};
use gated_vla::train::{net, train, vocab, TrainOptions};
use image::RgbImage;

const SIDE: usize = 224;
const COLORS: [(&str, [u8; 3]); 3] = [
    ("red", [220, 30, 30]),
    ("green", [30, 200, 30]),
    ("blue", [30, 30, 220]),
];

/// Episodes of a colored square on a plain table; the square's position decides the action
/// (`moving`), or the episode alone does.
fn square_dataset(dir: &Path, episodes: usize, frames: usize, moving: bool) {
    write_squares(dir, episodes, frames, moving, false);
}

/// `square_dataset`, with `with_proprio` an 8-D proprio per frame (the frame's index in it).
fn write_squares(dir: &Path, episodes: usize, frames: usize, moving: bool, with_proprio: bool) {
    let mut bytes = Vec::new();
    let mut actions = Vec::new();
    let mut infos = Vec::new();
    for e in 0..episodes {
        let (color, rgb) = COLORS[e % COLORS.len()];
        infos.push(EpisodeInfo {
            suite: "test".into(),
            seed: e as u64,
            instruction: format!("Pick up the {color} cube and put it in the bowl"),
            start: e * frames,
            len: frames,
            success: true,
        });
        for t in 0..frames {
            let (x, y) = (
                (37 * (e * frames + t) + 11) % 180,
                (71 * (e * frames + t) + 5) % 180,
            );
            let mut img = vec![100u8; SIDE * SIDE * 3];
            for r in y..y + 40 {
                for c in x..x + 40 {
                    img[(r * SIDE + c) * 3..][..3].copy_from_slice(&rgb);
                }
            }
            bytes.extend(img);
            let (fx, fy) = if moving {
                (x as f32 / 180.0 - 0.5, y as f32 / 180.0 - 0.5)
            } else {
                (e as f32 - 0.5, 0.5 - e as f32)
            };
            let gripper = if moving { t % 2 } else { e % 2 } as f32;
            actions.push([
                0.02 * fx,
                0.02 * fy,
                -0.01 * fx,
                0.1 * fy,
                0.1 * fx,
                -0.1 * fy,
                gripper,
            ]);
        }
    }
    let proprio: Vec<Vec<f32>> = (0..actions.len())
        .map(|i| (0..8).map(|d| (i * (d + 1)) as f32 * 0.01).collect())
        .collect();
    let proprio = with_proprio.then_some(proprio.as_slice());
    write_dataset(dir, &bytes, &actions, proprio, &infos).unwrap();
}

fn options(dataset: &Path, out: &Path, steps: usize) -> TrainOptions {
    TrainOptions {
        dataset: dataset.to_path_buf(),
        out: out.to_path_buf(),
        preset: "micro".into(),
        steps,
        batch: 4,
        lr: 3e-3,
        warmup: 5,
        log_every: 1,
        eval_every: 1000,
        holdout: 0.0,
        progress: false,
        ..Default::default()
    }
}

/// With OpenVLA's random crops: a resumed run must draw the same crops.
fn cropped(options: TrainOptions) -> TrainOptions {
    TrainOptions {
        random_crop: Some(0.9),
        ..options
    }
}

fn decoder_for(dataset: &Dataset, base_vocab: usize) -> ActionDecoder {
    let config = net::config_json(
        net::preset("micro").unwrap(),
        base_vocab,
        &dataset.stats_key,
        &dataset.stats_json,
    );
    let config = OpenVlaConfig::from_json(&config.to_string()).unwrap();
    let stats: DatasetStatistics = serde_json::from_value(dataset.stats_json.clone()).unwrap();
    let norm_stats = BTreeMap::from([(STATS_KEY.to_string(), stats)]);
    ActionDecoder::new(&config, &norm_stats, None).unwrap()
}

/// The trained checkpoint in `dir` in a full-mode engine, with its base vocabulary size.
fn full_engine(dir: &Path) -> (Engine, usize) {
    let ckpt = Checkpoint::open(dir).unwrap();
    let load = gated_vla::model::LoadOptions::float(DType::F32);
    let model = OpenVla::load(&ckpt, &load, &Device::Cpu).unwrap();
    let base = model.config.base_vocab_size();
    let config = EngineConfig {
        cache: CacheConfig {
            mode: CacheMode::Full,
            ..Default::default()
        },
        ..Default::default()
    };
    (Engine::new(model, &ckpt, config).unwrap(), base)
}

#[test]
fn action_tokens_invert_the_decoder() {
    let dir = tempfile::tempdir().unwrap();
    square_dataset(dir.path(), 2, 4, true);
    let dataset = Dataset::open(dir.path(), None).unwrap();
    let built = vocab::build_tokenizer(["pick up the red cube"].into_iter(), 256).unwrap();
    let base = built.base_vocab;
    assert_eq!(base % 64, 0);
    let decoder = decoder_for(&dataset, base);
    // Every bin but the last (its edge, a = 1, shares the decoder's last center) maps back.
    for token in (base - 255)..base {
        let tokens = vec![token as u32; ACTION_DIM];
        let raw: Vec<f32> = decoder.decode(&tokens).iter().map(|&x| x as f32).collect();
        assert_eq!(
            action_tokens(&raw, &dataset.stats, base, 256),
            tokens,
            "token {token}"
        );
    }
    // Raw actions come back within one bin.
    for action in &dataset.actions {
        let tokens = action_tokens(action, &dataset.stats, base, 256);
        assert!(tokens
            .iter()
            .all(|&t| (base - 256..base).contains(&(t as usize))));
        let back = decoder.decode(&tokens);
        for d in 0..ACTION_DIM {
            let (lo, hi) = (dataset.stats.q01[d], dataset.stats.q99[d]);
            let x = (action[d] as f64).clamp(lo.min(hi), hi.max(lo));
            let bin = if d == 6 {
                2.0 / 255.0
            } else {
                (hi - lo) / 255.0
            };
            assert!(
                (back[d] - x).abs() <= bin + 1e-6,
                "dim {d}: {x} -> {:?} -> {}",
                tokens,
                back[d]
            );
        }
    }
}

#[test]
fn the_tokenizer_covers_the_prompt_words_outside_the_action_bins() {
    let dir = tempfile::tempdir().unwrap();
    let built =
        vocab::build_tokenizer(["Put the blue disc on the plate"].into_iter(), 256).unwrap();
    std::fs::write(dir.path().join("tokenizer.json"), &built.json).unwrap();
    let tokenizer =
        gated_vla::model::PromptTokenizer::from_file(&dir.path().join("tokenizer.json")).unwrap();
    let ids = tokenizer.encode("Put the blue disc on the plate").unwrap();
    assert_eq!(ids[0], 1);
    assert_eq!(*ids.last().unwrap(), tokenizer.space_id());
    assert!(
        ids.iter()
            .all(|&id| id != 0 && (id as usize) < built.base_vocab - 256),
        "{ids:?}"
    );
    // Whole words: "In", "What", "action", ... one piece each, plus punctuation.
    assert!(ids.len() < 25, "{} ids: {ids:?}", ids.len());
}

#[test]
fn overfitting_a_tiny_dataset_reproduces_its_targets_through_the_engine() {
    let data = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    square_dataset(data.path(), 2, 2, false);
    let state = train(&TrainOptions {
        batch: 2,
        lr: 5e-3,
        ..options(data.path(), out.path(), 60)
    })
    .unwrap();
    let (first, last) = (state.log[0].loss, state.log.last().unwrap().loss);
    assert!(last < 0.1 * first, "loss {first} -> {last}");
    assert_eq!(state.log.last().unwrap().token_accuracy, 1.0);

    let (mut engine, base) = full_engine(out.path());
    let dataset = Dataset::open(data.path(), None).unwrap();
    for frame in [0, 3] {
        let image = RgbImage::from_raw(224, 224, dataset.frame(frame).unwrap().to_vec()).unwrap();
        engine.reset();
        let report = engine.step(&image, dataset.instruction(frame)).unwrap();
        let targets = action_tokens(&dataset.actions[frame], &dataset.stats, base, 256);
        assert_eq!(report.token_ids, targets, "frame {frame}");
    }
}

#[test]
fn resume_continues_the_step_count_and_the_same_losses() {
    let data = tempfile::tempdir().unwrap();
    square_dataset(data.path(), 2, 3, true);
    let straight = tempfile::tempdir().unwrap();
    let whole = train(&cropped(options(data.path(), straight.path(), 6))).unwrap();

    let split = tempfile::tempdir().unwrap();
    let first = train(&TrainOptions {
        stop_at: Some(3),
        ..cropped(options(data.path(), split.path(), 6))
    })
    .unwrap();
    assert_eq!(first.step, 3);
    let resumed = train(&TrainOptions {
        resume: true,
        ..cropped(options(data.path(), split.path(), 6))
    })
    .unwrap();
    assert_eq!(resumed.step, 6);
    assert_eq!(resumed.log.len(), 6);
    let steps: Vec<usize> = resumed.log.iter().map(|l| l.step).collect();
    assert_eq!(steps, [1, 2, 3, 4, 5, 6]);
    for (a, b) in whole.log.iter().zip(&resumed.log) {
        assert!(
            (a.loss - b.loss).abs() < 1e-4 * a.loss.abs().max(1.0),
            "step {}: {} vs {}",
            a.step,
            a.loss,
            b.loss
        );
    }
    let saved: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(split.path().join("train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(saved["step"], 6);
}

#[test]
fn resume_keeps_the_vocabulary_and_refuses_data_its_weights_cannot_read() {
    let data = tempfile::tempdir().unwrap();
    square_dataset(data.path(), 3, 2, true);
    let out = tempfile::tempdir().unwrap();
    train(&TrainOptions {
        stop_at: Some(2),
        ..options(data.path(), out.path(), 4)
    })
    .unwrap();
    let tokenizer = std::fs::read(out.path().join("tokenizer.json")).unwrap();
    let episodes = data.path().join("episodes.json");
    let original = std::fs::read_to_string(&episodes).unwrap();
    let resume = |dataset: &Path| {
        train(&TrainOptions {
            resume: true,
            ..options(dataset, out.path(), 4)
        })
    };

    // Fewer words (every episode red): a vocabulary built from them would renumber the rest.
    std::fs::write(
        &episodes,
        original.replace("green", "red").replace("blue", "red"),
    )
    .unwrap();
    assert_eq!(resume(data.path()).unwrap().step, 4);
    assert_eq!(
        std::fs::read(out.path().join("tokenizer.json")).unwrap(),
        tokenizer
    );

    std::fs::write(&episodes, original.replace("green", "purple")).unwrap();
    let err = format!("{:#}", resume(data.path()).unwrap_err());
    assert!(err.contains("\"purple\""), "{err}");

    let other = tempfile::tempdir().unwrap();
    square_dataset(other.path(), 2, 3, false);
    let err = format!("{:#}", resume(other.path()).unwrap_err());
    assert!(err.contains("action statistics"), "{err}");
}

#[test]
fn fine_tuning_starts_from_the_trained_weights_and_vocabulary_with_a_schedule_of_its_own() {
    let data = tempfile::tempdir().unwrap();
    square_dataset(data.path(), 2, 3, true);
    let trained = tempfile::tempdir().unwrap();
    train(&options(data.path(), trained.path(), 20)).unwrap();

    // At a zero learning rate the fine-tune's weights stay the trained ones exactly.
    let tuned = tempfile::tempdir().unwrap();
    let fine_tune = |lr: f64| {
        train(&TrainOptions {
            init_from: Some(trained.path().to_path_buf()),
            lr,
            ..options(data.path(), tuned.path(), 3)
        })
    };
    let state = fine_tune(0.0).unwrap();
    let steps: Vec<usize> = state.log.iter().map(|l| l.step).collect();
    assert_eq!(steps, [1, 2, 3], "a schedule of its own");
    let read = |dir: &Path, file: &str| std::fs::read(dir.join(file)).unwrap();
    assert_eq!(
        read(tuned.path(), "tokenizer.json"),
        read(trained.path(), "tokenizer.json")
    );
    let weights = |dir: &Path| {
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
    };
    let (before, after) = (weights(trained.path()), weights(tuned.path()));
    assert_eq!(before.len(), after.len());
    for (name, t) in &before {
        let diff = (t - &after[name]).unwrap().abs().unwrap();
        let max = diff.flatten_all().unwrap().max(0).unwrap();
        assert_eq!(max.to_scalar::<f32>().unwrap(), 0.0, "{name} changed");
    }

    // The trained weights' loss, not a fresh model's.
    let fresh = tempfile::tempdir().unwrap();
    let scratch = train(&options(data.path(), fresh.path(), 3)).unwrap();
    assert!(
        state.log[0].loss < 0.5 * scratch.log[0].loss,
        "{} vs {}",
        state.log[0].loss,
        scratch.log[0].loss
    );

    // A directory that holds a run is resumed, not overwritten.
    let err = format!("{:#}", fine_tune(1e-3).unwrap_err());
    assert!(err.contains("already holds a training run"), "{err}");
}

/// A dataset with its statistics under two names (LIBERO's demos: the suite's OpenVLA key and the
/// simulator's) trains on the one named, and the checkpoint's `norm_stats` carries that name alone.
#[test]
fn the_statistics_key_is_chosen_and_becomes_the_checkpoints_unnorm_key() {
    let data = tempfile::tempdir().unwrap();
    square_dataset(data.path(), 2, 2, true);
    let stats_path = data.path().join("dataset_statistics.json");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
    let both = serde_json::json!({STATS_KEY: stats[STATS_KEY], "libero_spatial_no_noops": stats[STATS_KEY]});
    std::fs::write(&stats_path, both.to_string()).unwrap();

    let err = format!("{:#}", Dataset::open(data.path(), None).err().unwrap());
    assert!(
        err.contains("--stats-key") && err.contains("libero_spatial_no_noops"),
        "{err}"
    );
    let err = format!(
        "{:#}",
        Dataset::open(data.path(), Some("bridge_orig"))
            .err()
            .unwrap()
    );
    assert!(
        err.contains("\"bridge_orig\"") && err.contains(STATS_KEY),
        "{err}"
    );

    let out = tempfile::tempdir().unwrap();
    train(&TrainOptions {
        stats_key: Some("libero_spatial_no_noops".into()),
        ..options(data.path(), out.path(), 1)
    })
    .unwrap();
    let config =
        OpenVlaConfig::from_json(&std::fs::read_to_string(out.path().join("config.json")).unwrap())
            .unwrap();
    let keys: Vec<_> = config.norm_stats.keys().cloned().collect();
    assert_eq!(keys, ["libero_spatial_no_noops"]);
}

#[test]
fn oft_parallel_decoding_with_proprio_trains_from_an_openvla_checkpoint_and_runs_in_the_engine() {
    let data = tempfile::tempdir().unwrap();
    write_squares(data.path(), 2, 2, false, true);
    let openvla = tempfile::tempdir().unwrap();
    train(&options(data.path(), openvla.path(), 3)).unwrap();

    // Fine-tuned into OFT's layout: the VLA's weights kept, the proprio projector fresh.
    let oft = tempfile::tempdir().unwrap();
    let state = train(&TrainOptions {
        init_from: Some(openvla.path().to_path_buf()),
        oft_chunk: Some(2),
        proprio: true,
        batch: 4,
        lr: 3e-3,
        ..options(data.path(), oft.path(), 80)
    })
    .unwrap();
    let (first, last) = (state.log[0].loss, state.log.last().unwrap().loss);
    assert!(last < 0.1 * first, "loss {first} -> {last}");
    assert_eq!(state.log.last().unwrap().token_accuracy, 1.0);
    let oft_config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(oft.path().join("oft_config.json")).unwrap())
            .unwrap();
    assert_eq!(oft_config["chunk_size"], 2);
    assert_eq!(oft_config["use_proprio"], true);
    assert!(oft.path().join("proprio_projector.safetensors").is_file());

    // The engine's OFT pass (bidirectional, zeroed placeholders, the proprio row) gives the
    // chunk it was trained on: this frame's action and the next, the last one repeated at
    // the episode's end.
    let (mut engine, base) = full_engine(oft.path());
    let dataset = Dataset::open(data.path(), None).unwrap();
    let proprio = dataset.proprio.as_ref().unwrap();
    for frame in [0, 1, 3] {
        let image = RgbImage::from_raw(224, 224, dataset.frame(frame).unwrap().to_vec()).unwrap();
        let raw: Vec<f64> = proprio.rows[frame].iter().map(|&x| x as f64).collect();
        let observation = gated_vla::policy::engine::Observation {
            images: std::slice::from_ref(&image),
            proprio: Some(&raw),
        };
        engine.reset();
        let report = engine
            .step_observation(&observation, dataset.instruction(frame))
            .unwrap();
        let next = (frame + 1).min(dataset.episode_last(frame));
        let targets: Vec<u32> = [frame, next]
            .iter()
            .flat_map(|&i| action_tokens(&dataset.actions[i], &dataset.stats, base, 256))
            .collect();
        assert_eq!(report.token_ids, targets, "frame {frame}");
    }

    // Resuming reads the proprio projector back from its own file.
    let resumed = train(&TrainOptions {
        resume: true,
        oft_chunk: Some(2),
        proprio: true,
        batch: 4,
        lr: 3e-3,
        ..options(data.path(), oft.path(), 82)
    });
    assert!(resumed.is_ok(), "{:?}", resumed.err());
}
