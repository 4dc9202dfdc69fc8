//! The scripted expert: reads the true scene state and moves above the target, descends,
//! closes, lifts, carries, lowers, opens and lifts again; per-episode noise varies its hover
//! height and aim, so no two demos are the same. Its speed is fixed and its steps carry no
//! noise: a moving step is then always the same action token, which a policy can learn
//! from one frame (per-step noise or per-episode speeds are invisible in a frame and only
//! blur the targets).

use serde::Serialize;

use super::scene::{Scene, BOWL_FLOOR, MAX_STEP, PLATE_TOP};
use super::tasks::{Place, Task};
use crate::action::{ACTION_DIM, GRIPPER};
use crate::synthetic::SplitMix;

/// Distance at which a waypoint counts as reached.
const REACHED: f32 = 0.004;
/// Share of the scene's largest step the expert takes.
const SPEED: f32 = 0.8;
/// Steps the gripper waits, still, to close or open.
const GRIPPER_STEPS: usize = 2;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Still, until the ready light is on (the signal suite).
    Wait,
    Approach,
    Descend,
    Grasp,
    Lift,
    Transport,
    Lower,
    Release,
    Retreat,
    Done,
}

impl Phase {
    pub fn name(self) -> &'static str {
        match self {
            Self::Wait => "wait",
            Self::Approach => "approach",
            Self::Descend => "descend",
            Self::Grasp => "grasp",
            Self::Lift => "lift",
            Self::Transport => "transport",
            Self::Lower => "lower",
            Self::Release => "release",
            Self::Retreat => "retreat",
            Self::Done => "done",
        }
    }
}

/// Where the expert's moves go for the current goal.
struct Waypoints {
    /// The gripper's position now, and whether it is closed.
    pos: [f32; 3],
    closed: bool,
    /// The height to travel at.
    hover: f32,
    /// Where the block is taken, and where it is put down.
    grasp: [f32; 3],
    dest: [f32; 3],
    /// The goal is to hold the block up: done once lifted.
    lift_only: bool,
}

/// What the phases decided.
enum Move {
    /// A target (none: stay) and whether the gripper closes.
    To(Option<[f32; 3]>, bool),
    /// This goal is done; the next one starts now.
    NextGoal,
}

pub struct Expert {
    hover: f32,
    aim: [f32; 2],
    drop_aim: [f32; 2],
    phase: Phase,
    goal: usize,
    wait: usize,
}

impl Expert {
    pub fn new(seed: u64) -> Self {
        let mut rng = SplitMix::new(seed ^ 0xE4E7_0000_5EED);
        let mut jitter = |scale: f32| scale * (2.0 * rng.uniform() - 1.0);
        let hover = 0.13 + jitter(0.02);
        let aim = [jitter(0.005), jitter(0.005)];
        let drop_aim = [jitter(0.015), jitter(0.015)];
        Self {
            hover,
            aim,
            drop_aim,
            phase: Phase::Approach,
            goal: 0,
            wait: 0,
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The next action, and the phase it belongs to.
    pub fn act(&mut self, task: &Task, scene: &Scene) -> ([f64; ACTION_DIM], Phase) {
        let Some(goal) = task.goals.get(self.goal).copied() else {
            self.phase = Phase::Done;
            let mut still = [0.0; ACTION_DIM];
            still[GRIPPER] = if scene.gripper.closed { 1.0 } else { 0.0 };
            return (still, Phase::Done);
        };
        if !scene.ready() {
            self.phase = Phase::Wait;
            return ([0.0; ACTION_DIM], Phase::Wait);
        }
        let g = &scene.gripper;
        let block = &scene.blocks[goal.block];
        let holding = g.holding == Some(goal.block);
        let h = block.shape.height();
        let (dest_xy, dest_z) = match goal.place {
            Place::Bowl => ([scene.bowl.x, scene.bowl.y], BOWL_FLOOR),
            Place::Plate => ([scene.plate.x, scene.plate.y], PLATE_TOP),
            Place::Lifted => ([g.pos[0], g.pos[1]], 0.0),
        };
        let way = Waypoints {
            pos: g.pos,
            closed: g.closed,
            hover: self.hover.max(h + 0.06),
            grasp: [
                block.pos[0] + self.aim[0],
                block.pos[1] + self.aim[1],
                block.pos[2] + 0.4 * h,
            ],
            dest: [
                dest_xy[0] + self.drop_aim[0],
                dest_xy[1] + self.drop_aim[1],
                dest_z + 0.5 * h + 0.025,
            ],
            lift_only: goal.place == Place::Lifted,
        };
        // A failed grasp (or a dropped block) restarts the pick.
        if !holding && matches!(self.phase, Phase::Lift | Phase::Transport | Phase::Lower) {
            self.phase = Phase::Approach;
        }
        let (target, close) = match self.next_move(&way, holding, task.goals.len()) {
            Move::To(target, close) => (target, close),
            Move::NextGoal => return self.act(task, scene),
        };
        let mut action = [0.0f64; ACTION_DIM];
        if let Some(t) = target {
            let max = MAX_STEP * SPEED;
            for i in 0..3 {
                action[i] = (t[i] - g.pos[i]).clamp(-max, max) as f64;
            }
        }
        action[GRIPPER] = if close { 1.0 } else { 0.0 };
        (action, self.phase)
    }

    /// Steps the phases until one has somewhere to go (or the gripper to work): its target
    /// and whether the gripper closes; or the next goal, once this one's retreat is done.
    fn next_move(&mut self, way: &Waypoints, holding: bool, goals: usize) -> Move {
        let at = |target: [f32; 3]| {
            (0..3)
                .map(|i| (target[i] - way.pos[i]).powi(2))
                .sum::<f32>()
                .sqrt()
                < REACHED
        };
        let [gx, gy, gz] = way.grasp;
        let [dx, dy, dz] = way.dest;
        let here = |z: f32| [way.pos[0], way.pos[1], z];
        loop {
            match self.phase {
                Phase::Wait => self.phase = Phase::Approach,
                Phase::Approach => {
                    let t = [gx, gy, way.hover];
                    if !at(t) {
                        return Move::To(Some(t), false);
                    }
                    self.phase = Phase::Descend;
                }
                Phase::Descend => {
                    let t = [gx, gy, gz];
                    if !at(t) {
                        return Move::To(Some(t), false);
                    }
                    self.phase = Phase::Grasp;
                    self.wait = GRIPPER_STEPS;
                }
                Phase::Grasp => {
                    if self.wait > 0 {
                        self.wait -= 1;
                        return Move::To(None, true);
                    }
                    self.phase = if holding {
                        Phase::Lift
                    } else {
                        Phase::Approach
                    };
                }
                Phase::Lift => {
                    let t = here(way.hover + 0.02);
                    if !at(t) {
                        return Move::To(Some(t), true);
                    }
                    if way.lift_only {
                        self.phase = Phase::Done;
                    } else {
                        self.phase = Phase::Transport;
                    }
                }
                Phase::Transport => {
                    let t = [dx, dy, way.hover + 0.02];
                    if !at(t) {
                        return Move::To(Some(t), true);
                    }
                    self.phase = Phase::Lower;
                }
                Phase::Lower => {
                    let t = [dx, dy, dz];
                    if !at(t) {
                        return Move::To(Some(t), true);
                    }
                    self.phase = Phase::Release;
                    self.wait = GRIPPER_STEPS;
                }
                Phase::Release => {
                    if self.wait > 0 {
                        self.wait -= 1;
                        return Move::To(None, false);
                    }
                    self.phase = Phase::Retreat;
                }
                Phase::Retreat => {
                    let t = here(way.hover);
                    if !at(t) {
                        return Move::To(Some(t), false);
                    }
                    self.goal += 1;
                    if self.goal < goals {
                        self.phase = Phase::Approach;
                        return Move::NextGoal;
                    }
                    self.phase = Phase::Done;
                }
                Phase::Done => return Move::To(None, way.closed),
            }
        }
    }
}
