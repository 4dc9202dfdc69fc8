//! Every parameter's name, description, range, default and when it may change. The cache
//! knobs' come from the policy's table (`policy::cache_config`), so the node, the CLI and
//! replay describe and bound them alike.

use std::borrow::Cow;
use std::sync::LazyLock;

use ros2_client::ParameterValue;

use super::Range;
use crate::policy::cache_config::{self as knob, Knob, KnobValue};
use crate::policy::CacheConfig;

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

/// A parameter of the node's own (not a cache knob).
struct Own {
    name: &'static str,
    description: &'static str,
    when: When,
    range: Range,
    default: fn() -> ParameterValue,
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
            description: o.description.into(),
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

const OWN: &[Own] = &[
    Own {
        name: "robots",
        description: "robot namespaces served by this process (e.g. [arm_a, arm_b]): one node \
                      /NS/gated_vla_node per robot with its topics under /NS, its own \
                      parameters, episode, cache and lifecycle, one model, steps batched; \
                      empty: one robot on the global topics",
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::StringArray(Vec::new()),
    },
    Own {
        name: "checkpoint",
        description:
            "OpenVLA checkpoint directory (Hugging Face layout); empty: the embedded demo model",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Own {
        name: "unnorm_key",
        description: "norm_stats key that un-normalizes actions; empty: the checkpoint's only key",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Own {
        name: "dtype",
        description: "auto | f32 | f16 | bf16: compute dtype; auto: f32 on the CPU, bf16 on a \
                      GPU (f32 with quantize)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("auto".into()),
    },
    Own {
        name: "device",
        description: "cpu | cuda | cuda:N: where inference runs (cuda needs a binary built \
                      with launch_scripts/build_cuda.sh)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("cpu".into()),
    },
    Own {
        name: "quantize",
        description: "none | q8_0 | q4k: the LLM's linear layers in ggml blocks (f32 only); \
                      a gvla quantize checkpoint is quantized already",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("none".into()),
    },
    Own {
        name: "num_threads",
        description:
            "inference threads in [0, 1024]; 0: one per physical core (leave some to DDS by \
             giving fewer)",
        when: When::Configure,
        range: Range::Int(0, 1024),
        default: || ParameterValue::Integer(0),
    },
    Own {
        name: "image_pipeline",
        description: "how frames become the 224x224 input: hf_processor (PrismaticProcessor's PIL \
             bicubic, as predict_action and deploy.py) or tf_eval (the LIBERO evaluation \
             scripts: a frame of another size goes through a quality-95 JPEG round trip and \
             TensorFlow's antialiased lanczos3, as the RLDS training data did)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("hf_processor".into()),
    },
    Own {
        name: "center_crop",
        description:
            "crop the centred 0.9 of the image area with TensorFlow's crop_and_resize, as the \
             published scripts do for checkpoints trained with random crops (LIBERO)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Own {
        name: "stale_image_timeout",
        description: "seconds in [0, 3600]: no action from a frame older than this; 0: no limit",
        when: When::Live,
        range: Range::Float(0.0, 3600.0),
        default: || ParameterValue::Double(1.0),
    },
    Own {
        name: "base_frame",
        description: "with ee_frame: the end-effector pose comes from /tf and /tf_static, \
                      ee_frame in this frame (the arm's base), instead of /vla/ee_pose",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Own {
        name: "ee_frame",
        description: "with base_frame: the end-effector frame looked up in /tf and /tf_static",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Own {
        name: "tf_timeout",
        description: "seconds in [0, 60]: a dynamic transform older than this is no pose (static \
                      ones never age); 0: no limit",
        when: When::Live,
        range: Range::Float(0.0, 60.0),
        default: || ParameterValue::Double(0.5),
    },
    Own {
        name: "control_rate",
        description: "Hz in [0, 1000]: stream one action of the chunk per tick, plan the next \
                      chunk when it runs out (open loop); 0: every frame plans, its first \
                      action goes out",
        when: When::Live,
        range: Range::Float(0.0, 1000.0),
        default: || ParameterValue::Double(0.0),
    },
    Own {
        name: "replan_remaining",
        description: "in [0, 1000]: with control_rate > 0, plan the next chunk once this many \
                      actions are left of the current one (while it streams); its actions \
                      whose time passed meanwhile are skipped. 0: plan when it runs out",
        when: When::Live,
        range: Range::Int(0, 1000),
        default: || ParameterValue::Integer(0),
    },
    Own {
        name: "max_sync_skew",
        description: "seconds in [0, 10]: OpenVLA-OFT's wrist image and proprio must be stamped \
                      this close to the camera image; 0: no check",
        when: When::Live,
        range: Range::Float(0.0, 10.0),
        default: || ParameterValue::Double(0.1),
    },
    Own {
        name: "action_low",
        description: "7 per-axis step limits (lower bounds) after action_scale; []: none",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Own {
        name: "action_high",
        description: "7 per-axis step limits (upper bounds) after action_scale; []: none",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Own {
        name: "enable_output",
        description: "send commands (Action, ActionChunk, twist, pose, gripper); false: compute \
                      and publish diagnostics only (the shipped params for real robots)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Own {
        name: "action_scale",
        description: "in [0, 1]: factor on the end-effector deltas (not the gripper) before the \
                      limits; OpenVLA's advice for a new robot: start low",
        when: When::Live,
        range: Range::Float(0.0, 1.0),
        default: || ParameterValue::Double(1.0),
    },
    Own {
        name: "limit_violation",
        description: "clip | refuse: an action past action_low/action_high or the workspace box \
                      is clipped to it, or not sent (both counted)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String("clip".into()),
    },
    Own {
        name: "workspace_min",
        description: "3 values, m: the box the end effector must stay in, in the frame of \
                      the end-effector pose (/vla/ee_pose or TF; needs it); []: no box",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Own {
        name: "workspace_max",
        description: "3 values, m: the box's upper corner; []: no box (it needs both corners)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Own {
        name: "watchdog_timeout",
        description: "seconds in [0, 60]: once frames stop arriving for this long after a \
                      command, send a zero twist once and stop the chunk; 0: no watchdog",
        when: When::Live,
        range: Range::Float(0.0, 60.0),
        default: || ParameterValue::Double(0.5),
    },
    Own {
        name: "twist_output",
        description: "publish geometry_msgs/TwistStamped on /vla/twist_cmd (MoveIt Servo's \
                      delta_twist_cmds): the delta over the control period",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Own {
        name: "twist_frame_id",
        description: "frame_id of the twist and pose commands: the frame the actions are in",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String("base_link".into()),
    },
    Own {
        name: "linear_scale",
        description: "3 factors on the twist's linear x, y, z",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![1.0; 3]),
    },
    Own {
        name: "angular_scale",
        description: "3 factors on the twist's angular x, y, z (from roll, pitch, yaw deltas)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![1.0; 3]),
    },
    Own {
        name: "pose_output",
        description: "publish geometry_msgs/PoseStamped on /vla/pose_cmd: the end-effector pose \
                      (/vla/ee_pose, or TF with base_frame and ee_frame) plus the delta, for \
                      Cartesian controllers",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Own {
        name: "gripper_output",
        description: "publish the gripper value as std_msgs/Float64 on /vla/gripper_cmd",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Own {
        name: "gripper_action",
        description: "send control_msgs/GripperCommand goals to /gripper_controller/gripper_cmd \
                      when the gripper's state changes (with hysteresis)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Own {
        name: "gripper_convention",
        description: "open_high (OpenVLA: 1 open, 0 closed) | closed_high (1 closed)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String("open_high".into()),
    },
    Own {
        name: "gripper_threshold",
        description: "in [0, 1]: the gripper value between open and closed",
        when: When::Live,
        range: Range::Float(0.0, 1.0),
        default: || ParameterValue::Double(0.5),
    },
    Own {
        name: "gripper_hysteresis",
        description: "in [0, 0.5]: the value must pass the threshold by this much to change state",
        when: When::Live,
        range: Range::Float(0.0, 0.5),
        default: || ParameterValue::Double(0.1),
    },
    Own {
        name: "gripper_open_position",
        description: "in [-10, 10]: GripperCommand position when open (m, the finger gap)",
        when: When::Live,
        range: Range::Float(-10.0, 10.0),
        default: || ParameterValue::Double(0.08),
    },
    Own {
        name: "gripper_closed_position",
        description: "in [-10, 10]: GripperCommand position when closed",
        when: When::Live,
        range: Range::Float(-10.0, 10.0),
        default: || ParameterValue::Double(0.0),
    },
    Own {
        name: "gripper_max_effort",
        description: "in [0, 10000]: GripperCommand max_effort (N); 0: the controller's limit",
        when: When::Live,
        range: Range::Float(0.0, 10000.0),
        default: || ParameterValue::Double(20.0),
    },
    Own {
        name: "use_sim_time",
        description: "judge frame staleness by ROS time from /clock (rosgraph_msgs/Clock) \
                      instead of the system clock",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Own {
        name: "max_image_pixels",
        description: "in [1, 100000000]: frames with more pixels are refused before decoding",
        when: When::Live,
        range: Range::Int(1, 100_000_000),
        default: || ParameterValue::Integer(DEFAULT_MAX_IMAGE_PIXELS),
    },
    Own {
        name: "overlay_scale",
        description: "in [1, 8]: each frame pixel of ~/cache_overlay is this many pixels a side \
                      (the overlay is drawn only while someone subscribes)",
        when: When::Live,
        range: Range::Int(1, 8),
        default: || ParameterValue::Integer(2),
    },
    Own {
        name: "image_qos_reliability",
        description: "best_effort | reliable: the image subscriptions (sensor data: best_effort)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("best_effort".into()),
    },
    Own {
        name: "image_qos_depth",
        description: "in [1, 100]: keep-last depth of the image subscriptions",
        when: When::Configure,
        range: Range::Int(1, 100),
        default: || ParameterValue::Integer(1),
    },
    Own {
        name: "instruction_qos_reliability",
        description: "best_effort | reliable: the instruction subscription",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("reliable".into()),
    },
    Own {
        name: "instruction_qos_durability",
        description: "volatile | transient_local: the instruction subscription",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("volatile".into()),
    },
];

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
