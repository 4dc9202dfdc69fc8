//! Where replay's episodes begin: at a changed instruction, as in the node, or at every
//! instruction message (`--episode-per-instruction`, the LIBERO bridge's bags, whose
//! consecutive episodes of a task share their text).

use gated_vla::policy::{CacheMode, Sweep};
use gated_vla::replay::bag::write::{write_episodes, Episode};
use gated_vla::replay::{replay, ReplayOptions};
use gated_vla::ros::{INSTRUCTION_TOPIC, PROPRIO_TOPIC, WRIST_TOPIC};
use gated_vla::runtime::{EngineSpec, GuardConfig};
use image::RgbImage;

const TASK: &str = "pick up the black bowl and place it on the plate";

fn frame(k: u32) -> RgbImage {
    RgbImage::from_fn(64, 64, |x, y| {
        image::Rgb([(x * 4) as u8, (y * 4) as u8, (k * 40) as u8])
    })
}

/// The steps' numbers within their episodes, and their episode numbers, over a bag of two
/// three-frame episodes of one task.
fn steps(dir: &std::path::Path, episode_per_instruction: bool) -> (Vec<u64>, Vec<u64>) {
    let bag = dir.join("two_episodes.mcap");
    let episodes: Vec<Episode> = (0..2)
        .map(|e| Episode {
            instruction: TASK.into(),
            frames: (0..3).map(|k| frame(3 * e + k)).collect(),
        })
        .collect();
    write_episodes(&bag, &episodes, "/camera/image_raw", INSTRUCTION_TOPIC).unwrap();
    let mut engine = EngineSpec::default().build().unwrap();
    let opts = ReplayOptions {
        bag,
        out: dir.join(format!("replay_{episode_per_instruction}")),
        sweep: Sweep {
            modes: vec![CacheMode::Full],
            ..Sweep::default()
        },
        trace_threshold: 0.65,
        image_topic: None,
        instruction_topic: INSTRUCTION_TOPIC.into(),
        wrist_topic: WRIST_TOPIC.into(),
        proprio_topic: PROPRIO_TOPIC.into(),
        max_sync_skew: 0.1,
        instruction: None,
        episode_per_instruction,
        max_image_pixels: 1 << 20,
        cache: engine.cache_config().clone(),
        guard: GuardConfig::default(),
        overlays: None,
    };
    let outcome = replay(&mut engine, &opts).unwrap();
    assert!(outcome.fault.is_none(), "{:?}", outcome.fault);
    let report = |f: fn(&gated_vla::policy::StepReport) -> u64| {
        outcome.runs[0]
            .steps
            .iter()
            .map(|s| f(&s.record.report))
            .collect()
    };
    (report(|r| r.step), report(|r| r.episode))
}

#[test]
fn a_repeated_instruction_starts_an_episode_only_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let (steps_on_change, _) = steps(dir.path(), false);
    assert_eq!(
        steps_on_change,
        [0, 1, 2, 3, 4, 5],
        "the node's rule: one episode"
    );
    let (steps_each, episodes) = steps(dir.path(), true);
    assert_eq!(steps_each, [0, 1, 2, 0, 1, 2]);
    assert_ne!(
        episodes[2], episodes[3],
        "the second instruction starts a new episode"
    );
}
