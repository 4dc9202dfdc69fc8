//! The ROS names, QoS and domain that the node, the simulator's ROS side, replay and
//! calibration share: what a robot's launch files remap and a bag records.

use anyhow::{bail, Result};
use ros2_client::qos::{History, WhenFull};
use ros2_client::QosProfile;

pub const IMAGE_TOPIC: &str = "/camera/image_raw";
pub const COMPRESSED_TOPIC: &str = "/camera/image_raw/compressed";
pub const WRIST_TOPIC: &str = "/camera/wrist/image_raw";
pub const WRIST_COMPRESSED_TOPIC: &str = "/camera/wrist/image_raw/compressed";
pub const PROPRIO_TOPIC: &str = "/vla/proprio";
pub const INSTRUCTION_TOPIC: &str = "/vla/instruction";
pub const ACTION_TOPIC: &str = "/vla/action";
pub const CHUNK_TOPIC: &str = "/vla/action_chunk";
pub const CACHE_DIAGNOSTICS_TOPIC: &str = "/vla/cache_diagnostics";
/// Private to the node: each robot's under its own name.
pub const CACHE_OVERLAY_TOPIC: &str = "~/cache_overlay";
pub const DIAGNOSTICS_TOPIC: &str = "/diagnostics";
pub const CLOCK_TOPIC: &str = "/clock";
pub const EE_POSE_TOPIC: &str = "/vla/ee_pose";
pub const TF_TOPIC: &str = "/tf";
pub const TF_STATIC_TOPIC: &str = "/tf_static";
pub const TWIST_TOPIC: &str = "/vla/twist_cmd";
pub const POSE_TOPIC: &str = "/vla/pose_cmd";
pub const GRIPPER_TOPIC: &str = "/vla/gripper_cmd";
pub const SUCCESS_TOPIC: &str = "/vla/task_success";
/// ros2_control's gripper_action_controller serves `<controller>/gripper_cmd`.
pub const GRIPPER_ACTION: &str = "/gripper_controller/gripper_cmd";

/// Reliable, keep-last 10: what the node publishes with, and the simulator's loop too.
pub fn publisher_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .history(History::KeepLast { depth: 10 })
}

/// `ROS_DOMAIN_ID`, which ros2-client does not read by itself.
pub fn domain_id() -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(v) if v.trim().is_empty() => Ok(0),
        Ok(v) => match v.trim().parse::<u16>() {
            Ok(d) if d <= 232 => Ok(d),
            _ => bail!("ROS_DOMAIN_ID {v:?} is not a domain id in 0..=232"),
        },
    }
}
