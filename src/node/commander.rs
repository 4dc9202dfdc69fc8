//! The commands a controller takes, sent beside each Action the guard let out: a
//! TwistStamped (MoveIt Servo), a PoseStamped target (a Cartesian controller), the gripper
//! as Float64 and as control_msgs/GripperCommand goals when its state changes. The
//! arithmetic is the runtime's (`runtime::commands`); this is the ROS side.

use super::outputs::Outputs;
use super::params::Settings;
use crate::action::GRIPPER;
use crate::msgs::{self, Header, Time};
use crate::runtime::commands::{self, ControlPeriod, GripperHysteresis, Pose};

#[derive(Default)]
pub struct Commander {
    period: ControlPeriod,
    gripper: Option<GripperHysteresis>,
    /// A command went out since the watchdog last stopped the arm.
    pub armed: bool,
    said_no_period: bool,
    said_no_pose: bool,
}

fn pose_of(msg: &msgs::Pose) -> Pose {
    let q = msg.orientation;
    Pose {
        position: msg.position.into(),
        orientation: [q.x, q.y, q.z, q.w],
    }
}

fn pose_msg(pose: &Pose) -> msgs::Pose {
    let [x, y, z, w] = pose.orientation;
    msgs::Pose {
        position: pose.position.into(),
        orientation: msgs::Quaternion { x, y, z, w },
    }
}

fn report(what: &str, sent: Result<(), String>) {
    if let Err(e) = sent {
        tracing::warn!("cannot publish the {what}: {e}");
    }
}

impl Commander {
    /// A new episode: the control period and the gripper state start over.
    pub fn reset(&mut self) {
        self.period.reset();
        self.gripper = None;
    }

    /// Sends every configured command for `action`, stamped `now`; true when a gripper
    /// goal went out. `covers`: the seconds the command stands for on the control clock;
    /// frame-driven (`None`), the interval between the frames' stamps.
    pub fn send(
        &mut self,
        out: &impl Outputs,
        settings: &Settings,
        action: &msgs::Action,
        covers: Option<f64>,
        ee_pose: Option<&msgs::PoseStamped>,
        now: Time,
    ) -> bool {
        let c = &settings.commands;
        let header = Header {
            stamp: now,
            frame_id: c.frame_id.clone(),
        };
        let a = &action.action;
        let period = self.period.next(covers, action.header.stamp.as_nanos());
        if c.twist_output {
            match period {
                Some(period) => {
                    let t = commands::twist(a, period, &c.twist_scale);
                    let twist = msgs::Twist {
                        linear: t.linear.into(),
                        angular: t.angular.into(),
                    };
                    let msg = msgs::TwistStamped {
                        header: header.clone(),
                        twist,
                    };
                    report("twist", out.twist(msg));
                }
                None if !self.said_no_period => {
                    self.said_no_period = true;
                    tracing::info!(
                        "no twist for the first frame: with control_rate 0 the period is the \
                         interval between frames, measured from the second on"
                    );
                }
                None => {}
            }
        }
        if c.pose_output {
            match ee_pose {
                Some(current) => {
                    let target = commands::target_pose(&pose_of(&current.pose), a);
                    let msg = msgs::PoseStamped {
                        header: header.clone(),
                        pose: pose_msg(&target),
                    };
                    report("pose target", out.pose(msg));
                }
                None if !self.said_no_pose => {
                    self.said_no_pose = true;
                    tracing::info!(
                        "no pose target until an end-effector pose arrives (on /vla/ee_pose, \
                         or from TF when base_frame and ee_frame are set)"
                    );
                }
                None => {}
            }
        }
        if c.gripper_output {
            report(
                "gripper value",
                out.gripper(msgs::Float64 { data: a[GRIPPER] }),
            );
        }
        let mut goal_sent = false;
        if c.gripper_action {
            let hysteresis = self.gripper.get_or_insert_with(|| {
                GripperHysteresis::new(
                    c.gripper_convention,
                    c.gripper_threshold,
                    c.gripper_hysteresis,
                )
            });
            hysteresis.convention = c.gripper_convention;
            hysteresis.threshold = c.gripper_threshold;
            hysteresis.band = c.gripper_hysteresis;
            if let Some(state) = hysteresis.update(a[GRIPPER]) {
                let (position, max_effort) = c.gripper_goal(state);
                let goal = msgs::GripperCommandGoal {
                    command: msgs::GripperCommand {
                        position,
                        max_effort,
                    },
                };
                tracing::info!(?state, position, "gripper goal");
                report("gripper goal", out.gripper_goal(goal));
                goal_sent = true;
            }
        }
        self.armed = true;
        goal_sent
    }

    /// Stops the arm once, as the watchdog does: a zero twist (the pose target and the
    /// gripper hold by themselves).
    pub fn stop(&mut self, out: &impl Outputs, settings: &Settings, now: Time) {
        self.armed = false;
        if settings.commands.twist_output {
            let msg = msgs::TwistStamped {
                header: Header {
                    stamp: now,
                    frame_id: settings.commands.frame_id.clone(),
                },
                twist: msgs::Twist::default(),
            };
            report("zero twist", out.twist(msg));
        }
    }
}
