//! The ROS 2 message types the node speaks, as plain serde structs in CDR field order.
//!
//! Field order and widths follow the `.msg` definitions exactly (CDR has no field names):
//! `std_msgs`, `sensor_msgs`, `geometry_msgs`, `diagnostic_msgs`, `std_srvs/Trigger`,
//! `control_msgs/GripperCommand` and our own
//! `gated_vla_msgs` (`msg/Action.msg`, `msg/ActionChunk.msg`, `msg/CacheDiagnostics.msg`). Shared by the node and
//! by anything that reads recorded topics.

use serde::{Deserialize, Serialize};

use crate::action::ACTION_DIM;

/// builtin_interfaces/msg/Time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Nanoseconds since the epoch; negative stamps count backwards.
    pub fn as_nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }

    pub fn from_nanos(ns: i64) -> Self {
        Self {
            sec: i32::try_from(ns.div_euclid(1_000_000_000)).unwrap_or(i32::MAX),
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }

    pub fn is_zero(&self) -> bool {
        self.sec == 0 && self.nanosec == 0
    }

    /// The current wall-clock time (ROS' system time).
    pub fn now() -> Self {
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Self {
            sec: i32::try_from(since.as_secs()).unwrap_or(i32::MAX),
            nanosec: since.subsec_nanos(),
        }
    }
}

/// std_msgs/msg/Header.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// rosgraph_msgs/msg/Clock: ROS time under `use_sim_time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Clock {
    pub clock: Time,
}

/// std_msgs/msg/String.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}

/// sensor_msgs/msg/Image.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    /// Bytes per row, padding included.
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

impl Image {
    /// An rgb8 image of `pixels`, rows unpadded.
    pub fn rgb8(header: Header, pixels: image::RgbImage) -> Self {
        let (width, height) = pixels.dimensions();
        Self {
            header,
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: width * 3,
            data: pixels.into_raw(),
        }
    }
}

/// sensor_msgs/msg/CompressedImage.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    /// "jpeg", "png", or image_transport's "rgb8; jpeg compressed bgr8" style.
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// diagnostic_msgs/msg/KeyValue.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// diagnostic_msgs/msg/DiagnosticStatus.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// OK = 0, WARN = 1, ERROR = 2, STALE = 3.
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

impl DiagnosticStatus {
    pub const OK: u8 = 0;
    pub const WARN: u8 = 1;
    pub const ERROR: u8 = 2;
}

/// diagnostic_msgs/msg/DiagnosticArray.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// std_srvs/srv/Trigger request. An empty ROS message still carries one byte on the wire.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TriggerRequest {
    pub structure_needs_at_least_one_member: u8,
}

/// std_srvs/srv/Trigger response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TriggerResponse {
    pub success: bool,
    pub message: String,
}

/// gated_vla_msgs/msg/Action.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// Stamp and frame_id of the image the action was computed from.
    pub header: Header,
    /// x, y, z, roll, pitch, yaw, gripper; un-normalized.
    pub action: [f64; ACTION_DIM],
    pub token_ids: [u32; ACTION_DIM],
    pub margin: f32,
    pub step: u64,
    pub episode: u64,
    /// This action's row in its chunk; OpenVLA: 0.
    pub chunk_index: u32,
}

/// gated_vla_msgs/msg/ActionChunk.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// Stamp and frame_id of the (third-person) image the chunk was planned from.
    pub header: Header,
    pub chunk_size: u32,
    pub action_dim: u32,
    /// chunk_size x action_dim, row-major.
    pub actions: Vec<f64>,
    pub margin: f32,
    pub step: u64,
    pub episode: u64,
}

/// sensor_msgs/msg/JointState: the node's proprio input (`position`, in the order the
/// checkpoint was trained on).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// gated_vla_msgs/msg/CacheDiagnostics.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CacheDiagnostics {
    pub header: Header,
    pub step: u64,
    pub episode: u64,
    pub mode: String,
    pub margin: f32,
    pub margin_threshold: f32,
    pub gate_fired: bool,
    pub recomputed: bool,
    pub cache_state: String,
    pub static_patches: u32,
    pub task_relevant_patches: u32,
    pub reused_patches: u32,
    pub layer_reuse: Vec<f32>,
    pub tflops: f64,
    pub tflops_full: f64,
    pub latency_ms: f32,
    pub dropped_frames: u32,
    pub rejected_frames: u32,
    pub last_error: String,
    pub commands_enabled: bool,
    pub limited_values: u32,
    pub reused_age_histogram: Vec<u32>,
    pub batch_size: u32,
    pub queue_ms: f32,
}

/// std_msgs/msg/Float64: the gripper command topic.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Float64 {
    pub data: f64,
}

/// geometry_msgs/msg/Vector3 (also the layout of Point).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl From<[f64; 3]> for Vector3 {
    fn from([x, y, z]: [f64; 3]) -> Self {
        Self { x, y, z }
    }
}

impl From<Vector3> for [f64; 3] {
    fn from(v: Vector3) -> Self {
        [v.x, v.y, v.z]
    }
}

/// geometry_msgs/msg/Quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// geometry_msgs/msg/Twist.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// geometry_msgs/msg/TwistStamped: MoveIt Servo's `delta_twist_cmds`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

/// geometry_msgs/msg/Pose (`position` is a Point, laid out as a Vector3).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// geometry_msgs/msg/PoseStamped: the end-effector pose in, the pose target out.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// geometry_msgs/msg/Transform.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// geometry_msgs/msg/TransformStamped: `header.frame_id` is the parent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// tf2_msgs/msg/TFMessage, on /tf and /tf_static.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

/// control_msgs/msg/GripperCommand.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct GripperCommand {
    pub position: f64,
    pub max_effort: f64,
}

/// control_msgs/action/GripperCommand's goal.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct GripperCommandGoal {
    pub command: GripperCommand,
}

/// control_msgs/action/GripperCommand's result and (same fields) feedback.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct GripperCommandResult {
    pub position: f64,
    pub effort: f64,
    pub stalled: bool,
    pub reached_goal: bool,
}

/// std_msgs/msg/Bool: the task-success input of RunPolicy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Bool {
    pub data: bool,
}

/// gated_vla_msgs/action/RunPolicy's goal.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunPolicyGoal {
    pub instruction: String,
    /// Policy steps; 0: no limit.
    pub max_steps: u32,
    /// Seconds; 0: no limit.
    pub max_duration: f64,
}

/// gated_vla_msgs/action/RunPolicy's result.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunPolicyResult {
    /// One of [`RunPolicyOutcome`].
    pub outcome: u8,
    pub steps: u32,
    pub message: String,
}

/// RunPolicy's outcome constants, as the .action file numbers them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum RunPolicyOutcome {
    Succeeded = 0,
    MaxSteps = 1,
    TimedOut = 2,
    Canceled = 3,
    Preempted = 4,
    Fault = 5,
}

/// gated_vla_msgs/action/RunPolicy's feedback.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunPolicyFeedback {
    pub step: u32,
    pub margin: f32,
    pub cache_state: String,
    pub gate_rate: f32,
    pub last_action: [f64; ACTION_DIM],
}

/// lifecycle_msgs/msg/State.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LifecycleState {
    pub id: u8,
    pub label: String,
}

/// lifecycle_msgs/msg/Transition.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LifecycleTransition {
    pub id: u8,
    pub label: String,
}

/// lifecycle_msgs/msg/TransitionDescription.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionDescription {
    pub transition: LifecycleTransition,
    pub start_state: LifecycleState,
    pub goal_state: LifecycleState,
}

/// lifecycle_msgs/msg/TransitionEvent: `~/transition_event`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransitionEvent {
    /// Nanoseconds.
    pub timestamp: u64,
    pub transition: LifecycleTransition,
    pub start_state: LifecycleState,
    pub goal_state: LifecycleState,
}

/// lifecycle_msgs/srv/ChangeState request.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChangeStateRequest {
    pub transition: LifecycleTransition,
}

/// lifecycle_msgs/srv/ChangeState response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChangeStateResponse {
    pub success: bool,
}

/// lifecycle_msgs/srv/GetState response (its request is empty: a [`TriggerRequest`]).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetStateResponse {
    pub current_state: LifecycleState,
}

/// lifecycle_msgs/srv/GetAvailableStates response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetAvailableStatesResponse {
    pub available_states: Vec<LifecycleState>,
}

/// lifecycle_msgs/srv/GetAvailableTransitions (and GetTransitionGraph) response.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GetAvailableTransitionsResponse {
    pub available_transitions: Vec<TransitionDescription>,
}
