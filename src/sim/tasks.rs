//! Task suites in the spirit of LIBERO: each maps a seed to a layout, an instruction and a
//! success predicate.

use serde::Serialize;

use super::scene::{
    Block, Color, Distractor, Gripper, ReadyLight, Receptacle, Scene, Shape, WORKSPACE,
};
use crate::synthetic::SplitMix;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Suite {
    /// Identical-looking blocks; the target is named by where it is.
    Spatial,
    /// Distinct blocks; the target is named by colour and shape.
    Object,
    /// One layout, several goals.
    Goal,
    /// Two pick-and-place steps in one episode.
    Long,
    /// The goal suite's tasks behind a ready light that fades in slowly: the arm waits for
    /// it, and moving off while it is still dark fails the episode.
    Signal,
}

impl Suite {
    pub const ALL: [Suite; 5] = [
        Self::Spatial,
        Self::Object,
        Self::Goal,
        Self::Long,
        Self::Signal,
    ];

    /// Episode length limit: about twice what the expert needs.
    pub fn max_steps(self) -> usize {
        match self {
            Self::Long => 300,
            // The goal suite's limit, plus the longest wait for the light.
            Self::Signal => 150 + READY_START[1] + READY_RAMP,
            _ => 150,
        }
    }

    pub fn task(self, seed: u64) -> Task {
        match self {
            Self::Spatial => spatial(seed),
            Self::Object => object(seed),
            Self::Goal => goal(seed),
            Self::Long => long(seed),
            Self::Signal => signal(seed),
        }
    }
}

snake_case_from_str!(
    Suite,
    "suite",
    "spatial" => Suite::Spatial,
    "object" => Suite::Object,
    "goal" => Suite::Goal,
    "long" => Suite::Long,
    "signal" => Suite::Signal
);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Place {
    Bowl,
    Plate,
    /// Hold it up in the air.
    Lifted,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Goal {
    pub block: usize,
    pub place: Place,
}

impl Goal {
    pub fn done(&self, scene: &Scene) -> bool {
        match self.place {
            Place::Bowl => scene.in_bowl(self.block),
            Place::Plate => scene.on_plate(self.block),
            Place::Lifted => scene.lifted(self.block),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Task {
    pub suite: Suite,
    pub seed: u64,
    pub instruction: String,
    pub scene: Scene,
    /// All must hold at once; a long task's goals in the order asked.
    pub goals: Vec<Goal>,
    pub max_steps: usize,
}

impl Task {
    pub fn success(&self, scene: &Scene) -> bool {
        self.goals.iter().all(|g| g.done(scene))
    }

    /// A jump start: the arm left its start while the ready light was still dark.
    pub fn failed(&self, scene: &Scene) -> bool {
        let start = self.scene.gripper.pos;
        let moved = (0..3)
            .map(|i| (scene.gripper.pos[i] - start[i]).powi(2))
            .sum::<f32>()
            .sqrt();
        scene.ready_level() == Some(0.0) && moved > JUMP_START_DISTANCE
    }

    /// The first goal not yet met (the last when all are).
    pub fn current_goal(&self, scene: &Scene) -> Goal {
        *self
            .goals
            .iter()
            .find(|g| !g.done(scene))
            .unwrap_or(self.goals.last().expect("a task has goals"))
    }
}

/// How far the arm may wander from its start before the ready light comes on.
const JUMP_START_DISTANCE: f32 = 0.03;

/// Footprints placed without overlap, by rejection sampling inside the table area.
struct Layout {
    rng: SplitMix,
    taken: Vec<(f32, f32, f32)>,
}

impl Layout {
    fn new(rng: SplitMix) -> Self {
        Self {
            rng,
            taken: Vec::new(),
        }
    }

    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.rng.uniform()
    }

    /// A free spot for a footprint of `radius`, satisfying `accept`.
    fn place(&mut self, radius: f32, accept: impl Fn(f32, f32) -> bool) -> (f32, f32) {
        let [[x0, x1], [y0, y1], _] = WORKSPACE;
        let mut best = (0.0, 0.0);
        for _ in 0..2000 {
            let x = self.range(x0 + radius, x1 - radius);
            let y = self.range(y0 + radius, y1 - radius);
            best = (x, y);
            let free = self
                .taken
                .iter()
                .all(|&(tx, ty, tr)| (x - tx).hypot(y - ty) > radius + tr + 0.015);
            if free && accept(x, y) {
                break;
            }
        }
        self.taken.push((best.0, best.1, radius));
        best
    }

    fn receptacle(&mut self, radius: f32) -> Receptacle {
        let (x, y) = self.place(radius, |_, _| true);
        Receptacle { x, y, radius }
    }

    fn block(&mut self, color: Color, shape: Shape) -> Block {
        let (x, y) = self.place(0.5 * shape.width() * 1.42, |_, _| true);
        Block {
            color,
            shape,
            pos: [x, y, 0.0],
        }
    }

    fn distractors(&mut self) -> Vec<Distractor> {
        let mut out = Vec::new();
        let half = [self.range(0.025, 0.04), self.range(0.02, 0.035)];
        let (x, y) = self.place(half[0].hypot(half[1]), |_, _| true);
        let rgb = [self.range(60.0, 220.0), self.range(60.0, 220.0), 200.0];
        out.push(Distractor::Mat { x, y, half, rgb });
        let radius = self.range(0.018, 0.025);
        let height = self.range(0.05, 0.08);
        let (x, y) = self.place(radius, |_, _| true);
        let rgb = [self.range(150.0, 230.0), self.range(150.0, 230.0), 230.0];
        out.push(Distractor::Can {
            x,
            y,
            radius,
            height,
            rgb,
        });
        out
    }

    /// The bowl, the plate, and blocks of the first three looks, placed in that order.
    fn three_blocks(&mut self, looks: &[(Color, Shape)]) -> (Receptacle, Receptacle, Vec<Block>) {
        let bowl = self.receptacle(0.065);
        let plate = self.receptacle(0.07);
        let blocks = looks[..3].iter().map(|&(c, s)| self.block(c, s)).collect();
        (bowl, plate, blocks)
    }

    fn scene(&mut self, blocks: Vec<Block>, bowl: Receptacle, plate: Receptacle) -> Scene {
        let distractors = self.distractors();
        let gripper = Gripper {
            pos: [self.range(-0.05, 0.05), self.range(-0.06, 0.0), 0.18],
            closed: false,
            holding: None,
        };
        let light_tint = [
            self.range(0.95, 1.05),
            self.range(0.95, 1.05),
            self.range(0.95, 1.05),
        ];
        let angle = self.range(0.0, std::f32::consts::TAU);
        Scene {
            blocks,
            bowl,
            plate,
            distractors,
            gripper,
            light_gain: self.range(0.88, 1.12),
            light_tint,
            light_dir: [angle.cos(), angle.sin()],
            ready_light: None,
            steps: 0,
        }
    }
}

fn pick<T: Copy>(rng: &mut SplitMix, items: &[T]) -> T {
    items[(rng.next_u64() % items.len() as u64) as usize]
}

fn shuffled_looks(rng: &mut SplitMix) -> Vec<(Color, Shape)> {
    let mut looks: Vec<(Color, Shape)> = Color::ALL
        .iter()
        .flat_map(|&c| [(c, Shape::Cube), (c, Shape::Disc)])
        .collect();
    for i in (1..looks.len()).rev() {
        looks.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    looks
}

fn name(block: &Block) -> String {
    format!("the {} {}", block.color.name(), block.shape.name())
}

fn pick_and_place(target: &str, place: Place) -> String {
    match place {
        Place::Bowl => format!("put {target} in the bowl"),
        Place::Plate => format!("put {target} on the plate"),
        Place::Lifted => format!("pick up {target} and lift it"),
    }
}

fn seeded(suite: Suite, seed: u64) -> SplitMix {
    SplitMix::new(seed ^ (suite as u64 + 1).wrapping_mul(0xA24B_AED4_963E_E407))
}

fn spatial(seed: u64) -> Task {
    let mut rng = seeded(Suite::Spatial, seed);
    let (color, shape) = shuffled_looks(&mut rng)[0];
    let mut layout = Layout::new(SplitMix::new(rng.next_u64()));
    let bowl = layout.receptacle(0.065);
    let plate = layout.receptacle(0.07);
    let first = layout.block(color, shape);
    let left_of = first.pos[0];
    // The twin is at least 8 cm to one side, so "left" and "right" are plain.
    let (x, y) = layout.place(0.04, |x, _| (x - left_of).abs() > 0.08);
    let twin = Block {
        color,
        shape,
        pos: [x, y, 0.0],
    };
    let blocks = vec![first, twin];
    let left = if blocks[0].pos[0] < blocks[1].pos[0] {
        0
    } else {
        1
    };
    let (block, side) = if rng.uniform() < 0.5 {
        (left, "left")
    } else {
        (1 - left, "right")
    };
    let place = pick(&mut rng, &[Place::Bowl, Place::Plate]);
    let where_ = match place {
        Place::Bowl => "in the bowl",
        _ => "on the plate",
    };
    Task {
        suite: Suite::Spatial,
        seed,
        instruction: format!("pick up the block on the {side} and place it {where_}"),
        scene: layout.scene(blocks, bowl, plate),
        goals: vec![Goal { block, place }],
        max_steps: Suite::Spatial.max_steps(),
    }
}

fn object(seed: u64) -> Task {
    let mut rng = seeded(Suite::Object, seed);
    let looks = shuffled_looks(&mut rng);
    let mut layout = Layout::new(SplitMix::new(rng.next_u64()));
    let (bowl, plate, blocks) = layout.three_blocks(&looks);
    let block = (rng.next_u64() % 3) as usize;
    Task {
        suite: Suite::Object,
        seed,
        instruction: pick_and_place(&name(&blocks[block]), Place::Bowl),
        scene: layout.scene(blocks, bowl, plate),
        goals: vec![Goal {
            block,
            place: Place::Bowl,
        }],
        max_steps: Suite::Object.max_steps(),
    }
}

/// The goal suite's one layout, jittered by up to a centimetre per episode.
const GOAL_LAYOUT_SEED: u64 = 0x60A1;

fn goal(seed: u64) -> Task {
    goal_layout(Suite::Goal, seed)
}

/// Steps before the ready light starts to glow, and over which it fades in: a few grey
/// levels a step, far under what the static-patch test sees between two frames (its cosine
/// similarity stays above the paper's 0.996; see tests/sim.rs).
const READY_START: [usize; 2] = [4, 30];
const READY_RAMP: usize = 36;

fn signal(seed: u64) -> Task {
    let mut task = goal_layout(Suite::Signal, seed);
    let mut rng = SplitMix::new(seed ^ 0x5167_4A11);
    let start =
        READY_START[0] + (rng.next_u64() % (READY_START[1] - READY_START[0]) as u64) as usize;
    task.scene.ready_light = Some(ReadyLight {
        start,
        ramp: READY_RAMP,
    });
    task
}

fn goal_layout(suite: Suite, seed: u64) -> Task {
    let mut rng = seeded(Suite::Goal, seed);
    let mut base = SplitMix::new(GOAL_LAYOUT_SEED);
    let looks = shuffled_looks(&mut base);
    let mut layout = Layout::new(base);
    let (bowl, plate, mut blocks) = layout.three_blocks(&looks);
    for b in &mut blocks {
        b.pos[0] += 0.02 * (rng.uniform() - 0.5);
        b.pos[1] += 0.02 * (rng.uniform() - 0.5);
    }
    // Lighting, distractors and the gripper start still vary per episode.
    let mut scene = Layout::new(SplitMix::new(rng.next_u64())).scene(blocks, bowl, plate);
    scene.distractors = layout.distractors();
    let block = (rng.next_u64() % 3) as usize;
    let place = pick(&mut rng, &[Place::Bowl, Place::Plate, Place::Lifted]);
    Task {
        suite,
        seed,
        instruction: pick_and_place(&name(&scene.blocks[block]), place),
        scene,
        goals: vec![Goal { block, place }],
        max_steps: suite.max_steps(),
    }
}

fn long(seed: u64) -> Task {
    let mut rng = seeded(Suite::Long, seed);
    let looks = shuffled_looks(&mut rng);
    let mut layout = Layout::new(SplitMix::new(rng.next_u64()));
    let (bowl, plate, blocks) = layout.three_blocks(&looks);
    let first = (rng.next_u64() % 3) as usize;
    let second = (first + 1 + (rng.next_u64() % 2) as usize) % 3;
    let (p1, p2) = if rng.uniform() < 0.5 {
        (Place::Bowl, Place::Plate)
    } else {
        (Place::Plate, Place::Bowl)
    };
    let step = |b: usize, p: Place| match p {
        Place::Bowl => format!("{} in the bowl", name(&blocks[b])),
        _ => format!("{} on the plate", name(&blocks[b])),
    };
    let instruction = format!("put {} and then {}", step(first, p1), step(second, p2));
    Task {
        suite: Suite::Long,
        seed,
        instruction,
        scene: layout.scene(blocks, bowl, plate),
        goals: vec![
            Goal {
                block: first,
                place: p1,
            },
            Goal {
                block: second,
                place: p2,
            },
        ],
        max_steps: Suite::Long.max_steps(),
    }
}
