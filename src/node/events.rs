//! What the node tells the RunPolicy action server while a goal runs: each step planned and
//! action sent (from the DDS outputs), each fault (from [`super::shared::Shared`]) and the end
//! of the active state (from the lifecycle).

use crate::msgs;

#[derive(Debug, Clone)]
pub enum StepEvent {
    Step(msgs::CacheDiagnostics),
    Action(msgs::Action),
    /// A frame or step that did not become an action, with its reason.
    Fault(String),
    /// The node left the active state: no goal outlives it.
    Deactivated,
}

pub type StepEvents = smol::channel::Sender<StepEvent>;
