//! The managed-node (lifecycle_msgs) state machine: the states and transitions as
//! lifecycle_msgs numbers them, which transition a request names from a state, and the graph
//! that `~/get_available_transitions` and `~/get_transition_graph` answer with. What each
//! transition does is the node's.

use crate::msgs::{LifecycleState, LifecycleTransition, TransitionDescription};

/// Primary and transition states, as lifecycle_msgs/msg/State numbers them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum State {
    Unconfigured = 1,
    Inactive = 2,
    Active = 3,
    Finalized = 4,
    Configuring = 10,
    CleaningUp = 11,
    ShuttingDown = 12,
    Activating = 13,
    Deactivating = 14,
}

impl State {
    pub fn label(self) -> &'static str {
        match self {
            Self::Unconfigured => "unconfigured",
            Self::Inactive => "inactive",
            Self::Active => "active",
            Self::Finalized => "finalized",
            Self::Configuring => "configuring",
            Self::CleaningUp => "cleaningup",
            Self::ShuttingDown => "shuttingdown",
            Self::Activating => "activating",
            Self::Deactivating => "deactivating",
        }
    }

    pub fn msg(self) -> LifecycleState {
        LifecycleState {
            id: self as u8,
            label: self.label().into(),
        }
    }

    pub const PRIMARY: [State; 4] = [
        Self::Unconfigured,
        Self::Inactive,
        Self::Active,
        Self::Finalized,
    ];
}

/// The transitions a client may request, as lifecycle_msgs/msg/Transition numbers them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Transition {
    Configure = 1,
    Cleanup = 2,
    Activate = 3,
    Deactivate = 4,
    UnconfiguredShutdown = 5,
    InactiveShutdown = 6,
    ActiveShutdown = 7,
}

/// Every requestable transition: (transition, from, through, to on success).
const GRAPH: [(Transition, State, State, State); 7] = [
    (
        Transition::Configure,
        State::Unconfigured,
        State::Configuring,
        State::Inactive,
    ),
    (
        Transition::Cleanup,
        State::Inactive,
        State::CleaningUp,
        State::Unconfigured,
    ),
    (
        Transition::Activate,
        State::Inactive,
        State::Activating,
        State::Active,
    ),
    (
        Transition::Deactivate,
        State::Active,
        State::Deactivating,
        State::Inactive,
    ),
    (
        Transition::UnconfiguredShutdown,
        State::Unconfigured,
        State::ShuttingDown,
        State::Finalized,
    ),
    (
        Transition::InactiveShutdown,
        State::Inactive,
        State::ShuttingDown,
        State::Finalized,
    ),
    (
        Transition::ActiveShutdown,
        State::Active,
        State::ShuttingDown,
        State::Finalized,
    ),
];

impl Transition {
    pub fn label(self) -> &'static str {
        match self {
            Self::Configure => "configure",
            Self::Cleanup => "cleanup",
            Self::Activate => "activate",
            Self::Deactivate => "deactivate",
            Self::UnconfiguredShutdown | Self::InactiveShutdown | Self::ActiveShutdown => {
                "shutdown"
            }
        }
    }

    pub fn msg(self) -> LifecycleTransition {
        LifecycleTransition {
            id: self as u8,
            label: self.label().into(),
        }
    }

    /// The requested transition from `state`: by id, or by label when the id is 0 (as
    /// `ros2 lifecycle set` may send), with its intermediate and goal states.
    pub fn requested(
        state: State,
        request: &LifecycleTransition,
    ) -> Option<(Transition, State, State)> {
        GRAPH
            .iter()
            .find(|(t, from, _, _)| {
                *from == state
                    && if request.id != 0 {
                        *t as u8 == request.id
                    } else {
                        t.label() == request.label
                    }
            })
            .map(|&(t, _, through, to)| (t, through, to))
    }

    /// The callback's outcome as lifecycle_msgs numbers it (`on_configure` success 10,
    /// failure 11, ...): the second event of a transition.
    pub fn outcome(self, success: bool) -> LifecycleTransition {
        let base = match self {
            Self::Configure => 10,
            Self::Cleanup => 20,
            Self::UnconfiguredShutdown | Self::InactiveShutdown | Self::ActiveShutdown => 30,
            Self::Activate => 40,
            Self::Deactivate => 50,
        };
        LifecycleTransition {
            id: base + u8::from(!success),
            label: if success {
                "transition_success"
            } else {
                "transition_failure"
            }
            .into(),
        }
    }
}

fn description(t: Transition, from: State, to: State) -> TransitionDescription {
    TransitionDescription {
        transition: t.msg(),
        start_state: from.msg(),
        goal_state: to.msg(),
    }
}

/// The transitions a client may request from `state`.
pub fn available(state: State) -> Vec<TransitionDescription> {
    GRAPH
        .iter()
        .filter(|(_, from, _, _)| *from == state)
        .map(|&(t, from, _, to)| description(t, from, to))
        .collect()
}

/// Every requestable transition.
pub fn graph() -> Vec<TransitionDescription> {
    GRAPH
        .iter()
        .map(|&(t, from, _, to)| description(t, from, to))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn by_id(id: u8) -> LifecycleTransition {
        LifecycleTransition {
            id,
            label: String::new(),
        }
    }

    #[test]
    fn transitions_follow_the_managed_node_graph() {
        let configure = Transition::requested(State::Unconfigured, &by_id(1));
        assert_eq!(
            configure,
            Some((Transition::Configure, State::Configuring, State::Inactive))
        );
        assert_eq!(Transition::requested(State::Unconfigured, &by_id(3)), None);
        let by_label = LifecycleTransition {
            id: 0,
            label: "shutdown".into(),
        };
        let (t, _, to) = Transition::requested(State::Active, &by_label).unwrap();
        assert_eq!((t, to), (Transition::ActiveShutdown, State::Finalized));
        let from_inactive: Vec<u8> = available(State::Inactive)
            .iter()
            .map(|d| d.transition.id)
            .collect();
        assert_eq!(from_inactive, [2, 3, 6]);
        assert!(available(State::Finalized).is_empty());
        assert_eq!(Transition::Activate.outcome(false).id, 41);
        assert_eq!(graph().len(), 7);
    }
}
