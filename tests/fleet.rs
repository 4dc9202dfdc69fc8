//! Several robots on one model, each step batched: every robot decides what it would decide
//! alone (its own episode, K/V store, gate and knobs), and a robot whose step fails fails
//! alone.

mod common;

use std::sync::Arc;

use candle_core::DType;
use common::*;
use gated_vla::model::{Checkpoint, OpenVla};
use gated_vla::policy::engine::{step_batch, Observation, StepRequest};
use gated_vla::policy::{CacheConfig, CacheMode, CacheState, Engine, EngineConfig, StepReport};
use image::RgbImage;

const VARIANT: &str = "tiny-sharded";

/// A robot: its knobs, its instruction, and the step its episode is at when the batch starts.
struct Robot {
    cache: CacheConfig,
    instruction: &'static str,
    /// Steps it runs alone before the robots are batched.
    head_start: usize,
}

fn robots() -> Vec<Robot> {
    vec![
        // The gate at θ_m 1 fires at every step after the first: full inference, gated.
        Robot {
            cache: CacheConfig {
                margin_threshold: 1.0,
                ..mode(CacheMode::Gated)
            },
            instruction: "put the block in the bowl",
            head_start: 0,
        },
        Robot {
            cache: mode(CacheMode::VlaCache),
            instruction: "push the blue block to the left of the red bowl",
            head_start: 2,
        },
        Robot {
            cache: mode(CacheMode::Full),
            instruction: "open the drawer",
            head_start: 1,
        },
    ]
}

fn engines(ckpt: &Checkpoint, model: &Arc<OpenVla>, robots: &[Robot]) -> Vec<Engine> {
    let unnorm_key = reference(VARIANT).unnorm_key;
    robots
        .iter()
        .map(|r| {
            let config = EngineConfig {
                cache: r.cache.clone(),
                preprocessing: Default::default(),
                unnorm_key: Some(unnorm_key.clone()),
            };
            Engine::new(Arc::clone(model), ckpt, config).unwrap()
        })
        .collect()
}

/// Robot `r`'s frame at its episode step `t`: the fixture frames, each robot on its own turn
/// through them (frames repeat, so the cached robots reuse).
fn frame(all: &[RgbImage], r: usize, t: usize) -> RgbImage {
    all[(t / 2 + r) % all.len()].clone()
}

fn batched_step(
    engines: &mut [Engine],
    frames: &[RgbImage],
    robots: &[Robot],
) -> Vec<anyhow::Result<StepReport>> {
    let mut batch: Vec<(&mut Engine, StepRequest)> = engines
        .iter_mut()
        .zip(frames)
        .zip(robots)
        .map(|((engine, frame), robot)| {
            let request = StepRequest {
                observation: Observation {
                    images: std::slice::from_ref(frame),
                    proprio: None,
                },
                instruction: robot.instruction,
            };
            (engine, request)
        })
        .collect();
    step_batch(&mut batch)
}

/// Each robot alone and all of them batched, on the same frames, over `steps` batched
/// steps: the batched reports and the lone ones.
fn run_both(dtype: DType, steps: usize) -> (Vec<Vec<StepReport>>, Vec<Vec<StepReport>>) {
    let (ckpt, model) = load(VARIANT, dtype);
    let model = Arc::new(model);
    let robots = robots();
    let all = frames(&reference(VARIANT));
    let mut alone = engines(&ckpt, &model, &robots);
    let mut batched = engines(&ckpt, &model, &robots);
    for (r, robot) in robots.iter().enumerate() {
        for t in 0..robot.head_start {
            let f = frame(&all, r, t);
            alone[r].step(&f, robot.instruction).unwrap();
            batched[r].step(&f, robot.instruction).unwrap();
        }
    }
    let (mut lone_reports, mut batch_reports) = (Vec::new(), Vec::new());
    for step in 0..steps {
        let frames: Vec<RgbImage> = robots
            .iter()
            .enumerate()
            .map(|(r, robot)| frame(&all, r, robot.head_start + step))
            .collect();
        lone_reports.push(
            alone
                .iter_mut()
                .zip(&frames)
                .zip(&robots)
                .map(|((e, f), robot)| e.step(f, robot.instruction).unwrap())
                .collect::<Vec<_>>(),
        );
        batch_reports.push(
            batched_step(&mut batched, &frames, &robots)
                .into_iter()
                .map(Result::unwrap)
                .collect::<Vec<_>>(),
        );
    }
    (lone_reports, batch_reports)
}

fn assert_batched_equals_alone(dtype: DType, margin_tolerance: f32) {
    let (alone, batched) = run_both(dtype, 6);
    let mut states_together = Vec::new();
    let mut largest = 0f32;
    for (step, (lone, batch)) in alone.iter().zip(&batched).enumerate() {
        for (r, (a, b)) in lone.iter().zip(batch).enumerate() {
            assert_eq!(b.batch_size, 3, "robot {r} ran in a batch of 3");
            assert_eq!(a.batch_size, 1);
            assert_eq!(
                (a.episode, a.step),
                (b.episode, b.step),
                "robot {r} step {step}"
            );
            assert_eq!(a.token_ids, b.token_ids, "robot {r} step {step}: tokens");
            assert_eq!(a.cache_state, b.cache_state, "robot {r} step {step}");
            assert_eq!(
                a.reused_patch_ids, b.reused_patch_ids,
                "robot {r} step {step}"
            );
            for (x, y) in a.token_margins.iter().zip(&b.token_margins) {
                largest = largest.max((x - y).abs());
                assert!(
                    (x - y).abs() <= margin_tolerance,
                    "robot {r} step {step}: margin {x} alone, {y} batched"
                );
            }
            assert_eq!(a.action, b.action, "robot {r} step {step}: action");
        }
        states_together.push((batch[0].cache_state, batch[1].cache_state));
    }
    assert!(
        states_together.contains(&(CacheState::Invalidated, CacheState::Reused)),
        "one gated robot and one reusing robot must share a batch: {states_together:?}"
    );
    println!("{dtype:?}: largest margin difference, batched against alone: {largest:.2e}");
    // The robots stayed at their own episode steps.
    let last = batched.last().unwrap();
    assert_eq!(
        last.iter().map(|r| r.step).collect::<Vec<_>>(),
        vec![5, 7, 6]
    );
}

#[test]
fn batched_robots_decide_as_they_would_alone_in_f32() {
    assert_batched_equals_alone(DType::F32, 1e-4);
}

/// candle's f16 GEMM rounds a row differently with the rows beside it (a lone row and the
/// same row among others differ by a few f16 ulps), so f16 holds the margins to f16's
/// precision, not to f32's.
#[test]
fn batched_robots_decide_as_they_would_alone_in_f16() {
    assert_batched_equals_alone(DType::F16, 5e-2);
}

#[test]
fn a_robot_whose_step_fails_fails_alone() {
    let (ckpt, model) = load(VARIANT, DType::F32);
    let model = Arc::new(model);
    let robots = robots();
    let all = frames(&reference(VARIANT));
    let mut alone = engines(&ckpt, &model, &robots);
    let mut batched = engines(&ckpt, &model, &robots);
    let frames: Vec<RgbImage> = (0..3).map(|r| frame(&all, r, 0)).collect();
    // Robot 1 sends two images to a one-camera checkpoint.
    let two = [frames[1].clone(), frames[1].clone()];
    let mut batch: Vec<(&mut Engine, StepRequest)> = batched
        .iter_mut()
        .zip(&frames)
        .zip(&robots)
        .enumerate()
        .map(|(r, ((engine, frame), robot))| {
            let images = if r == 1 {
                &two[..]
            } else {
                std::slice::from_ref(frame)
            };
            let observation = Observation {
                images,
                proprio: None,
            };
            let request = StepRequest {
                observation,
                instruction: robot.instruction,
            };
            (engine, request)
        })
        .collect();
    let reports = step_batch(&mut batch);
    drop(batch);
    let error = reports[1].as_ref().unwrap_err().to_string();
    assert!(error.contains("1 image(s) per step, got 2"), "{error}");
    for r in [0, 2] {
        let lone = alone[r].step(&frames[r], robots[r].instruction).unwrap();
        let report = reports[r].as_ref().unwrap();
        assert_eq!(report.token_ids, lone.token_ids, "robot {r}");
        assert_eq!(
            report.batch_size, 2,
            "robot {r} ran with the other healthy robot"
        );
    }
    // The failed robot goes on at its next frame.
    let next = batched_step(&mut batched, &frames, &robots);
    assert!(next.iter().all(Result::is_ok));
}
