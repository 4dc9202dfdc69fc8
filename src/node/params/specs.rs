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
    /// Read at start-up only; a later set is refused.
    Startup,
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
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Spec {
        name: "unnorm_key",
        description: "norm_stats key that un-normalizes actions; empty: the checkpoint's only key",
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::String(String::new()),
    },
    Spec {
        name: "dtype",
        description: "f32 | f16: compute dtype",
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::String("f32".into()),
    },
    Spec {
        name: "quantize",
        description: "none | q8_0 | q4k: the LLM's linear layers in ggml blocks (f32 only); \
                      a gvla quantize checkpoint is quantized already",
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::String("none".into()),
    },
    Spec {
        name: "num_threads",
        description:
            "inference threads in [0, 1024]; 0: every core (leave some to DDS by giving fewer)",
        when: When::Startup,
        range: Range::Int(0, 1024),
        default: || ParameterValue::Integer(0),
    },
    Spec {
        name: "center_crop",
        description: "center-crop 0.9 of the image area before resizing (the LIBERO convention)",
        when: When::Startup,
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
        name: "control_rate",
        description: "Hz in [0, 1000]: stream one action of the chunk per tick, plan the next \
                      chunk when it runs out (open loop); 0: every frame plans, its first \
                      action goes out",
        when: When::Live,
        range: Range::Float(0.0, 1000.0),
        default: || ParameterValue::Double(0.0),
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
        description: "7 lower bounds the action is clipped to; []: no clipping",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
    },
    Spec {
        name: "action_high",
        description: "7 upper bounds the action is clipped to; []: no clipping",
        when: When::Live,
        range: Range::None,
        default: || ParameterValue::DoubleArray(vec![]),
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
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::String("best_effort".into()),
    },
    Spec {
        name: "image_qos_depth",
        description: "in [1, 100]: keep-last depth of the image subscriptions",
        when: When::Startup,
        range: Range::Int(1, 100),
        default: || ParameterValue::Integer(1),
    },
    Spec {
        name: "instruction_qos_reliability",
        description: "best_effort | reliable: the instruction subscription",
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::String("reliable".into()),
    },
    Spec {
        name: "instruction_qos_durability",
        description: "volatile | transient_local: the instruction subscription",
        when: When::Startup,
        range: Range::None,
        default: || ParameterValue::String("volatile".into()),
    },
];

pub fn spec(name: &str) -> Option<&'static Spec> {
    SPECS.iter().find(|s| s.name == name)
}
