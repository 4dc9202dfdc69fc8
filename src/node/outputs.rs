//! What the worker publishes through: the node's DDS publishers ([`wiring`](super::wiring)),
//! a recorder in tests.

use super::overlay::CacheOverlay;
use crate::msgs::{self, CacheDiagnostics};

/// Where the worker's messages go: DDS publishers in the node, a recorder in tests.
pub trait Outputs {
    fn action(&self, msg: msgs::Action) -> Result<(), String>;
    fn chunk(&self, msg: msgs::ActionChunk) -> Result<(), String>;
    fn diagnostics(&self, msg: CacheDiagnostics) -> Result<(), String>;
    fn twist(&self, msg: msgs::TwistStamped) -> Result<(), String>;
    fn pose(&self, msg: msgs::PoseStamped) -> Result<(), String>;
    fn gripper(&self, msg: msgs::Float64) -> Result<(), String>;
    fn gripper_goal(&self, goal: msgs::GripperCommandGoal) -> Result<(), String>;
    /// A step's overlay, to draw and publish off the control path; false: dropped, the
    /// one before it still being drawn.
    fn overlay(&self, overlay: CacheOverlay) -> Result<bool, String>;
}
