//! The node as a managed (lifecycle) node: what each transition does to the engine and the
//! worker ([`lifecycle`] has the graph): `configure` loads the checkpoint, `activate` starts
//! the worker, `deactivate` stops it (commands stop, the cache is dropped), `cleanup` frees
//! the model, `shutdown` ends in finalized. Served as the standard `~/change_state`,
//! `~/get_state`, `~/get_available_states`, `~/get_available_transitions` and
//! `~/get_transition_graph`, with every step on `~/transition_event`. A failed transition is
//! reported in its result and the log, and the node stays up in the state it started from.

use std::cell::RefCell;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use anyhow::{anyhow, Context as _, Result};
use ros2_client::{Message, Node, Publisher, Server};

use super::events::StepEvents;
use super::params::Settings;
use super::ros::args::Names;
use super::ros::entities::{serve, Wiring};
use super::ros::lifecycle::{self, State, Transition};
use super::shared::{lock, Shared};
use super::startup::{build_engine, StartupParameters};
use super::wiring::{DdsOutputs, GripperClient, KeptEntities, Resubscribe, WiredSettings};
use super::worker::Worker;
use super::Host;
use crate::msgs::{self, ChangeStateRequest, ChangeStateResponse, TriggerRequest};
use crate::policy::cache_config as knob;
use crate::policy::Engine;

impl Message for ChangeStateRequest {}
impl Message for ChangeStateResponse {}
impl Message for msgs::GetStateResponse {}
impl Message for msgs::GetAvailableStatesResponse {}
impl Message for msgs::GetAvailableTransitionsResponse {}

/// The cache knobs a model family resolves when the user left them unset.
const RESOLVED: [&str; 3] = [
    knob::MARGIN_THRESHOLD.name,
    knob::MAX_REUSED_PATCHES.name,
    knob::TASK_RELEVANT_PATCHES.name,
];

/// What the node holds in each primary state.
enum Phase {
    Unconfigured(Box<DdsOutputs>),
    Inactive(Box<Engine>, Box<DdsOutputs>),
    Active(JoinHandle<(Engine, DdsOutputs)>),
    /// The publishers stay until the process ends: dropping DDS writers inside the
    /// executor stalls it.
    Finalized {
        _kept: Option<Box<DdsOutputs>>,
    },
}

type LifecycleServer<Resp> = Server<TriggerRequest, Resp>;

const LIFECYCLE: &str = "lifecycle_msgs";

/// What a configure needs to make the DDS entities again when their parameters changed.
pub struct Rewiring {
    pub names: Names,
    pub events: StepEvents,
    /// To the task that serves the subscriptions.
    pub resubscribe: smol::channel::Sender<Resubscribe>,
    /// To the task that runs the gripper action client.
    pub gripper: smol::channel::Sender<Option<GripperClient>>,
    /// What the entities in use were made from.
    pub wired: Mutex<WiredSettings>,
    /// The entities they replaced.
    pub kept: Arc<KeptEntities>,
}

pub struct Managed {
    shared: Arc<Shared>,
    startup: StartupParameters,
    /// The engine thread and models this robot shares with the process's others.
    host: Host,
    rewiring: Rewiring,
    /// What the "ready" line names: the node, its domain and topics.
    banner: String,
    /// `None` while a transition runs.
    phase: Mutex<Option<Phase>>,
    state: Mutex<State>,
    events: Publisher<msgs::TransitionEvent>,
    change_state: Server<ChangeStateRequest, ChangeStateResponse>,
    get_state: LifecycleServer<msgs::GetStateResponse>,
    available_states: LifecycleServer<msgs::GetAvailableStatesResponse>,
    available_transitions: LifecycleServer<msgs::GetAvailableTransitionsResponse>,
    transition_graph: LifecycleServer<msgs::GetAvailableTransitionsResponse>,
}

impl Managed {
    pub fn new(
        w: &mut Wiring,
        shared: Arc<Shared>,
        (startup, host): (StartupParameters, Host),
        (outputs, rewiring): (DdsOutputs, Rewiring),
        banner: String,
    ) -> Result<Self> {
        shared.set_lifecycle_state(State::Unconfigured.label(), false);
        Ok(Self {
            shared,
            startup,
            host,
            rewiring,
            banner,
            phase: Mutex::new(Some(Phase::Unconfigured(Box::new(outputs)))),
            state: Mutex::new(State::Unconfigured),
            events: w.advertise("~/transition_event", ("lifecycle_msgs", "TransitionEvent"))?,
            change_state: w.service("~/change_state", (LIFECYCLE, "ChangeState"))?,
            get_state: w.service("~/get_state", (LIFECYCLE, "GetState"))?,
            available_states: w
                .service("~/get_available_states", (LIFECYCLE, "GetAvailableStates"))?,
            available_transitions: w.service(
                "~/get_available_transitions",
                (LIFECYCLE, "GetAvailableTransitions"),
            )?,
            transition_graph: w.service(
                "~/get_transition_graph",
                (LIFECYCLE, "GetAvailableTransitions"),
            )?,
        })
    }

    pub fn state(&self) -> State {
        *lock(&self.state)
    }

    fn enter(&self, transition: msgs::LifecycleTransition, to: State) {
        let from = std::mem::replace(&mut *lock(&self.state), to);
        self.shared
            .set_lifecycle_state(to.label(), to == State::Active);
        let event = msgs::TransitionEvent {
            timestamp: msgs::Time::now().as_nanos().max(0) as u64,
            transition,
            start_state: from.msg(),
            goal_state: to.msg(),
        };
        if let Err(e) = self.events.publish(event) {
            tracing::warn!("cannot publish the transition event: {e:?}");
        }
    }

    /// Runs a requested transition; false (and the state it started from) when it is not
    /// available or its work failed.
    pub async fn change(&self, node: &RefCell<Node>, request: &msgs::LifecycleTransition) -> bool {
        let state = self.state();
        let Some((transition, through, to)) = Transition::requested(state, request) else {
            tracing::warn!(
                "transition {} {:?} is not available from {}",
                request.id,
                request.label,
                state.label()
            );
            return false;
        };
        self.enter(transition.msg(), through);
        let phase = lock(&self.phase).take().expect("one transition at a time");
        let (result, phase) = self.run(transition, phase, node).await;
        let lost = matches!(phase, Phase::Finalized { .. });
        *lock(&self.phase) = Some(phase);
        let success = result.is_ok();
        match result {
            Ok(()) => tracing::info!("lifecycle: {} -> {}", state.label(), to.label()),
            Err(e) => tracing::error!("lifecycle: {} failed: {e:#}", transition.label()),
        }
        let now = match (success, lost) {
            (true, _) => to,
            (false, true) => State::Finalized,
            (false, false) => state,
        };
        self.enter(transition.outcome(success), now);
        if now == State::Active {
            tracing::info!("ready: {}", self.banner);
        }
        success
    }

    /// The work of one transition: the phase it leaves, or the phase it started from.
    async fn run(
        &self,
        transition: Transition,
        phase: Phase,
        node: &RefCell<Node>,
    ) -> (Result<()>, Phase) {
        match (transition, phase) {
            (Transition::Configure, Phase::Unconfigured(outputs)) => {
                let outputs = match self.rewire(node, outputs).await {
                    Ok(outputs) => outputs,
                    Err((e, outputs)) => return (Err(e), Phase::Unconfigured(outputs)),
                };
                match self.configure(node).await {
                    Ok(engine) => (Ok(()), Phase::Inactive(Box::new(engine), outputs)),
                    Err(e) => (Err(e), Phase::Unconfigured(outputs)),
                }
            }
            (Transition::Activate, Phase::Inactive(engine, outputs)) => {
                match self.activate(*engine, *outputs) {
                    Ok(worker) => (Ok(()), Phase::Active(worker)),
                    Err(e) => (Err(e), Phase::Finalized { _kept: None }),
                }
            }
            (Transition::Deactivate, Phase::Active(worker)) => {
                let (mut engine, outputs) = self.stop(worker).await;
                engine.reset();
                (Ok(()), Phase::Inactive(Box::new(engine), Box::new(outputs)))
            }
            (Transition::Cleanup, Phase::Inactive(engine, outputs)) => {
                drop(engine);
                (Ok(()), Phase::Unconfigured(outputs))
            }
            // The shutdowns.
            (_, Phase::Active(worker)) => {
                let (_, outputs) = self.stop(worker).await;
                (
                    Ok(()),
                    Phase::Finalized {
                        _kept: Some(Box::new(outputs)),
                    },
                )
            }
            (_, Phase::Inactive(_, outputs) | Phase::Unconfigured(outputs)) => (
                Ok(()),
                Phase::Finalized {
                    _kept: Some(outputs),
                },
            ),
            (_, finalized) => (Ok(()), finalized),
        }
    }

    /// Makes the subscriptions and command outputs again where their parameters changed
    /// since they were made; the outputs to configure with, or the error and the old ones.
    async fn rewire(
        &self,
        node: &RefCell<Node>,
        outputs: Box<DdsOutputs>,
    ) -> Result<Box<DdsOutputs>, (anyhow::Error, Box<DdsOutputs>)> {
        let settings = self.shared.settings();
        let wanted = WiredSettings::of(&settings);
        let wired = *lock(&self.rewiring.wired);
        if wanted.inputs_differ(&wired) {
            if let Err(e) = self.resubscribe(&settings).await {
                return Err((e, outputs));
            }
            tracing::info!(
                image_qos_reliability = ?settings.image_reliability,
                image_qos_depth = settings.image_depth,
                instruction_qos_reliability = ?settings.instruction_reliability,
                instruction_transient_local = settings.instruction_transient_local,
                "subscriptions made again"
            );
        }
        let outputs = if wanted.outputs_differ(&wired) {
            let made = DdsOutputs::advertise(
                &mut Wiring {
                    node: &mut node.borrow_mut(),
                    names: &self.rewiring.names,
                },
                &settings,
                self.rewiring.events.clone(),
            );
            let (new, gripper) = match made {
                Ok(made) => made,
                Err(e) => return Err((e.context("cannot make the command outputs"), outputs)),
            };
            self.rewiring.kept.keep(outputs);
            let _ = self.rewiring.gripper.send(gripper).await;
            let c = &settings.commands;
            tracing::info!(
                twist_output = c.twist_output,
                pose_output = c.pose_output,
                gripper_output = c.gripper_output,
                gripper_action = c.gripper_action,
                "command outputs made again"
            );
            Box::new(new)
        } else {
            outputs
        };
        *lock(&self.rewiring.wired) = wanted;
        Ok(outputs)
    }

    /// Asks the subscriptions' task to make them again, and waits until it has.
    async fn resubscribe(&self, settings: &Settings) -> Result<()> {
        let (done, made) = smol::channel::bounded(1);
        let request = Resubscribe {
            settings: settings.clone(),
            done,
        };
        self.rewiring
            .resubscribe
            .send(request)
            .await
            .map_err(|_| anyhow!("the subscriptions' task has ended"))?;
        match made.recv().await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(anyhow!("cannot make the subscriptions again: {e}")),
            Err(_) => Err(anyhow!("the subscriptions' task has ended")),
        }
    }

    /// Loads the checkpoint off the executor (a 7B takes minutes), then shows the settings
    /// it resolved (the family's θ_m and patch counts) in the parameters.
    async fn configure(&self, node: &RefCell<Node>) -> Result<Engine> {
        // The parameters as they are now: configure-time ones may have changed since start.
        let mut startup = self.startup.clone();
        startup.settings = Settings::clone(&self.shared.settings());
        let models = self.host.models.clone();
        let span = tracing::Span::current();
        let (engine, startup) = smol::unblock(move || {
            let _robot = span.enter();
            let engine = build_engine(&mut startup, &models)?;
            anyhow::Ok((engine, startup))
        })
        .await?;
        self.shared.replace_settings(startup.settings.clone());
        for name in RESOLVED {
            let value = &startup.values[name];
            if node.borrow().get_parameter(name).as_ref() != Some(value) {
                node.borrow()
                    .set_parameter(name, value.clone())
                    .map_err(|e| anyhow!("cannot show the resolved {name}: {e}"))?;
            }
        }
        Ok(engine)
    }

    /// Starts the worker thread; a failure to spawn it (the system is out of threads)
    /// loses the engine and finalizes the node.
    fn activate(
        &self,
        engine: Engine,
        outputs: DdsOutputs,
    ) -> Result<JoinHandle<(Engine, DdsOutputs)>> {
        self.shared.prepare_worker();
        let worker = Worker::new(
            engine,
            Arc::clone(&self.shared),
            outputs,
            &self.host.scheduler,
        )?;
        // The robot's span (a process serving several) goes with its worker.
        let span = tracing::Span::current();
        std::thread::Builder::new()
            .name("inference".into())
            .spawn(move || span.in_scope(|| worker.run()))
            .context("cannot start the inference thread")
    }

    /// Ends the worker (it stops the arm) and takes the engine back.
    async fn stop(&self, worker: JoinHandle<(Engine, DdsOutputs)>) -> (Engine, DdsOutputs) {
        self.shared.stop_worker();
        let stopped = smol::unblock(move || worker.join())
            .await
            .unwrap_or_else(|_| panic!("the inference thread panicked"));
        self.shared.drop_unclaimed();
        stopped
    }

    /// Serves the lifecycle services until the node stops.
    pub async fn serve(&self, node: &RefCell<Node>) {
        futures::join!(
            serve(
                &self.change_state,
                "~/change_state",
                |r: ChangeStateRequest| async move {
                    ChangeStateResponse {
                        success: self.change(node, &r.transition).await,
                    }
                }
            ),
            serve(&self.get_state, "~/get_state", |_| async {
                msgs::GetStateResponse {
                    current_state: self.state().msg(),
                }
            }),
            serve(
                &self.available_states,
                "~/get_available_states",
                |_| async {
                    msgs::GetAvailableStatesResponse {
                        available_states: State::PRIMARY.iter().map(|s| s.msg()).collect(),
                    }
                }
            ),
            serve(
                &self.available_transitions,
                "~/get_available_transitions",
                |_| async {
                    msgs::GetAvailableTransitionsResponse {
                        available_transitions: lifecycle::available(self.state()),
                    }
                }
            ),
            serve(
                &self.transition_graph,
                "~/get_transition_graph",
                |_| async {
                    msgs::GetAvailableTransitionsResponse {
                        available_transitions: lifecycle::graph(),
                    }
                }
            ),
        );
    }

    /// At exit: an active worker is stopped (the arm told to stop) and joined.
    pub async fn stop_at_exit(&self) {
        let phase = lock(&self.phase).take();
        if let Some(Phase::Active(worker)) = phase {
            self.stop(worker).await;
        }
    }
}
