//! The layer between the policy and its front ends (the node, `gvla predict`, replay, the
//! simulator, the bench), so that what replay and the simulator measure is what the robot
//! gets: one control step ([`step`]: freshness, companions, engine step, guard, record), one
//! way to build the engine ([`build`]), OpenVLA-OFT's companions of a camera frame
//! ([`companions`]), the action guard and its clock ([`guard`]), the commands a controller
//! takes ([`commands`]), the compute device ([`device`]), one step record
//! ([`record`]), image decoding ([`image`]), the transform tree ([`tf`]) and the embedded
//! policy ([`embedded`]).
//! ROS-agnostic: it speaks the engine's API and plain message structs, never DDS.

pub mod build;
pub mod commands;
pub mod companions;
pub mod device;
pub mod embedded;
pub mod guard;
pub mod image;
pub mod record;
pub mod step;
pub mod tf;

pub use build::{family_defaults, EngineSpec, ModelCache};
pub use companions::{CompanionError, Companions, Needs, Stamped};
pub use device::{ComputeDevice, DeviceError};
pub use guard::{ActionGuard, Clock, GuardConfig, GuardedChunk, Refusal, Violation, Workspace};
pub use record::{FrameStamp, NodeState, StepRecord};
pub use step::{Admitted, Skipped, StepClock, StepController, StepError, StepInput, Stepped};

use crate::policy::Engine;

/// What the engine's checkpoint takes beside the camera image.
pub fn needs(engine: &Engine) -> Needs {
    Needs {
        wrist: engine.images_per_observation() > 1,
        proprio: engine.needs_proprio(),
    }
}
