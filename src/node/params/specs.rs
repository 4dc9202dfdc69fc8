//! Every parameter's name, description, range, default and when it may change. The cache
//! knobs' come from the policy's table (`policy::cache_config`), so the node, the CLI and
//! replay describe and bound them alike; the node's own, and the action guard's, from the
//! table here (`node_params!`).

use std::borrow::Cow;
use std::path::PathBuf;
use std::sync::LazyLock;

use candle_core::DType;
use ros2_client::ParameterValue as P;
use ros2_client::ParameterValue;

use super::guard::GuardFlag;
use super::parse::*;
use super::table::{declared, node_params};
use crate::action::ACTION_DIM;
use crate::model::LlmQuant;
use crate::node::ros::entities::Reliability;
use crate::policy::cache_config::{self as knob, Knob, KnobValue, Range};
use crate::policy::CacheConfig;
use crate::preprocess::{ImagePipeline, Preprocessing};
use crate::runtime::commands::{GripperConvention, TwistScale};
use crate::runtime::{ComputeDevice, Violation};

/// What may change while the node runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum When {
    /// From the next step on.
    Live,
    /// Read when the node configures (loads the model, and makes again the subscriptions and
    /// command outputs whose parameters changed): settable while it is unconfigured.
    Configure,
    /// Read once, when the process starts.
    Startup,
}

pub struct Spec {
    pub name: &'static str,
    pub description: Cow<'static, str>,
    pub when: When,
    pub range: Range,
    pub default: ParameterValue,
}

/// A parameter of the node's own (not a cache knob): a row of the table.
struct Own {
    name: &'static str,
    /// With `{range}` where the range is told.
    description: &'static str,
    when: When,
    range: Range,
    default: fn() -> ParameterValue,
}

/// A description with its range told where it has `{range}`.
pub fn described(description: &str, range: Range) -> String {
    let range = match range {
        Range::None => String::new(),
        Range::Float(lo, hi) => format!("in [{lo}, {hi}]"),
        Range::Int(lo, hi) => format!("in [{lo}, {hi}]"),
    };
    description.replace("{range}", &range)
}

/// A cache knob's value as a parameter.
pub fn parameter(value: KnobValue) -> ParameterValue {
    match value {
        KnobValue::Bool(b) => ParameterValue::Boolean(b),
        KnobValue::Float(x) => ParameterValue::Double(x),
        KnobValue::Int(i) => ParameterValue::Integer(i),
        KnobValue::Choice(s) => ParameterValue::String(s),
        KnobValue::IntList(l) => ParameterValue::IntegerArray(l),
    }
}

/// A cache knob as a live parameter: its name, help, range and default are the policy's.
fn cache_knob(knob: &Knob) -> Spec {
    let default = CacheConfig::default()
        .get(knob.name)
        .expect("a knob of the table");
    Spec {
        name: knob.name,
        description: knob::help(knob).into(),
        when: When::Live,
        range: knob.range,
        default: parameter(default),
    }
}

/// Every parameter: the cache knobs, then the node's own.
pub fn specs() -> &'static [Spec] {
    static SPECS: LazyLock<Vec<Spec>> = LazyLock::new(|| {
        let own = OWN.iter().map(|o| Spec {
            name: o.name,
            description: described(o.description, o.range).into(),
            when: o.when,
            range: o.range,
            default: (o.default)(),
        });
        knob::KNOBS
            .iter()
            .map(|k| cache_knob(k))
            .chain(own)
            .collect()
    });
    &SPECS
}

/// Frames above this are refused before decoding: 1920x1080.
pub const DEFAULT_MAX_IMAGE_PIXELS: i64 = 1920 * 1080;

node_params! {
    /// The robots one process serves, as absolute namespaces (`/arm_a`); empty: one robot
    /// on the global topics.
    robots: Vec<String> = P::StringArray(vec![]),
        "robots", Startup, Range::None, robot_namespaces,
        "robot namespaces served by this process (e.g. [arm_a, arm_b]): one node \
         /NS/gated_vla_node per robot with its topics under /NS, its own parameters, \
         episode, cache and lifecycle, one model, steps batched; empty: one robot on the \
         global topics";
    checkpoint: Option<PathBuf> = P::String("".into()),
        "checkpoint", Configure, Range::None, unless_empty,
        "OpenVLA checkpoint directory (Hugging Face layout); empty: the embedded demo model";
    unnorm_key: Option<String> = P::String("".into()),
        "unnorm_key", Configure, Range::None, unless_empty,
        "norm_stats key that un-normalizes actions; empty: the checkpoint's only key";
    /// `None`: the device's default (f32 on the CPU, bf16 on a GPU).
    dtype: Option<DType> = P::String("auto".into()),
        "dtype", Configure, Range::None, dtype,
        "auto | f32 | f16 | bf16: compute dtype; auto: f32 on the CPU, bf16 on a GPU (f32 \
         with quantize)";
    device: ComputeDevice = P::String("cpu".into()),
        "device", Configure, Range::None, parsed,
        "cpu | cuda | cuda:N: where inference runs (cuda needs a binary built with \
         launch_scripts/build_cuda.sh)";
    quantize: Option<LlmQuant> = P::String("none".into()),
        "quantize", Configure, Range::None, quantization,
        "none | q8_0 | q4k: the LLM's linear layers in ggml blocks (f32 only); a gvla \
         quantize checkpoint is quantized already";
    /// 0: one per physical core.
    num_threads: usize = P::Integer(0),
        "num_threads", Configure, Range::Int(0, 1024), int,
        "inference threads {range}; 0: one per physical core (leave some to DDS by giving \
         fewer)";
    preprocessing.pipeline: ImagePipeline = P::String("hf_processor".into()),
        "image_pipeline", Configure, Range::None, parsed,
        "how frames become the 224x224 input: hf_processor (PrismaticProcessor's PIL bicubic, \
         as predict_action and deploy.py) or tf_eval (the LIBERO evaluation scripts: a frame \
         of another size goes through a quality-95 JPEG round trip and TensorFlow's \
         antialiased lanczos3, as the RLDS training data did)";
    preprocessing.center_crop: bool = P::Boolean(false),
        "center_crop", Configure, Range::None, boolean,
        "crop the centred 0.9 of the image area with TensorFlow's crop_and_resize, as the \
         published scripts do for checkpoints trained with random crops (LIBERO)";
    // The node judges frames as they come: 1 s. Replay runs bags out of their time, and the
    // simulator at its own pace, so gvla has no limit by default, and no upper bound.
    stale_image_timeout: f64 = P::Double(1.0),
        "stale_image_timeout", Live, Range::Float(0.0, 3600.0), float,
        "seconds {range}: no action from a frame older than this; 0: no limit",
        gvla P::Double(0.0), Range::Float(0.0, f64::INFINITY);
    /// The end-effector pose from TF: `ee_frame` in `base_frame` (both set), else from
    /// /vla/ee_pose.
    base_frame: String = P::String("".into()),
        "base_frame", Live, Range::None, text,
        "with ee_frame: the end-effector pose comes from /tf and /tf_static, ee_frame in this \
         frame (the arm's base), instead of /vla/ee_pose";
    ee_frame: String = P::String("".into()),
        "ee_frame", Live, Range::None, text,
        "with base_frame: the end-effector frame looked up in /tf and /tf_static";
    /// Seconds a dynamic transform stays usable; 0: no limit.
    tf_timeout: f64 = P::Double(0.5),
        "tf_timeout", Live, Range::Float(0.0, 60.0), float,
        "seconds {range}: a dynamic transform older than this is no pose (static ones never \
         age); 0: no limit";
    /// Hz; 0: frame-driven.
    control_rate: f64 = P::Double(0.0),
        "control_rate", Live, Range::Float(0.0, 1000.0), float,
        "Hz {range}: stream one action of the chunk per tick, plan the next chunk when it \
         runs out (open loop); 0: every frame plans, its first action goes out";
    /// Actions left of a chunk when the next is planned; 0: when it runs out.
    replan_remaining: usize = P::Integer(0),
        "replan_remaining", Live, Range::Int(0, 1000), int,
        "{range}: with control_rate > 0, plan the next chunk once this many actions are left \
         of the current one (while it streams); its actions whose time passed meanwhile are \
         skipped. 0: plan when it runs out";
    max_sync_skew: f64 = P::Double(0.1),
        "max_sync_skew", Live, Range::Float(0.0, 10.0), float,
        "seconds {range}: OpenVLA-OFT's wrist image and proprio must be stamped this close to \
         the camera image; 0: no check";
    action_low: Option<[f64; ACTION_DIM]> = P::DoubleArray(vec![]),
        "action_low", Live, Range::None, bounds,
        "7 per-axis step limits (lower bounds) after action_scale; []: none",
        gvla P::DoubleArray(vec![]), Range::None;
    action_high: Option<[f64; ACTION_DIM]> = P::DoubleArray(vec![]),
        "action_high", Live, Range::None, bounds,
        "7 per-axis step limits (upper bounds) after action_scale; []: none",
        gvla P::DoubleArray(vec![]), Range::None;
    commands.enable_output: bool = P::Boolean(false),
        "enable_output", Live, Range::None, boolean,
        "send commands (Action, ActionChunk, twist, pose, gripper); false: compute and publish \
         diagnostics only (the shipped params for real robots)";
    commands.action_scale: f64 = P::Double(1.0),
        "action_scale", Live, Range::Float(0.0, 1.0), float,
        "{range}: factor on the end-effector deltas (not the gripper) before the limits; \
         OpenVLA's advice for a new robot: start low",
        gvla P::Double(1.0), Range::Float(0.0, 1.0);
    commands.limit_violation: Violation = P::String("clip".into()),
        "limit_violation", Live, Range::None, parsed,
        "clip | refuse: an action past action_low/action_high or the workspace box is clipped \
         to it, or not sent (both counted)",
        gvla P::String("clip".into()), Range::None;
    commands.workspace_min: Option<[f64; 3]> = P::DoubleArray(vec![]),
        "workspace_min", Live, Range::None, xyz,
        "3 values, m: the box the end effector must stay in, in the frame of the end-effector \
         pose (/vla/ee_pose or TF; needs it); []: no box";
    commands.workspace_max: Option<[f64; 3]> = P::DoubleArray(vec![]),
        "workspace_max", Live, Range::None, xyz,
        "3 values, m: the box's upper corner; []: no box (it needs both corners)";
    /// Seconds; 0: none.
    commands.watchdog_timeout: f64 = P::Double(0.5),
        "watchdog_timeout", Live, Range::Float(0.0, 60.0), float,
        "seconds {range}: once frames stop arriving for this long after a command, send a \
         zero twist once and stop the chunk; 0: no watchdog";
    commands.twist_output: bool = P::Boolean(false),
        "twist_output", Configure, Range::None, boolean,
        "publish geometry_msgs/TwistStamped on /vla/twist_cmd (MoveIt Servo's \
         delta_twist_cmds): the delta over the control period";
    commands.frame_id: String = P::String("base_link".into()),
        "twist_frame_id", Live, Range::None, text,
        "frame_id of the twist and pose commands: the frame the actions are in";
    commands.twist_scale.linear: [f64; 3] = P::DoubleArray(vec![1.0; 3]),
        "linear_scale", Live, Range::None, scale,
        "3 factors on the twist's linear x, y, z";
    commands.twist_scale.angular: [f64; 3] = P::DoubleArray(vec![1.0; 3]),
        "angular_scale", Live, Range::None, scale,
        "3 factors on the twist's angular x, y, z (from roll, pitch, yaw deltas)";
    commands.pose_output: bool = P::Boolean(false),
        "pose_output", Configure, Range::None, boolean,
        "publish geometry_msgs/PoseStamped on /vla/pose_cmd: the end-effector pose \
         (/vla/ee_pose, or TF with base_frame and ee_frame) plus the delta, for Cartesian \
         controllers";
    commands.gripper_output: bool = P::Boolean(false),
        "gripper_output", Configure, Range::None, boolean,
        "publish the gripper value as std_msgs/Float64 on /vla/gripper_cmd";
    commands.gripper_action: bool = P::Boolean(false),
        "gripper_action", Configure, Range::None, boolean,
        "send control_msgs/GripperCommand goals to /gripper_controller/gripper_cmd when the \
         gripper's state changes (with hysteresis)";
    commands.gripper_convention: GripperConvention = P::String("open_high".into()),
        "gripper_convention", Live, Range::None, parsed,
        "open_high (OpenVLA: 1 open, 0 closed) | closed_high (1 closed)";
    commands.gripper_threshold: f64 = P::Double(0.5),
        "gripper_threshold", Live, Range::Float(0.0, 1.0), float,
        "{range}: the gripper value between open and closed";
    commands.gripper_hysteresis: f64 = P::Double(0.1),
        "gripper_hysteresis", Live, Range::Float(0.0, 0.5), float,
        "{range}: the value must pass the threshold by this much to change state";
    commands.gripper_open_position: f64 = P::Double(0.08),
        "gripper_open_position", Live, Range::Float(-10.0, 10.0), float,
        "{range}: GripperCommand position when open (m, the finger gap)";
    commands.gripper_closed_position: f64 = P::Double(0.0),
        "gripper_closed_position", Live, Range::Float(-10.0, 10.0), float,
        "{range}: GripperCommand position when closed";
    commands.gripper_max_effort: f64 = P::Double(20.0),
        "gripper_max_effort", Live, Range::Float(0.0, 10000.0), float,
        "{range}: GripperCommand max_effort (N); 0: the controller's limit";
    /// Staleness by ROS time from /clock.
    use_sim_time: bool = P::Boolean(false),
        "use_sim_time", Live, Range::None, boolean,
        "judge frame staleness by ROS time from /clock (rosgraph_msgs/Clock) instead of the \
         system clock";
    max_image_pixels: u64 = P::Integer(DEFAULT_MAX_IMAGE_PIXELS),
        "max_image_pixels", Live, Range::Int(1, 100_000_000), int,
        "{range}: frames with more pixels are refused before decoding";
    /// `~/cache_overlay`'s pixels a side per frame pixel.
    overlay_scale: u32 = P::Integer(2),
        "overlay_scale", Live, Range::Int(1, 8), int,
        "{range}: each frame pixel of ~/cache_overlay is this many pixels a side (the overlay \
         is drawn only while someone subscribes)";
    image_reliability: Reliability = P::String("best_effort".into()),
        "image_qos_reliability", Configure, Range::None, reliability,
        "best_effort | reliable: the image subscriptions (sensor data: best_effort)";
    image_depth: usize = P::Integer(1),
        "image_qos_depth", Configure, Range::Int(1, 100), int,
        "{range}: keep-last depth of the image subscriptions";
    instruction_reliability: Reliability = P::String("reliable".into()),
        "instruction_qos_reliability", Configure, Range::None, reliability,
        "best_effort | reliable: the instruction subscription";
    instruction_transient_local: bool = P::String("volatile".into()),
        "instruction_qos_durability", Configure, Range::None, transient_local,
        "volatile | transient_local: the instruction subscription";
}

/// Whether a parameter may change now: live ones always, configure-time ones while the node
/// is unconfigured.
pub fn changeable(spec: &Spec, unconfigured: bool) -> Result<(), String> {
    match spec.when {
        When::Live => Ok(()),
        When::Configure if unconfigured => Ok(()),
        When::Configure => Err(format!(
            "{} is read when the node configures; deactivate and clean it up, then set it",
            spec.name
        )),
        When::Startup => Err(format!(
            "{} is read when the process starts; start it again to change it",
            spec.name
        )),
    }
}

pub fn spec(name: &str) -> Option<&'static Spec> {
    specs().iter().find(|s| s.name == name)
}
