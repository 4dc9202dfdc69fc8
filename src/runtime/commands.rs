//! Commands a controller takes, derived from one guarded action `[dx, dy, dz, droll,
//! dpitch, dyaw, gripper]` (OpenVLA's end-effector deltas, in the frame of the arm's base):
//! a velocity (MoveIt Servo's `delta_twist_cmds`), an absolute pose target (a Cartesian
//! controller) and a gripper state that does not flicker. ROS-agnostic: the node turns them
//! into geometry_msgs and control_msgs.

use glam::{DQuat, EulerRot};

/// How the deltas become a velocity.
#[derive(Debug, Clone, PartialEq)]
pub struct TwistScale {
    pub linear: [f64; 3],
    pub angular: [f64; 3],
}

impl Default for TwistScale {
    fn default() -> Self {
        Self {
            linear: [1.0; 3],
            angular: [1.0; 3],
        }
    }
}

/// A velocity: metres and radians per second.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Twist {
    pub linear: [f64; 3],
    pub angular: [f64; 3],
}

/// The action's delta spread over one control period of `period` seconds. The angular part
/// takes the roll/pitch/yaw deltas as a rotation vector, which they are to first order at
/// the size of one step's rotation.
pub fn twist(action: &[f64], period: f64, scale: &TwistScale) -> Twist {
    Twist {
        linear: std::array::from_fn(|i| action[i] / period * scale.linear[i]),
        angular: std::array::from_fn(|i| action[3 + i] / period * scale.angular[i]),
    }
}

/// A pose: position in metres, orientation as a quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position: [f64; 3],
    pub orientation: [f64; 4],
}

/// Where the action takes the end effector from `current`: the translation added, the
/// roll/pitch/yaw delta (fixed axes X, Y, Z, as tf2's setRPY) applied in the base frame.
pub fn target_pose(current: &Pose, action: &[f64]) -> Pose {
    let [x, y, z, w] = current.orientation;
    let delta = DQuat::from_euler(EulerRot::ZYX, action[5], action[4], action[3]);
    let q = (delta * DQuat::from_xyzw(x, y, z, w)).normalize();
    Pose {
        position: std::array::from_fn(|i| current.position[i] + action[i]),
        orientation: [q.x, q.y, q.z, q.w],
    }
}

/// The time a command stands for: on the control clock, what the clock says (a period, or
/// the ticks until the next plan can go out); with `control_rate` 0 (each frame plans) the
/// interval between the stamps of the last two frames acted on.
#[derive(Debug, Clone, Default)]
pub struct ControlPeriod {
    last_stamp_ns: Option<i64>,
}

impl ControlPeriod {
    /// Seconds, for the frame stamped `stamp_ns`; `None` for the first frame at rate 0, or
    /// a frame stamped no later than the one before.
    pub fn next(&mut self, clocked: Option<f64>, stamp_ns: i64) -> Option<f64> {
        let last = self.last_stamp_ns.replace(stamp_ns);
        if let Some(seconds) = clocked.filter(|s| *s > 0.0) {
            return Some(seconds);
        }
        let interval = (stamp_ns - last?) as f64 * 1e-9;
        (interval > 0.0).then_some(interval)
    }

    /// A new episode: the next frame's interval is not measured from the last one's.
    pub fn reset(&mut self) {
        self.last_stamp_ns = None;
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GripperState {
    Open,
    Closed,
}

/// Which end of the gripper dimension opens it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GripperConvention {
    /// OpenVLA's datasets after its normalization: 1 open, 0 closed.
    #[default]
    OpenHigh,
    /// 1 closed, 0 open (this repository's simulator).
    ClosedHigh,
}

snake_case_from_str!(
    GripperConvention,
    "gripper convention",
    "open_high" => GripperConvention::OpenHigh,
    "closed_high" => GripperConvention::ClosedHigh
);

/// The gripper value as a state that changes only once the value has crossed the
/// threshold by more than the band: a value hovering at the threshold does not make the
/// gripper flicker.
#[derive(Debug, Clone, PartialEq)]
pub struct GripperHysteresis {
    pub convention: GripperConvention,
    pub threshold: f64,
    pub band: f64,
    state: Option<GripperState>,
}

impl GripperHysteresis {
    pub fn new(convention: GripperConvention, threshold: f64, band: f64) -> Self {
        Self {
            convention,
            threshold,
            band,
            state: None,
        }
    }

    /// The new state when `value` changes it (the first value always does).
    pub fn update(&mut self, value: f64) -> Option<GripperState> {
        let high = if value > self.threshold + self.band {
            Some(true)
        } else if value < self.threshold - self.band {
            Some(false)
        } else {
            None
        };
        let crossed = high.map(|high| match (high, self.convention) {
            (true, GripperConvention::OpenHigh) | (false, GripperConvention::ClosedHigh) => {
                GripperState::Open
            }
            _ => GripperState::Closed,
        });
        // Inside the band with no state yet: the nearer end decides.
        let next = crossed.or_else(|| {
            self.state.is_none().then(|| {
                let high = value >= self.threshold;
                if high == (self.convention == GripperConvention::OpenHigh) {
                    GripperState::Open
                } else {
                    GripperState::Closed
                }
            })
        })?;
        (self.state != Some(next)).then(|| {
            self.state = Some(next);
            next
        })
    }

    pub fn state(&self) -> Option<GripperState> {
        self.state
    }

    /// A new episode: the next value sets the state again.
    pub fn reset(&mut self) {
        self.state = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_twist_is_the_delta_over_the_period_scaled_per_axis() {
        let scale = TwistScale {
            linear: [1.0, 2.0, 1.0],
            angular: [1.0, 1.0, 0.5],
        };
        let t = twist(&[0.01, 0.02, -0.03, 0.1, 0.0, -0.2, 1.0], 0.2, &scale);
        let want = Twist {
            linear: [0.05, 0.2, -0.15],
            angular: [0.5, 0.0, -0.5],
        };
        for (a, b) in t
            .linear
            .iter()
            .chain(&t.angular)
            .zip(want.linear.iter().chain(&want.angular))
        {
            assert!((a - b).abs() < 1e-12, "{t:?}");
        }
    }

    #[test]
    fn the_period_is_the_clocks_or_the_measured_frame_interval() {
        let mut p = ControlPeriod::default();
        assert_eq!(
            p.next(None, 1_000_000_000),
            None,
            "first frame: nothing measured"
        );
        assert_eq!(p.next(None, 1_200_000_000), Some(0.2));
        assert_eq!(p.next(None, 1_200_000_000), None, "same stamp");
        assert_eq!(p.next(Some(0.3), 5), Some(0.3));
        p.reset();
        assert_eq!(p.next(None, 2_000_000_000), None);
    }

    #[test]
    fn a_pose_target_adds_the_translation_and_turns_in_the_base_frame() {
        // Facing +x, yaw by +90 degrees: facing +y.
        let current = Pose {
            position: [0.3, 0.0, 0.2],
            orientation: [0.0, 0.0, 0.0, 1.0],
        };
        let half = std::f64::consts::FRAC_PI_2;
        let t = target_pose(&current, &[0.01, -0.02, 0.0, 0.0, 0.0, half, 0.0]);
        assert_eq!(t.position, [0.31, -0.02, 0.2]);
        let q = DQuat::from_array(t.orientation);
        let x = q * glam::DVec3::X;
        assert!((x - glam::DVec3::Y).length() < 1e-12, "{x:?}");
        // A roll after a yaw is about the base's x, not the turned tool's.
        let t2 = target_pose(&t, &[0.0, 0.0, 0.0, half, 0.0, 0.0, 0.0]);
        let y = DQuat::from_array(t2.orientation) * glam::DVec3::X;
        assert!((y - glam::DVec3::Z).length() < 1e-12, "{y:?}");
    }

    #[test]
    fn the_gripper_changes_state_only_past_the_band() {
        let mut g = GripperHysteresis::new(GripperConvention::OpenHigh, 0.5, 0.1);
        assert_eq!(
            g.update(0.55),
            Some(GripperState::Open),
            "the first value sets it"
        );
        assert_eq!(g.update(0.45), None, "inside the band");
        assert_eq!(g.update(0.41), None);
        assert_eq!(g.update(0.39), Some(GripperState::Closed));
        assert_eq!(g.update(0.59), None);
        assert_eq!(g.update(0.61), Some(GripperState::Open));
        let mut sim = GripperHysteresis::new(GripperConvention::ClosedHigh, 0.5, 0.1);
        assert_eq!(sim.update(1.0), Some(GripperState::Closed));
        sim.reset();
        assert_eq!(sim.update(0.0), Some(GripperState::Open));
    }
}
