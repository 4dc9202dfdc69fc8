//! A procedural tabletop for closed-loop evidence: a seeded scene with blocks, a bowl, a plate
//! and a gripper ([`scene`]), a camera ([`render`]), LIBERO-like task suites ([`tasks`]), a
//! scripted expert ([`expert`]), a demo dataset writer ([`dataset`]) and closed-loop evaluation
//! of the policy engine, or of a running node over DDS ([`ros`]) ([`eval`], [`plots`]).
//!
//! Actions are the node's 7-DoF end-effector deltas `[dx, dy, dz, droll, dpitch, dyaw,
//! gripper]`: translations in metres per step, clipped to [`scene::MAX_STEP`]; rotations are
//! ignored (the expert sends zeros); the gripper is absolute, `>= 0.5` closes it.
//!
//! Seeds: demos for training use seeds from [`TRAIN_SEEDS`], evaluation from [`EVAL_SEEDS`],
//! so no evaluated layout was seen in training.

pub mod dataset;
pub mod eval;
pub mod expert;
pub mod plots;
pub mod render;
pub mod results;
pub mod ros;
pub mod scene;
pub mod tasks;

/// Seeds of the training demos start here (`gvla sim demos --seed 0`).
pub const TRAIN_SEEDS: u64 = 0;
/// Seeds of the evaluation episodes start here (`gvla sim eval --seed 1000000`).
pub const EVAL_SEEDS: u64 = 1_000_000;
/// Seeds for choosing checkpoints and θ_m start here (`gvla calibrate --sim`), apart from
/// both: what is chosen on them is then reported on the evaluation seeds.
pub const SELECTION_SEEDS: u64 = 2_000_000;

/// Key of the dataset statistics, and so of the trained checkpoint's `norm_stats`.
pub const DATASET_NAME: &str = "sim_tabletop";

/// Steps between the demo episode's frames: they span approach, grasp and transport.
const DEMO_FRAME_STRIDE: usize = 6;
const DEMO_FRAMES: usize = 6;

/// The embedded policy's demo episode: the scripted expert on the first evaluation layout of
/// the object suite (never seen in training), every few steps.
pub struct DemoEpisode {
    pub instruction: String,
    pub frames: Vec<image::RgbImage>,
}

pub fn demo_episode() -> DemoEpisode {
    let demo = dataset::record(tasks::Suite::Object, EVAL_SEEDS);
    let frames = demo
        .frames
        .into_iter()
        .step_by(DEMO_FRAME_STRIDE)
        .take(DEMO_FRAMES)
        .collect();
    DemoEpisode {
        instruction: demo.task.instruction,
        frames,
    }
}
