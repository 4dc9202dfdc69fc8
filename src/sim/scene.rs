//! Scene state and dynamics: blocks, a bowl, a plate, static distractors and a gripper.
//! Coordinates in metres: x to the camera's right, y away from it, z up from the table.

use serde::Serialize;

use crate::action::{ACTION_DIM, GRIPPER};

/// Largest translation per step, per axis.
pub const MAX_STEP: f32 = 0.02;
/// Reach of the gripper, in x, y and z.
pub const WORKSPACE: [[f32; 2]; 3] = [[-0.22, 0.22], [-0.15, 0.17], [0.005, 0.25]];
/// How far (in xy) the gripper may be from a block's centre and still grasp it.
pub const GRASP_RADIUS: f32 = 0.02;
/// Top of the plate and floor of the bowl, where released blocks land.
pub const PLATE_TOP: f32 = 0.012;
pub const BOWL_FLOOR: f32 = 0.01;
pub const BOWL_RIM: f32 = 0.045;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    Cube,
    Disc,
}

impl Shape {
    pub fn name(self) -> &'static str {
        match self {
            Self::Cube => "cube",
            Self::Disc => "disc",
        }
    }

    /// Side of the cube or diameter of the disc.
    pub fn width(self) -> f32 {
        match self {
            Self::Cube => 0.05,
            Self::Disc => 0.056,
        }
    }

    pub fn height(self) -> f32 {
        match self {
            Self::Cube => 0.05,
            Self::Disc => 0.03,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Color {
    Red,
    Green,
    Blue,
    Yellow,
    Purple,
}

impl Color {
    pub const ALL: [Color; 5] = [
        Self::Red,
        Self::Green,
        Self::Blue,
        Self::Yellow,
        Self::Purple,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Red => "red",
            Self::Green => "green",
            Self::Blue => "blue",
            Self::Yellow => "yellow",
            Self::Purple => "purple",
        }
    }

    pub fn rgb(self) -> [f32; 3] {
        match self {
            Self::Red => [200.0, 40.0, 35.0],
            Self::Green => [40.0, 165.0, 60.0],
            Self::Blue => [40.0, 80.0, 200.0],
            Self::Yellow => [225.0, 195.0, 40.0],
            Self::Purple => [140.0, 60.0, 170.0],
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Block {
    pub color: Color,
    pub shape: Shape,
    /// Centre of the footprint, at the bottom face.
    pub pos: [f32; 3],
}

/// A round receptacle (bowl or plate) on the table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Receptacle {
    pub x: f32,
    pub y: f32,
    pub radius: f32,
}

impl Receptacle {
    pub fn contains(&self, x: f32, y: f32, margin: f32) -> bool {
        (x - self.x).hypot(y - self.y) < self.radius - margin
    }
}

/// Objects that are only seen: they cannot be grasped and nothing lands on them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Distractor {
    /// A flat mat: centre, half sizes, colour.
    Mat {
        x: f32,
        y: f32,
        half: [f32; 2],
        rgb: [f32; 3],
    },
    /// A standing can: centre, radius, height, colour.
    Can {
        x: f32,
        y: f32,
        radius: f32,
        height: f32,
        rgb: [f32; 3],
    },
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Gripper {
    /// Fingertip centre.
    pub pos: [f32; 3],
    pub closed: bool,
    /// Index of the block held.
    pub holding: Option<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scene {
    pub blocks: Vec<Block>,
    pub bowl: Receptacle,
    pub plate: Receptacle,
    pub distractors: Vec<Distractor>,
    pub gripper: Gripper,
    /// Per-episode lighting: overall gain, per-channel tint and light direction in the
    /// image plane, used by the renderer.
    pub light_gain: f32,
    pub light_tint: [f32; 3],
    pub light_dir: [f32; 2],
    /// The signal suite's ready light; None elsewhere.
    pub ready_light: Option<ReadyLight>,
    pub steps: usize,
}

/// A ready light on the table, like a work cell's go lamp: unlit until step `start`, then
/// it fades in over `ramp` steps, so that consecutive frames differ by a sliver of its
/// contrast (a slow drift of light). The arm must wait for it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReadyLight {
    pub start: usize,
    pub ramp: usize,
}

impl ReadyLight {
    /// Brightness at step `steps`: 0 dark, 1 fully lit.
    pub fn level(&self, steps: usize) -> f32 {
        (steps.saturating_sub(self.start) as f32 / self.ramp as f32).min(1.0)
    }
}

impl Scene {
    /// Light level of the ready light; None when the scene has none.
    pub fn ready_level(&self) -> Option<f32> {
        self.ready_light.map(|light| light.level(self.steps))
    }

    /// Whether the arm may go: no ready light, or one at least half lit.
    pub fn ready(&self) -> bool {
        self.ready_level().is_none_or(|level| level >= 0.5)
    }

    /// Height of whatever a block centred at (x, y) rests on.
    pub fn support_height(&self, x: f32, y: f32) -> f32 {
        if self.bowl.contains(x, y, 0.0) {
            BOWL_FLOOR
        } else if self.plate.contains(x, y, 0.0) {
            PLATE_TOP
        } else {
            0.0
        }
    }

    /// Applies one 7-DoF action; rotations are ignored.
    pub fn step(&mut self, action: &[f64]) {
        assert!(
            action.len() >= ACTION_DIM,
            "a {ACTION_DIM}-DoF action, got {}",
            action.len()
        );
        for axis in 0..3 {
            let delta = (action[axis] as f32).clamp(-MAX_STEP, MAX_STEP);
            let delta = if delta.is_finite() { delta } else { 0.0 };
            let [lo, hi] = WORKSPACE[axis];
            self.gripper.pos[axis] = (self.gripper.pos[axis] + delta).clamp(lo, hi);
        }
        let close = action[GRIPPER] >= 0.5;
        if close && !self.gripper.closed {
            self.gripper.holding = self.graspable(self.gripper.pos);
        } else if !close {
            if let Some(i) = self.gripper.holding.take() {
                let [x, y, _] = self.blocks[i].pos;
                self.blocks[i].pos[2] = self.support_height(x, y);
            }
        }
        let g = &mut self.gripper;
        g.closed = close;
        if let Some(i) = g.holding {
            let b = &mut self.blocks[i];
            // The fingers hold the block at mid-height; it cannot sink into the table.
            let half = 0.5 * b.shape.height();
            g.pos[2] = g.pos[2].max(half);
            b.pos = [g.pos[0], g.pos[1], g.pos[2] - half];
        }
        self.steps += 1;
    }

    /// The block a closing gripper at `tip` would pick up: centred under it, tip between its
    /// bottom and 80% of its height.
    fn graspable(&self, tip: [f32; 3]) -> Option<usize> {
        self.blocks
            .iter()
            .enumerate()
            .filter(|(_, b)| {
                (b.pos[0] - tip[0]).hypot(b.pos[1] - tip[1]) < GRASP_RADIUS
                    && tip[2] <= b.pos[2] + 0.8 * b.shape.height()
            })
            .min_by(|a, b| {
                let d = |b: &Block| (b.pos[0] - tip[0]).hypot(b.pos[1] - tip[1]);
                d(a.1).total_cmp(&d(b.1))
            })
            .map(|(i, _)| i)
    }

    pub fn held(&self, block: usize) -> bool {
        self.gripper.holding == Some(block)
    }

    pub fn in_bowl(&self, block: usize) -> bool {
        let b = &self.blocks[block];
        !self.held(block) && self.bowl.contains(b.pos[0], b.pos[1], 0.01) && b.pos[2] < 0.03
    }

    pub fn on_plate(&self, block: usize) -> bool {
        let b = &self.blocks[block];
        !self.held(block) && self.plate.contains(b.pos[0], b.pos[1], 0.005) && b.pos[2] < 0.03
    }

    /// Held with its bottom at least 8 cm above the table.
    pub fn lifted(&self, block: usize) -> bool {
        self.held(block) && self.blocks[block].pos[2] > 0.08
    }
}
