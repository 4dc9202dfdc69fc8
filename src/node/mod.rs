//! `gated_vla_node`: the policy as a ROS 2 node on ros2-client / RustDDS.
//!
//! Two layers. Below, [`ros`]: general ROS 2 machinery that knows nothing of VLAs (the ROS
//! command line, /rosout logging, the lifecycle state machine, DDS entities and their QoS,
//! the parameter services). Above it, the serving, and no more than that: the control step
//! (freshness, companions, engine step, guard, step record) is the
//! [`runtime`](crate::runtime)'s `StepController`. DDS callbacks ([`wiring`]) put the latest
//! frame in a one-slot inbox ([`shared`]) and return; a worker thread ([`worker`]) takes it
//! through the step, the engine running on the [`planner`]'s thread, and publishes
//! `/vla/action`, `/vla/action_chunk` and `/vla/cache_diagnostics`; a 1 Hz task publishes
//! `/diagnostics`. [`params`] holds the parameters and the rules the parameter services
//! follow, [`managed`] what each lifecycle transition does, [`run_policy`] the RunPolicy
//! action.
//!
//! A camera frame's path: [`wiring`] (DDS callback) -> [`shared::Shared::offer_frame`] ->
//! [`worker`] (`StepController::admit`) -> [`planner`] (decoded with `runtime::image`, the
//! engine step by `step_batch`) -> [`worker`] (`Worker::send_planned`:
//! `StepController::judge`, the guard and the `StepRecord`) -> `StepRecord::action_msg` (a
//! `msgs::Action`) -> the publisher.
//!
//! With the `robots` parameter one process serves several robots: a node per robot namespace,
//! each with all of the above, on one DDS participant, the model loaded once and every
//! robot's engine on the [`planner`]'s one `Scheduler` thread, which batches their steps.

pub mod commander;
mod control_clock;
pub mod events;
pub mod managed;
pub mod outputs;
pub mod overlay;
pub mod params;
pub mod planner;
pub mod ros;
pub mod run_policy;
pub mod shared;
pub mod startup;
pub mod wiring;
pub mod worker;

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use futures::FutureExt;
use ros2_client::{Context, ContextOptions, Message, Node, NodeName, Publisher, Server};
use tracing::Instrument;

use crate::msgs;
use crate::ros::*;
use crate::runtime::ModelCache;
use managed::{Managed, Rewiring};
use planner::Scheduler;
use ros::args::{Names, RosArgs};
use ros::entities::{serve, Wiring};
use ros::lifecycle::Transition;
use ros::{logging, param_services};
use run_policy::RunPolicyServer;
use shared::{Fault, Shared};
use startup::{node_options, startup_parameters};
use wiring::{serve_gripper, serve_inputs, DdsOutputs, KeptEntities, Subscriptions, WiredSettings};

pub const DEFAULT_NODE_NAME: &str = "gated_vla_node";
/// Every topic the node reads and writes: (name, type, role), for `--help`.
pub const TOPICS: [(&str, &str, &str); 23] = [
    (IMAGE_TOPIC, "sensor_msgs/Image", "in: the camera"),
    (
        COMPRESSED_TOPIC,
        "sensor_msgs/CompressedImage",
        "in: the camera, JPEG/PNG",
    ),
    (
        WRIST_TOPIC,
        "sensor_msgs/Image",
        "in: OpenVLA-OFT's wrist camera",
    ),
    (
        WRIST_COMPRESSED_TOPIC,
        "sensor_msgs/CompressedImage",
        "in: the wrist camera, JPEG/PNG",
    ),
    (
        PROPRIO_TOPIC,
        "sensor_msgs/JointState",
        "in: OpenVLA-OFT's proprio (position)",
    ),
    (
        INSTRUCTION_TOPIC,
        "std_msgs/String",
        "in: the task instruction",
    ),
    (
        CLOCK_TOPIC,
        "rosgraph_msgs/Clock",
        "in: ROS time, with use_sim_time",
    ),
    (
        EE_POSE_TOPIC,
        "geometry_msgs/PoseStamped",
        "in: the end-effector pose (workspace box, pose target)",
    ),
    (
        TF_TOPIC,
        "tf2_msgs/TFMessage",
        "in: the pose instead, with base_frame and ee_frame",
    ),
    (
        TF_STATIC_TOPIC,
        "tf2_msgs/TFMessage",
        "in: the tree's static links (transient local)",
    ),
    (
        TWIST_TOPIC,
        "geometry_msgs/TwistStamped",
        "out, with twist_output: delta / period (MoveIt Servo)",
    ),
    (
        POSE_TOPIC,
        "geometry_msgs/PoseStamped",
        "out, with pose_output: the pose target",
    ),
    (
        GRIPPER_TOPIC,
        "std_msgs/Float64",
        "out, with gripper_output: the gripper value",
    ),
    (
        GRIPPER_ACTION,
        "control_msgs/action/GripperCommand",
        "action client, with gripper_action: goals on state changes",
    ),
    (
        ACTION_TOPIC,
        "gated_vla_msgs/Action",
        "out: the 7-DoF end-effector action",
    ),
    (
        CHUNK_TOPIC,
        "gated_vla_msgs/ActionChunk",
        "out: the whole planned chunk (OpenVLA: one action)",
    ),
    (
        CACHE_DIAGNOSTICS_TOPIC,
        "gated_vla_msgs/CacheDiagnostics",
        "out: margin, cache state, reuse, TFLOPs, latency",
    ),
    (
        DIAGNOSTICS_TOPIC,
        "diagnostic_msgs/DiagnosticArray",
        "out: health, every second",
    ),
    (
        "~/reset",
        "std_srvs/Trigger",
        "service: start a new episode",
    ),
    (
        "~/change_state",
        "lifecycle_msgs/ChangeState",
        "service: configure, activate, deactivate, cleanup, shutdown (and the four queries)",
    ),
    (
        "~/transition_event",
        "lifecycle_msgs/TransitionEvent",
        "out: every lifecycle step",
    ),
    (
        "~/run_policy",
        "gated_vla_msgs/action/RunPolicy",
        "action: run an instruction until success, max steps or time",
    ),
    (
        SUCCESS_TOPIC,
        "std_msgs/Bool",
        "in: true ends the running RunPolicy goal as succeeded",
    ),
];

impl Message for msgs::TriggerRequest {}
impl Message for msgs::TriggerResponse {}

type ResetServer = Server<msgs::TriggerRequest, msgs::TriggerResponse>;

/// Answers ~/reset: the next frame starts a new episode.
async fn serve_resets(server: &ResetServer, shared: &Shared) {
    serve(server, "~/reset", |_| async {
        shared.request_reset();
        msgs::TriggerResponse {
            success: true,
            message: "the next frame starts a new episode".into(),
        }
    })
    .await
}

/// Publishes /diagnostics every second, watches the camera's publishers and whether anyone
/// views `~/cache_overlay` (then the planner keeps each step's frames for it). Counted by
/// topic from DDS discovery: ros2-client's per-subscription count logs an ERROR for a
/// subscription that has never matched (node.rs:936-947), e.g. the compressed topic when
/// only raw images are published.
async fn watch(
    node: &RefCell<Node>,
    shared: &Shared,
    publisher: &Publisher<msgs::DiagnosticArray>,
    image_topics: &[String],
    overlay_topic: &str,
    fqn: &str,
) {
    let mut had_publishers = false;
    loop {
        smol::Timer::after(Duration::from_secs(1)).await;
        if let Err(e) = publisher.publish(shared.diagnostic_array(fqn)) {
            tracing::warn!("cannot publish /diagnostics: {e:?}");
        }
        let publishers: usize = image_topics
            .iter()
            .map(|t| node.borrow().publisher_count(t))
            .sum();
        if had_publishers && publishers == 0 {
            shared.fault(Fault::PublisherLost, "every image publisher is gone".into());
        } else if !had_publishers && publishers > 0 {
            tracing::info!(publishers, "image publisher(s) matched");
        }
        had_publishers = publishers > 0;
        let watched = node.borrow().subscription_count(overlay_topic) > 0;
        if shared.overlay_wanted.swap(watched, Ordering::Relaxed) != watched {
            tracing::info!(
                "{overlay_topic}: {}",
                if watched {
                    "a viewer subscribed, overlays on"
                } else {
                    "no viewer, overlays off"
                }
            );
        }
    }
}

/// What a configure needs to make the subscriptions and command outputs again, and the
/// channels their tasks listen on.
fn rewiring(
    names: &Names,
    events: events::StepEvents,
    settings: &params::Settings,
) -> (
    Rewiring,
    smol::channel::Receiver<wiring::Resubscribe>,
    smol::channel::Receiver<Option<wiring::GripperClient>>,
) {
    let (resubscribe, resubscriptions) = smol::channel::bounded(1);
    let (gripper, gripper_clients) = smol::channel::bounded(1);
    let rewiring = Rewiring {
        names: names.clone(),
        events,
        resubscribe,
        gripper,
        wired: Mutex::new(WiredSettings::of(settings)),
        kept: Arc::new(KeptEntities::default()),
    };
    (rewiring, resubscriptions, gripper_clients)
}

/// Unconfigured, it waits for `~/change_state`; with `autostart` it configures and
/// activates itself.
async fn start(managed: &Managed, node: &RefCell<Node>, fqn: &str, autostart: bool) -> Result<()> {
    if !autostart {
        tracing::info!(
            node = %fqn,
            "unconfigured: configure and activate it on {fqn}/change_state \
             (ros2 lifecycle set {fqn} configure), or start with --autostart"
        );
        return Ok(());
    }
    for t in [Transition::Configure, Transition::Activate] {
        if !managed.change(node, &t.msg()).await {
            bail!("{} failed (see above)", t.label());
        }
    }
    Ok(())
}

/// What the robots of one process share: the engine thread that batches their steps, and
/// the models they load (one per checkpoint, load options and device).
#[derive(Clone)]
pub struct Host {
    pub scheduler: Scheduler,
    pub models: ModelCache,
}

/// Runs the node until Ctrl-C (SIGINT) or SIGTERM: one robot on the global topics, or with
/// the `robots` parameter one node per robot, all on one DDS participant, one model and one
/// batching engine thread. Each starts unconfigured and waits for `~/change_state`; with
/// `autostart` each configures and activates itself, and a checkpoint that does not load
/// ends the process.
pub fn run(ros: RosArgs, autostart: bool) -> Result<()> {
    let base = Names::new(DEFAULT_NODE_NAME, &ros);
    let robots = startup_parameters(&ros, &base.fully_qualified_node())?
        .settings
        .robots;
    let names: Vec<Names> = if robots.is_empty() {
        vec![base]
    } else {
        robots.iter().map(|r| base.for_robot(r)).collect()
    };
    let domain = domain_id()?;
    let context = Context::with_options(ContextOptions::new().domain_id(domain)).map_err(|e| {
        anyhow::anyhow!("cannot create the DDS participant on domain {domain}: {e:?}")
    })?;
    let host = Host {
        scheduler: Scheduler::start()?,
        models: ModelCache::default(),
    };
    let (stop_tx, stop_rx) = smol::channel::bounded::<()>(1);
    ctrlc::set_handler(move || {
        // Closed, the channel wakes every robot's task.
        stop_tx.close();
    })
    .context("cannot install the Ctrl-C handler")?;
    let several = names.len() > 1;
    let robots = names.into_iter().enumerate().map(|(i, names)| {
        // Several robots' lines say whose they are.
        let span = if several {
            tracing::info_span!("robot", node = %names.fully_qualified_node())
        } else {
            tracing::Span::none()
        };
        let robot = Robot {
            context: &context,
            ros: &ros,
            names,
            host: host.clone(),
            domain,
            rosout: i == 0,
        };
        robot.serve(autostart, stop_rx.clone()).instrument(span)
    });
    smol::block_on(futures::future::try_join_all(robots)).map(|_| ())
}

/// One robot's node: its parameters, lifecycle, topics and services.
struct Robot<'a> {
    context: &'a Context,
    ros: &'a RosArgs,
    names: Names,
    host: Host,
    domain: u16,
    /// Whether this node carries the process's log to /rosout (one node does).
    rosout: bool,
}

impl Robot<'_> {
    async fn serve(self, autostart: bool, stop: smol::channel::Receiver<()>) -> Result<()> {
        let names = &self.names;
        let fqn = names.fully_qualified_node();
        let startup = startup_parameters(self.ros, &fqn)?;
        let settings = startup.settings.clone();
        let shared = Arc::new(Shared::new(settings.clone()));
        let started = Arc::new(AtomicBool::new(false));
        let node_name = NodeName::new(&names.namespace, &names.node)
            .map_err(|e| anyhow::anyhow!("bad node name {fqn:?}: {e:?}"))?;
        let mut node = self
            .context
            .new_node(node_name, node_options(&startup.values, &shared, &started))
            .map_err(|e| anyhow::anyhow!("cannot create node {fqn}: {e:?}"))?;
        if self.rosout {
            logging::attach_rosout(node.logging_handle());
        }

        let mut w = Wiring {
            node: &mut node,
            names,
        };
        let inputs = Subscriptions::subscribe(&mut w, &settings)?;
        let image_topics = inputs.image_topics.clone();
        let overlay_topic = names.resolve(CACHE_OVERLAY_TOPIC);
        let (run_policy, step_events) = RunPolicyServer::new(&mut w)?;
        shared.set_task_events(step_events.clone());
        let (outputs, gripper_client) =
            DdsOutputs::advertise(&mut w, &settings, step_events.clone())?;
        let diagnostics = w.advertise(DIAGNOSTICS_TOPIC, ("diagnostic_msgs", "DiagnosticArray"))?;
        let resets = w.service("~/reset", ("std_srvs", "Trigger"))?;
        let banner = format!(
            "node {fqn}, domain {}, image {}, instruction {}",
            self.domain,
            names.resolve(IMAGE_TOPIC),
            names.resolve(INSTRUCTION_TOPIC)
        );
        let (rewiring, resubscriptions, gripper_clients) = rewiring(names, step_events, &settings);
        let kept = Arc::clone(&rewiring.kept);
        let managed = Managed::new(
            &mut w,
            Arc::clone(&shared),
            (startup, self.host.clone()),
            (outputs, rewiring),
            banner,
        )?;
        let parameter_services = param_services::ParameterServices::new(&mut w, &fqn)?;
        let spinner = node
            .spinner()
            .map_err(|e| anyhow::anyhow!("cannot create the spinner: {e:?}"))?;
        started.store(true, Ordering::SeqCst);
        // Shared by the tasks below, each borrowing it for a call at a time: a configure
        // makes subscriptions and publishers again through `&mut Node` while the others run.
        let node = RefCell::new(node);

        // The node signals its spinner to stop when dropped, over a channel the spinner owns
        // (ros2-client node.rs:641-648, 1467-1474): the spinner must outlive the node.
        let mut spin = Box::pin(spinner.spin().fuse());
        let start = start(&managed, &node, &fqn, autostart);
        let all = async {
            futures::join!(
                serve_inputs(&node, names, &shared, (inputs, &kept), resubscriptions),
                serve_resets(&resets, &shared),
                watch(
                    &node,
                    &shared,
                    &diagnostics,
                    &image_topics,
                    &overlay_topic,
                    &fqn
                ),
                parameter_services.run(&node, &*shared),
                serve_gripper((gripper_client, &kept), gripper_clients),
                run_policy.run(&shared),
                managed.serve(&node),
            )
        };
        let result = futures::select! {
            r = spin => r.map_err(|e| anyhow::anyhow!("the spinner stopped: {e:?}")),
            r = async { start.await?; all.await; Ok(()) }.fuse() => r,
            _ = stop.recv().fuse() => {
                tracing::info!(node = %fqn, "shutting down");
                Ok(())
            }
        };
        managed.stop_at_exit().await;
        drop(node);
        drop(spin);
        result
    }
}
