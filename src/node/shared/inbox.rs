//! What arrives for the worker: the one slot for the latest camera frame (no queue),
//! OpenVLA-OFT's companions, the instruction, the end-effector pose (or TF), the requests
//! (reset, task stop, worker stop) and the plans the planner hands back.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use glam::{DQuat, DVec3};

use super::{lock, Fault, Shared};
use crate::msgs::{self, Header};
use crate::node::overlay::PreparedFrames;
use crate::policy::StepReport;
use crate::runtime::image::EncodedFrame;
use crate::runtime::tf::{Rigid, TfTree};
use crate::runtime::{Companions, Stamped};

/// A planned step: its report, and the frames the towers saw while an overlay is wanted.
pub struct PlannedStep {
    pub report: StepReport,
    pub frames: Option<PreparedFrames>,
}

/// A planned step, or the fault it ended in.
pub type StepOutcome = Result<PlannedStep, (Fault, String)>;

#[derive(Default)]
pub(in crate::node) struct Inbox {
    /// The latest camera frame and when DDS delivered it.
    pub frame: Option<(EncodedFrame, Instant)>,
    /// OpenVLA-OFT's inputs beside the camera: the latest of each, kept until a newer one.
    pub companions: Companions<Arc<EncodedFrame>>,
    pub instruction: Option<String>,
    /// The latest end-effector pose (/vla/ee_pose): the workspace box's and the pose
    /// target's origin.
    pub ee_pose: Option<msgs::PoseStamped>,
    /// /tf and /tf_static, for the pose when `base_frame` and `ee_frame` are set.
    pub tf: TfTree,
    /// When the latest camera frame arrived, for the watchdog.
    pub last_frame_at: Option<Instant>,
    pub reset: bool,
    /// A RunPolicy goal ended: no instruction, no command, until the next.
    pub stop_task: bool,
    /// A plan the planner finished while the worker streamed: its id and outcome.
    pub planned: Option<(u64, StepOutcome)>,
    pub shutdown: bool,
}

impl Shared {
    /// The latest frame wins: one still waiting is dropped and counted. While the robot is
    /// not active no worker will take it: it is dropped at once.
    pub fn offer_frame(&self, frame: EncodedFrame) {
        let now = Instant::now();
        let active = self.is_active();
        let mut inbox = lock(&self.inbox);
        inbox.last_frame_at = Some(now);
        let replaced = if active {
            inbox.frame.replace((frame, now)).is_some()
        } else {
            true
        };
        drop(inbox);
        let mut status = lock(&self.status);
        status.counters.frames_received += 1;
        if replaced {
            status.counters.frames_dropped += 1;
        }
        drop(status);
        self.wake.notify_one();
    }

    /// A frame whose step's outcome is thrown away, unpublished: a goal started or ended
    /// while it ran, or (on the control clock) a reset or new instruction came between.
    pub fn discard_step(&self, why: &str) {
        tracing::debug!("{why}: not published");
        lock(&self.status).counters.frames_dropped += 1;
    }

    /// The wrist camera does not trigger a step: the camera frame does.
    pub fn offer_wrist(&self, frame: EncodedFrame) {
        let stamp_ns = frame.header().stamp.as_nanos();
        lock(&self.inbox).companions.wrist = Some(Stamped {
            stamp_ns,
            value: Arc::new(frame),
        });
    }

    pub fn offer_proprio(&self, state: msgs::JointState) {
        lock(&self.inbox).companions.proprio = Some(Stamped {
            stamp_ns: state.header.stamp.as_nanos(),
            value: Arc::from(state.position),
        });
    }

    pub fn offer_clock(&self, clock: msgs::Clock) {
        self.sim_now_ns
            .store(clock.clock.as_nanos(), Ordering::SeqCst);
    }

    pub fn offer_ee_pose(&self, pose: msgs::PoseStamped) {
        lock(&self.inbox).ee_pose = Some(pose);
    }

    pub fn offer_tf(&self, msg: msgs::TfMessage, is_static: bool) {
        let tree = &mut lock(&self.inbox).tf;
        for t in msg.transforms {
            let (v, q) = (t.transform.translation, t.transform.rotation);
            let rigid = Rigid {
                translation: DVec3::new(v.x, v.y, v.z),
                rotation: DQuat::from_xyzw(q.x, q.y, q.z, q.w).normalize(),
            };
            let stamp = t.header.stamp.as_nanos();
            tree.insert(
                &t.header.frame_id,
                &t.child_frame_id,
                rigid,
                stamp,
                is_static,
            );
        }
    }

    /// The end-effector pose the workspace box and the pose target start from: `ee_frame` in
    /// `base_frame` from TF when both are set, else the latest /vla/ee_pose. `Err`: why there
    /// is none (a missing or stale transform is no pose).
    pub fn ee_pose(&self) -> Result<Option<msgs::PoseStamped>, String> {
        let settings = self.settings();
        if settings.base_frame.is_empty() || settings.ee_frame.is_empty() {
            return Ok(lock(&self.inbox).ee_pose.clone());
        }
        let now = self.clock().now_ns().unwrap_or(0);
        let max_age = (settings.tf_timeout * 1e9) as i64;
        let pose = lock(&self.inbox)
            .tf
            .lookup(&settings.base_frame, &settings.ee_frame, now, max_age)
            .map_err(|e| format!("no end-effector pose from TF: {e}"))?;
        let [x, y, z, w] = pose.orientation;
        Ok(Some(msgs::PoseStamped {
            header: Header {
                stamp: msgs::Time::from_nanos(now),
                frame_id: settings.base_frame.clone(),
            },
            pose: msgs::Pose {
                position: pose.position.into(),
                orientation: msgs::Quaternion { x, y, z, w },
            },
        }))
    }

    pub fn offer_instruction(&self, text: String) {
        if text.trim().is_empty() {
            self.fault(
                Fault::Instruction,
                "empty instruction refused; the previous one stays".into(),
            );
            return;
        }
        lock(&self.inbox).instruction = Some(text);
        self.wake.notify_one();
    }

    pub fn request_reset(&self) {
        lock(&self.inbox).reset = true;
        self.wake.notify_one();
    }

    /// The planner finished a step the worker dispatched (one the worker had not taken yet
    /// is dropped).
    pub fn deliver_plan(&self, id: u64, outcome: StepOutcome) {
        let replaced = lock(&self.inbox).planned.replace((id, outcome)).is_some();
        if replaced {
            lock(&self.status).counters.frames_dropped += 1;
        }
        self.wake.notify_one();
    }

    /// Ends the worker's loop (deactivate, shutdown).
    pub fn stop_worker(&self) {
        lock(&self.inbox).shutdown = true;
        self.wake.notify_one();
    }

    /// After a worker stopped, and before the next starts: the frame it left in the slot
    /// and a plan that came back after it stopped are not acted on; dropped and counted.
    pub fn drop_unclaimed(&self) {
        let mut inbox = lock(&self.inbox);
        let frame = inbox.frame.take().is_some();
        let plan = inbox.planned.take().is_some();
        drop(inbox);
        lock(&self.status).counters.frames_dropped += u64::from(frame) + u64::from(plan);
    }

    /// Before a worker starts: nothing from before it is acted on.
    pub fn prepare_worker(&self) {
        self.drop_unclaimed();
        lock(&self.inbox).shutdown = false;
    }
}
