//! The simulated tabletop: determinism, physics, the expert, the dataset and eval plumbing.

mod common;

use std::path::Path;

use candle_core::{DType, Device};
use common::{engine_at, fixtures};
use gated_vla::policy::static_patches::patch_similarities;
use gated_vla::policy::{CacheConfig, CacheMode, Engine, EngineConfig, StaticReference, Sweep};
use gated_vla::sim::dataset::{record, record_perturbed, DemoWriter, EpisodeRecord};
use gated_vla::sim::eval::{self, EvalOptions, Policy};
use gated_vla::sim::expert::Expert;
use gated_vla::sim::render::Renderer;
use gated_vla::sim::scene::{Scene, Shape, MAX_STEP};
use gated_vla::sim::tasks::{Place, Suite, Task};
use gated_vla::sim::EVAL_SEEDS;

/// The expert's actions until success or the step limit, without rendering.
fn expert_rollout(task: &Task) -> (Vec<[f64; 7]>, bool) {
    let mut scene = task.scene.clone();
    let mut expert = Expert::new(task.seed);
    let mut actions = Vec::new();
    while !task.success(&scene) && actions.len() < task.max_steps {
        let (a, _) = expert.act(task, &scene);
        scene.step(&a);
        actions.push(a);
    }
    (actions, task.success(&scene))
}

#[test]
fn a_seed_fixes_the_scene_the_expert_and_the_frames_but_noise_changes_every_frame() {
    for suite in Suite::ALL {
        let (a, b) = (suite.task(7), suite.task(7));
        assert_eq!(a.scene, b.scene);
        assert_eq!(a.instruction, b.instruction);
        assert_eq!(expert_rollout(&a).0, expert_rollout(&b).0);
        assert_ne!(a.scene, suite.task(8).scene, "{suite:?}: seeds must differ");
    }
    let task = Suite::Object.task(3);
    let (mut r1, mut r2) = (Renderer::new(&task.scene, 3), Renderer::new(&task.scene, 3));
    let (f1, f2) = (r1.render(&task.scene), r2.render(&task.scene));
    assert_eq!(f1, f2, "same seed, same frame");
    let next = r1.render(&task.scene);
    assert_ne!(f1, next, "sensor noise makes consecutive frames differ");
    let diff: f64 = f1
        .as_raw()
        .iter()
        .zip(next.as_raw())
        .map(|(&a, &b)| (a as f64 - b as f64).abs())
        .sum::<f64>()
        / f1.as_raw().len() as f64;
    assert!(diff > 0.5 && diff < 5.0, "noise is faint: {diff}");
}

#[test]
fn the_expert_solves_every_suite() {
    let mut lengths = Vec::new();
    for suite in Suite::ALL {
        let mut total = 0;
        for seed in (0..20).chain(EVAL_SEEDS..EVAL_SEEDS + 5) {
            let task = suite.task(seed);
            let (actions, success) = expert_rollout(&task);
            assert!(
                success,
                "{suite:?} seed {seed}: {:?} not done",
                task.instruction
            );
            total += actions.len();
        }
        lengths.push((suite, total as f64 / 25.0));
    }
    eprintln!("mean expert episode length: {lengths:?}");
}

#[test]
fn perturbed_demos_recover_and_keep_the_experts_clean_labels() {
    for suite in Suite::ALL {
        for seed in 0..3 {
            let clean = record(suite, seed);
            let demo = record_perturbed(suite, seed, 0.5);
            assert!(
                demo.success,
                "{suite:?} seed {seed}: the expert recovers from the noise"
            );
            assert_ne!(
                demo.actions, clean.actions,
                "{suite:?} seed {seed}: the noise moved the arm"
            );
            // Executed actions are up to twice the largest step; the labels never are.
            let largest = demo
                .actions
                .iter()
                .flat_map(|a| a[..3].iter().map(|v| v.abs()))
                .fold(0.0, f64::max);
            assert!(
                largest <= MAX_STEP as f64,
                "{suite:?}: label {largest} is not the expert's"
            );
        }
    }
    assert_eq!(
        record_perturbed(Suite::Goal, 4, 0.0).actions,
        record(Suite::Goal, 4).actions
    );
}

/// On how many steps of the fade's first half, where the expert decides to go, the shipped
/// policy's engine at the aggressive settings reuses the lamp's patch (keeps its unlit K/V);
/// the reusable set is taken in ascending patch order, and the lamp sits in the grid's second
/// row. Returns (reused, steps).
fn lamp_reuse_through_the_fade(
    instruction: &str,
    frames: &[image::RgbImage],
    lamp: usize,
    light: &gated_vla::sim::scene::ReadyLight,
    static_reference: StaticReference,
) -> (usize, usize) {
    let cache = CacheConfig {
        mode: CacheMode::VlaCache,
        similarity_threshold: 0.98,
        max_reused_patches: 56,
        task_relevant_patches: 8,
        reuse_layers: Some(vec![1, 2]),
        static_reference,
        ..CacheConfig::default()
    };
    let mut engine = shipped_engine(EngineConfig {
        cache,
        ..EngineConfig::default()
    });
    engine.reset();
    let deciding = light.start + 1..=light.start + light.ramp / 2;
    let mut reused = 0;
    for (t, frame) in frames.iter().enumerate() {
        let report = engine.step(frame, instruction).unwrap();
        if deciding.contains(&t) && report.reused_patch_ids.contains(&lamp) {
            reused += 1;
        }
    }
    (reused, deciding.count())
}

/// The signal suite's point: its ready light fades in so slowly that the static-patch test
/// takes its patch for unchanged at every step, though the light goes from dark to lit.
#[test]
fn the_ready_light_fades_in_under_the_static_patch_test_and_the_arm_must_wait_for_it() {
    let task = Suite::Signal.task(EVAL_SEEDS);
    let light = task
        .scene
        .ready_light
        .expect("the signal suite has a ready light");
    let mut scene = task.scene.clone();
    let mut expert = Expert::new(task.seed);
    while !scene.ready() {
        let (action, _) = expert.act(&task, &scene);
        assert_eq!(action[..3], [0.0; 3], "the expert waits for the light");
        scene.step(&action);
    }
    assert_eq!(scene.steps, light.start + light.ramp / 2);

    // The arm kept still: frames of the start scene at each step of the fade.
    let mut renderer = Renderer::new(&task.scene, task.seed);
    let mut at = |steps: usize| {
        let mut still = task.scene.clone();
        still.steps = steps;
        renderer.render(&still)
    };
    let frames: Vec<_> = (0..=light.start + light.ramp).map(&mut at).collect();
    let (unlit, lit) = (&frames[light.start], &frames[light.start + light.ramp]);
    for patch in [14, 28] {
        let over_ramp = patch_similarities(unlit, lit, patch);
        let lamp = (0..over_ramp.len())
            .min_by(|&a, &b| over_ramp[a].total_cmp(&over_ramp[b]))
            .unwrap();
        assert!(
            over_ramp[lamp] < 0.99,
            "{patch}px: unlit to lit is a change ({})",
            over_ramp[lamp]
        );
        for t in light.start + 1..=light.start + light.ramp {
            let sims = patch_similarities(&frames[t - 1], &frames[t], patch);
            assert!(
                sims[lamp] >= 0.996,
                "{patch}px, step {t}: one step of the fade looks static ({})",
                sims[lamp]
            );
        }
        if patch == 28 {
            let reuse = |reference| {
                lamp_reuse_through_the_fade(&task.instruction, &frames, lamp, &light, reference)
            };
            let (reused, steps) = reuse(StaticReference::Previous);
            assert!(
                4 * reused >= 3 * steps,
                "the lamp's patch {lamp} reused on {reused} of {steps} steps"
            );
            // Against the frame its K/V came from, the fade adds up and the lamp is computed
            // again each time it crosses the threshold (measured: on 6 of 18 steps, so its
            // K/V are at most a few steps behind the light).
            let (anchored, _) = reuse(StaticReference::Anchor);
            assert!(
                4 * (steps - anchored) >= steps,
                "anchored, the lamp's patch {lamp} reused on {anchored} of {steps} steps"
            );
        }
    }

    // Leaving before the light glows fails the episode; once it glows, the arm may go.
    let mut early = task.scene.clone();
    for _ in 0..3 {
        early.step(&[0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 0.0]);
    }
    assert!(early.steps < light.start && task.failed(&early));
    assert!(!task.failed(&task.scene));
    let mut late = scene.clone();
    late.step(&[0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 0.0]);
    late.gripper.pos[2] -= 0.05;
    assert!(!task.failed(&late), "after the light, moving is the task");
    let goal = Suite::Goal.task(0);
    let mut moved = goal.scene.clone();
    for _ in 0..3 {
        moved.step(&[0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 0.0]);
    }
    assert!(
        goal.scene.ready_light.is_none() && !goal.failed(&moved),
        "no light, no jump start"
    );
}

#[test]
fn instructions_name_the_target() {
    for seed in 0..10 {
        let task = Suite::Object.task(seed);
        let b = &task.scene.blocks[task.goals[0].block];
        let name = format!("the {} {}", b.color.name(), b.shape.name());
        assert_eq!(task.instruction, format!("put {name} in the bowl"));
        let same_look = task
            .scene
            .blocks
            .iter()
            .filter(|o| o.color == b.color && o.shape == b.shape)
            .count();
        assert_eq!(same_look, 1, "the target is the only one of its look");

        let task = Suite::Spatial.task(seed);
        let xs: Vec<f32> = task.scene.blocks.iter().map(|b| b.pos[0]).collect();
        let target = xs[task.goals[0].block];
        let other = xs[1 - task.goals[0].block];
        if task.instruction.contains("on the left") {
            assert!(target < other);
        } else {
            assert!(task.instruction.contains("on the right") && target > other);
        }
        let t = Suite::Long.task(seed);
        assert_eq!(t.goals.len(), 2);
        assert!(t.instruction.contains(" and then "));
    }
    let places: Vec<Place> = (0..30)
        .map(|s| Suite::Goal.task(s).goals[0].place)
        .collect();
    for p in [Place::Bowl, Place::Plate, Place::Lifted] {
        assert!(places.contains(&p), "the goal suite asks for {p:?}");
    }
}

fn object_scene() -> Scene {
    let mut scene = Suite::Object.task(0).scene;
    scene.blocks.truncate(1);
    scene.blocks[0].shape = Shape::Cube;
    scene.blocks[0].pos = [0.0, 0.0, 0.0];
    scene.bowl.x = -0.15;
    scene.bowl.y = 0.1;
    scene.plate.x = 0.15;
    scene.plate.y = 0.1;
    scene.gripper.pos = [0.0, 0.0, 0.03];
    scene.gripper.closed = false;
    scene
}

const CLOSE: [f64; 7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
const OPEN: [f64; 7] = [0.0; 7];

#[test]
fn closing_low_over_a_block_grasps_it_and_opening_drops_it_on_what_is_below() {
    let mut scene = object_scene();
    scene.step(&CLOSE);
    assert_eq!(scene.gripper.holding, Some(0));
    for _ in 0..5 {
        scene.step(&[0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0]);
    }
    assert!(
        (scene.gripper.pos[2] - 0.13).abs() < 1e-5,
        "clipped to 2 cm a step"
    );
    assert!(scene.blocks[0].pos[2] > 0.08, "the block goes up with it");
    // Over the bowl, then open: the block lands inside.
    let bowl = scene.bowl;
    scene.gripper.pos[0] = bowl.x;
    scene.gripper.pos[1] = bowl.y;
    scene.step(&CLOSE);
    scene.step(&OPEN);
    assert_eq!(scene.gripper.holding, None);
    assert!(scene.in_bowl(0) && !scene.on_plate(0));

    let mut scene = object_scene();
    scene.step(&CLOSE);
    let plate = scene.plate;
    scene.gripper.pos = [plate.x, plate.y, 0.1];
    scene.step(&CLOSE);
    scene.step(&OPEN);
    assert!(scene.on_plate(0));

    let mut scene = object_scene();
    scene.step(&CLOSE);
    scene.step(&[0.01, 0.0, 0.02, 0.0, 0.0, 0.0, 1.0]);
    scene.step(&OPEN);
    assert_eq!(
        scene.blocks[0].pos,
        [0.01, 0.0, 0.0],
        "dropped on the table"
    );
}

#[test]
fn a_grasp_needs_the_gripper_low_centred_and_closing() {
    let mut scene = object_scene();
    scene.gripper.pos[2] = 0.06;
    scene.step(&CLOSE);
    assert_eq!(scene.gripper.holding, None, "too high");

    let mut scene = object_scene();
    scene.gripper.pos[0] = 0.03;
    scene.step(&CLOSE);
    assert_eq!(scene.gripper.holding, None, "off centre");

    // Already closed, then lowered onto the block: no grasp without closing.
    let mut scene = object_scene();
    scene.gripper.pos[2] = 0.1;
    scene.step(&CLOSE);
    for _ in 0..5 {
        scene.step(&[0.0, 0.0, -0.02, 0.0, 0.0, 0.0, 1.0]);
    }
    assert_eq!(scene.gripper.holding, None);

    let mut scene = object_scene();
    scene.step(&[MAX_STEP as f64 * 3.0, f64::NAN, 0.0, 1.0, 1.0, 1.0, 0.4]);
    assert_eq!(scene.gripper.pos[0], MAX_STEP);
    assert_eq!(scene.gripper.pos[1], 0.0, "NaN moves nothing");
    assert!(!scene.gripper.closed, "0.4 is open");
}

#[test]
fn the_dataset_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let demos = [record(Suite::Spatial, 1), record(Suite::Long, 2)];
    let mut writer = DemoWriter::create(dir.path()).unwrap();
    for d in &demos {
        writer.push(d).unwrap();
    }
    let stats = writer.finish().unwrap();
    let n: usize = demos.iter().map(|d| d.frames.len()).sum();

    let tensors =
        candle_core::safetensors::load(dir.path().join("demos.safetensors"), &Device::Cpu).unwrap();
    let images = &tensors["images"];
    assert_eq!(images.dims(), &[n, 224, 224, 3]);
    assert_eq!(images.dtype(), DType::U8);
    assert_eq!(tensors["actions"].dims(), &[n, 7]);
    assert_eq!(tensors["actions"].dtype(), DType::F32);
    assert_eq!(tensors["episode"].dtype(), DType::U32);
    let episode: Vec<u32> = tensors["episode"].to_vec1().unwrap();
    let actions: Vec<Vec<f32>> = tensors["actions"].to_vec2().unwrap();
    let last = demos[1].frames.len() - 1;
    assert_eq!(
        images
            .get(n - 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap(),
        demos[1].frames[last].as_raw().clone()
    );
    assert_eq!(
        actions[n - 1],
        demos[1].actions[last].map(|a| a as f32).to_vec()
    );

    let episodes: Vec<EpisodeRecord> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("episodes.json")).unwrap())
            .unwrap();
    assert_eq!(episodes.len(), 2);
    assert_eq!(episodes[1].suite, "long");
    assert_eq!(episodes[1].seed, 2);
    assert_eq!(episodes[1].instruction, demos[1].task.instruction);
    assert!(episodes.iter().all(|e| e.success));
    for (i, e) in episodes.iter().enumerate() {
        assert!(episode[e.start..e.start + e.len]
            .iter()
            .all(|&x| x == i as u32));
    }
    assert_eq!(episodes[1].start + episodes[1].len, n);

    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("dataset_statistics.json")).unwrap(),
    )
    .unwrap();
    let a = &json["sim_tabletop"]["action"];
    assert_eq!(json["sim_tabletop"]["num_transitions"], n);
    assert_eq!(json["sim_tabletop"]["num_trajectories"], 2);
    let mask: Vec<bool> = serde_json::from_value(a["mask"].clone()).unwrap();
    assert_eq!(mask, [true, true, true, true, true, true, false]);
    for key in ["q01", "q99", "mean", "std", "min", "max"] {
        assert_eq!(a[key].as_array().unwrap().len(), 7, "{key}");
    }
    let s = &stats.action;
    for d in 0..7 {
        assert!(s.min[d] <= s.q01[d] && s.q01[d] <= s.q99[d] && s.q99[d] <= s.max[d]);
    }
    assert!(
        s.q01[0] < 0.0 && s.q99[0] > 0.0,
        "the expert moves both ways in x"
    );
    assert_eq!((s.min[6], s.max[6]), (0.0, 1.0), "gripper open and closed");
}

/// The embedded checkpoint: the shipped simulator policy.
fn shipped_engine(config: EngineConfig) -> Engine {
    engine_at(
        &gated_vla::runtime::embedded::checkpoint_dir().unwrap(),
        config,
    )
}

fn tiny_engine() -> Engine {
    engine_at(&fixtures().join("tiny-sharded"), EngineConfig::default())
}

fn options(out: &Path, suites: Vec<Suite>, max_steps: Option<usize>) -> EvalOptions {
    EvalOptions {
        suites,
        episodes: 1,
        sweep: Sweep {
            modes: vec![CacheMode::Full, CacheMode::VlaCache, CacheMode::Gated],
            thresholds: vec![0.3, 0.4],
            ..Sweep::default()
        },
        seed: EVAL_SEEDS,
        max_steps,
        cache: CacheConfig::default(),
        guard: eval::default_guard(),
        out: out.to_path_buf(),
        progress: false,
    }
}

#[test]
fn eval_runs_the_engine_closed_loop_and_writes_the_table_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let mut engine = tiny_engine();
    let opts = options(dir.path(), Suite::ALL.to_vec(), Some(4));
    let outcome = eval::run(
        &mut Policy::Engine(std::slice::from_mut(&mut engine)),
        &opts,
    )
    .unwrap();
    let names: Vec<&str> = outcome
        .summaries
        .iter()
        .map(|s| s.spec.name.as_str())
        .collect();
    assert_eq!(
        names,
        ["full", "vla_cache", "gated θ_m=0.3", "gated θ_m=0.4"]
    );
    let suites = Suite::ALL.len();
    assert_eq!(outcome.episodes.len(), 4 * suites);
    for e in &outcome.episodes {
        assert!(!e.steps.is_empty() && e.steps.len() <= 4);
        assert!(e.steps.iter().all(|s| s.margin.is_some() && s.tflops > 0.0));
    }
    let full = &outcome.summaries[0];
    assert_eq!(full.ratio_to_full, 1.0);
    assert_eq!(full.gate_rate, 0.0);
    assert!(outcome.summaries[1].ratio_to_full <= 1.0);
    for s in &outcome.summaries {
        assert_eq!(s.suites.len(), suites);
    }
    for file in [
        "table.md",
        "table.json",
        "accuracy_compute.png",
        "gating_trace.png",
    ] {
        assert!(dir.path().join(file).is_file(), "{file}");
    }
    let md = std::fs::read_to_string(dir.path().join("table.md")).unwrap();
    assert!(md.contains("| Method | spatial | object | goal | long | signal | Average |"));
    assert!(md.contains("| gated θ_m=0.4 |"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("table.json")).unwrap())
            .unwrap();
    assert_eq!(json["runs"].as_array().unwrap().len(), 4);
    assert_eq!(json["episodes"].as_array().unwrap().len(), 4 * suites);
}

#[test]
fn parallel_engines_give_the_same_episodes_as_one() {
    let dir = tempfile::tempdir().unwrap();
    let opts = EvalOptions {
        episodes: 3,
        ..options(dir.path(), vec![Suite::Object], Some(5))
    };
    let mut one = [tiny_engine()];
    let mut two = [tiny_engine(), tiny_engine()];
    let a = eval::run(&mut Policy::Engine(&mut one), &opts).unwrap();
    let b = eval::run(&mut Policy::Engine(&mut two), &opts).unwrap();
    let trace = |o: &eval::EvalOutcome| {
        o.episodes
            .iter()
            .map(|e| {
                let margins: Vec<_> = e.steps.iter().map(|s| (s.margin, s.gate_fired)).collect();
                (e.run.clone(), e.seed, e.success, margins)
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(a.episodes.len(), 4 * 3);
    assert_eq!(trace(&a), trace(&b));
}

#[test]
fn eval_with_the_expert_in_the_loop_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let opts = options(dir.path(), vec![Suite::Object, Suite::Long], None);
    let outcome = eval::run(&mut Policy::Expert, &opts).unwrap();
    assert_eq!(outcome.summaries.len(), 1);
    assert_eq!(outcome.summaries[0].average_success, 1.0);
    let phases: Vec<&str> = outcome.episodes[0]
        .steps
        .iter()
        .map(|s| s.phase.as_str())
        .collect();
    for p in ["approach", "grasp", "transport", "release"] {
        assert!(phases.contains(&p), "{p} in {phases:?}");
    }
    assert!(dir.path().join("gating_trace.png").is_file());
}

/// The embedded checkpoint is a trained policy, not a shape: it completes goal-suite episodes
/// it never saw (9 of these 20 when measured: see the README), where an untrained one completes
/// none. The bound leaves room for numerics that differ by machine.
#[test]
fn the_shipped_policy_solves_unseen_goal_episodes_closed_loop() {
    let dir = tempfile::tempdir().unwrap();
    let mut engine = shipped_engine(EngineConfig::default());
    let opts = EvalOptions {
        episodes: 20,
        sweep: Sweep {
            modes: vec![CacheMode::Full],
            ..Sweep::default()
        },
        ..options(dir.path(), vec![Suite::Goal], None)
    };
    let outcome = eval::run(
        &mut Policy::Engine(std::slice::from_mut(&mut engine)),
        &opts,
    )
    .unwrap();
    let solved = outcome.episodes.iter().filter(|e| e.success).count();
    assert!(solved >= 5, "{solved} of 20 goal episodes solved");
}
