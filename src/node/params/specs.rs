//! Every parameter's name, description, range, default and when it may change. The cache
//! knobs' come from the policy's table (`policy::cache_config`), so the node, the CLI and
//! replay describe and bound them alike.

use ros2_client::ParameterValue;

use super::Range;
use crate::policy::cache_config::{self as knob, Knob};
use crate::policy::CacheConfig;

/// What may change while the node runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum When {
    /// From the next step on.
    Live,
    /// Read when the node configures (loads the model, and makes again the subscriptions and
    /// command outputs whose parameters changed): settable while it is unconfigured.
    Configure,
}

pub struct Spec {
    pub name: &'static str,
    pub description: &'static str,
    pub when: When,
    pub range: Range,
    pub default: fn() -> ParameterValue,
}

/// A cache knob as a live parameter: its name, description and range are the policy's.
const fn cache_knob(knob: &'static Knob, default: fn() -> ParameterValue) -> Spec {
    Spec {
        name: knob.name,
        description: knob.description,
        when: When::Live,
        range: knob.range,
        default,
    }
}

/// Frames above this are refused before decoding: 1920x1080.
pub const DEFAULT_MAX_IMAGE_PIXELS: i64 = 1920 * 1080;

pub const SPECS: &[Spec] = &[
    cache_knob(&knob::MODE, || {
        ParameterValue::String(CacheConfig::default().mode.as_str().into())
    }),
    cache_knob(&knob::MARGIN_THRESHOLD, || {
        ParameterValue::Double(CacheConfig::default().margin_threshold.into())
    }),
    cache_knob(&knob::SIMILARITY_THRESHOLD, || {
        ParameterValue::Double(CacheConfig::default().similarity_threshold.into())
    }),
    cache_knob(&knob::MAX_REUSED_PATCHES, || {
        ParameterValue::Integer(CacheConfig::default().max_reused_patches as i64)
    }),
    cache_knob(&knob::TASK_RELEVANT_PATCHES, || {
        ParameterValue::Integer(CacheConfig::default().task_relevant_patches as i64)
    }),
    cache_knob(&knob::ATTENTION_LAYER, || ParameterValue::Integer(-1)),
    cache_knob(&knob::REUSE_LAYERS, || ParameterValue::IntegerArray(vec![])),
    cache_knob(&knob::GROWTH_SMOOTHING, || {
        ParameterValue::Double(CacheConfig::default().growth_smoothing.into())
    }),
    cache_knob(&knob::MARGIN_THRESHOLD_MODE, || {
        ParameterValue::String(CacheConfig::default().margin_threshold_mode.as_str().into())
    }),
    cache_knob(&knob::GATE_MODE, || {
        ParameterValue::String(CacheConfig::default().gate_mode.as_str().into())
    }),
    cache_knob(&knob::TARGET_GATE_RATE, || {
        ParameterValue::Double(CacheConfig::default().target_gate_rate.into())
    }),
    cache_knob(&knob::MARGIN_WINDOW, || {
        ParameterValue::Integer(CacheConfig::default().margin_window as i64)
    }),
    cache_knob(&knob::MARGIN_THRESHOLD_FLOOR, || {
        ParameterValue::Double(CacheConfig::default().margin_threshold_floor.into())
    }),
    cache_knob(&knob::MARGIN_THRESHOLD_CEILING, || {
        ParameterValue::Double(CacheConfig::default().margin_threshold_ceiling.into())
    }),
    cache_knob(&knob::MARGIN_WINDOW_PER_EPISODE, || {
        ParameterValue::Boolean(CacheConfig::default().margin_window_per_episode)
    }),
    Spec {
        name: "checkpoint",
        description:
            "OpenVLA checkpoint directory (Hugging Face layout); empty: the embedded demo model",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Spec {
        name: "unnorm_key",
        description: "norm_stats key that un-normalizes actions; empty: the checkpoint's only key",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Spec {
        name: "dtype",
        description: "auto | f32 | f16 | bf16: compute dtype; auto: f32 on the CPU, bf16 on a \
                      GPU (f32 with quantize)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("auto".into()),
    },
    Spec {
        name: "device",
        description: "cpu | cuda | cuda:N: where inference runs (cuda needs a binary built \
                      with launch_scripts/build_cuda.sh)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("cpu".into()),
    },
    Spec {
        name: "quantize",
        description: "none | q8_0 | q4k: the LLM's linear layers in ggml blocks (f32 only); \
                      a gvla quantize checkpoint is quantized already",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("none".into()),
    },
    Spec {
        name: "num_threads",
        description:
            "inference threads in [0, 1024]; 0: one per physical core (leave some to DDS by \
             giving fewer)",
        when: When::Configure,
        range: Range::Int(0, 1024),
        default: || ParameterValue::Integer(0),
    },
    Spec {
        name: "image_pipeline",
        description: "how frames become the 224x224 input: hf_processor (PrismaticProcessor's PIL \
             bicubic, as predict_action and deploy.py) or tf_eval (the LIBERO evaluation \
             scripts: a frame of another size goes through a quality-95 JPEG round trip and \
             TensorFlow's antialiased lanczos3, as the RLDS training data did)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("hf_processor".into()),
    },
    Spec {
        name: "center_crop",
        description:
            "crop the centred 0.9 of the image area with TensorFlow's crop_and_resize, as the \
             published scripts do for checkpoints trained with random crops (LIBERO)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Spec {
        name: "stale_image_timeout",
        description: "seconds in [0, 3600]: no action from a frame older than this; 0: no limit",
        when: When::Live,
        range: Range::Float(0.0, 3600.0),
        default: || ParameterValue::Double(1.0),
    },
    Spec {
        name: "base_frame",
        description: "with ee_frame: the end-effector pose comes from /tf and /tf_static, \
                      ee_frame in this frame (the arm's base), instead of /vla/ee_pose",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Spec {
        name: "ee_frame",
        description: "with base_frame: the end-effector frame looked up in /tf and /tf_static",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Spec {
        name: "tf_timeout",
        description: "seconds in [0, 60]: a dynamic transform older than this is no pose (static \
                      ones never age); 0: no limit",
        when: When::Live,
        range: Range::Float(0.0, 60.0),
        default: || ParameterValue::Double(0.5),
    },
    Spec {
        name: "control_rate",
        description: "Hz in [0, 1000]: stream one action of the chunk per tick, plan the next \
                      chunk when it runs out (open loop); 0: every frame plans, its first \
                      action goes out",
        when: When::Live,
        range: Range::Float(0.0, 1000.0),
        default: || ParameterValue::Double(0.0),
    },
    Spec {
        name: "replan_remaining",
        description: "in [0, 1000]: with control_rate > 0, plan the next chunk once this many \
                      actions are left of the current one (while it streams); its actions \
                      whose time passed meanwhile are skipped. 0: plan when it runs out",
        when: When::Live,
        range: Range::Int(0, 1000),
        default: || ParameterValue::Integer(0),
    },
    Spec {
        name: "max_sync_skew",
        description: "seconds in [0, 10]: OpenVLA-OFT's wrist image and proprio must be stamped \
                      this close to the camera image; 0: no check",
        when: When::Live,
        range: Range::Float(0.0, 10.0),
        default: || ParameterValue::Double(0.1),
    },
    Spec {
        name: "action_low",
        description: "7 per-axis step limits (lower bounds) after action_scale; []: none",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Spec {
        name: "action_high",
        description: "7 per-axis step limits (upper bounds) after action_scale; []: none",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Spec {
        name: "enable_output",
        description: "send commands (Action, ActionChunk, twist, pose, gripper); false: compute \
                      and publish diagnostics only (the shipped params for real robots)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Spec {
        name: "action_scale",
        description: "in [0, 1]: factor on the end-effector deltas (not the gripper) before the \
                      limits; OpenVLA's advice for a new robot: start low",
        when: When::Live,
        range: Range::Float(0.0, 1.0),
        default: || ParameterValue::Double(1.0),
    },
    Spec {
        name: "limit_violation",
        description: "clip | refuse: an action past action_low/action_high or the workspace box \
                      is clipped to it, or not sent (both counted)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String("clip".into()),
    },
    Spec {
        name: "workspace_min",
        description: "3 values, m: the box the end effector must stay in, in the frame of \
                      the end-effector pose (/vla/ee_pose or TF; needs it); []: no box",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Spec {
        name: "workspace_max",
        description: "3 values, m: the box's upper corner; []: no box (it needs both corners)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Spec {
        name: "watchdog_timeout",
        description: "seconds in [0, 60]: once frames stop arriving for this long after a \
                      command, send a zero twist once and stop the chunk; 0: no watchdog",
        when: When::Live,
        range: Range::Float(0.0, 60.0),
        default: || ParameterValue::Double(0.5),
    },
    Spec {
        name: "twist_output",
        description: "publish geometry_msgs/TwistStamped on /vla/twist_cmd (MoveIt Servo's \
                      delta_twist_cmds): the delta over the control period",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Spec {
        name: "twist_frame_id",
        description: "frame_id of the twist and pose commands: the frame the actions are in",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String("base_link".into()),
    },
    Spec {
        name: "linear_scale",
        description: "3 factors on the twist's linear x, y, z",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![1.0; 3]),
    },
    Spec {
        name: "angular_scale",
        description: "3 factors on the twist's angular x, y, z (from roll, pitch, yaw deltas)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![1.0; 3]),
    },
    Spec {
        name: "pose_output",
        description: "publish geometry_msgs/PoseStamped on /vla/pose_cmd: the end-effector pose \
                      (/vla/ee_pose, or TF with base_frame and ee_frame) plus the delta, for \
                      Cartesian controllers",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Spec {
        name: "gripper_output",
        description: "publish the gripper value as std_msgs/Float64 on /vla/gripper_cmd",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Spec {
        name: "gripper_action",
        description: "send control_msgs/GripperCommand goals to /gripper_controller/gripper_cmd \
                      when the gripper's state changes (with hysteresis)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Spec {
        name: "gripper_convention",
        description: "open_high (OpenVLA: 1 open, 0 closed) | closed_high (1 closed)",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::String("open_high".into()),
    },
    Spec {
        name: "gripper_threshold",
        description: "in [0, 1]: the gripper value between open and closed",
        when: When::Live,
        range: Range::Float(0.0, 1.0),
        default: || ParameterValue::Double(0.5),
    },
    Spec {
        name: "gripper_hysteresis",
        description: "in [0, 0.5]: the value must pass the threshold by this much to change state",
        when: When::Live,
        range: Range::Float(0.0, 0.5),
        default: || ParameterValue::Double(0.1),
    },
    Spec {
        name: "gripper_open_position",
        description: "in [-10, 10]: GripperCommand position when open (m, the finger gap)",
        when: When::Live,
        range: Range::Float(-10.0, 10.0),
        default: || ParameterValue::Double(0.08),
    },
    Spec {
        name: "gripper_closed_position",
        description: "in [-10, 10]: GripperCommand position when closed",
        when: When::Live,
        range: Range::Float(-10.0, 10.0),
        default: || ParameterValue::Double(0.0),
    },
    Spec {
        name: "gripper_max_effort",
        description: "in [0, 10000]: GripperCommand max_effort (N); 0: the controller's limit",
        when: When::Live,
        range: Range::Float(0.0, 10000.0),
        default: || ParameterValue::Double(20.0),
    },
    Spec {
        name: "use_sim_time",
        description: "judge frame staleness by ROS time from /clock (rosgraph_msgs/Clock) \
                      instead of the system clock",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::Boolean(false),
    },
    Spec {
        name: "max_image_pixels",
        description: "in [1, 100000000]: frames with more pixels are refused before decoding",
        when: When::Live,
        range: Range::Int(1, 100_000_000),
        default: || ParameterValue::Integer(DEFAULT_MAX_IMAGE_PIXELS),
    },
    Spec {
        name: "image_qos_reliability",
        description: "best_effort | reliable: the image subscriptions (sensor data: best_effort)",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("best_effort".into()),
    },
    Spec {
        name: "image_qos_depth",
        description: "in [1, 100]: keep-last depth of the image subscriptions",
        when: When::Configure,
        range: Range::Int(1, 100),
        default: || ParameterValue::Integer(1),
    },
    Spec {
        name: "instruction_qos_reliability",
        description: "best_effort | reliable: the instruction subscription",
        when: When::Configure,
        range: Range::None,
        default: || ParameterValue::String("reliable".into()),
    },
    Spec {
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
    }
}

pub fn spec(name: &str) -> Option<&'static Spec> {
    SPECS.iter().find(|s| s.name == name)
}
