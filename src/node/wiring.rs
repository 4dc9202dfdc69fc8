//! The node's DDS entities: its subscriptions (camera, wrist camera, proprio, instruction,
//! /clock), its publishers, and the tasks that hand every message to [`Shared`].

use std::cell::RefCell;
use std::sync::Mutex;
use std::time::Duration;

use anyhow::Result;

use futures::{pin_mut, FutureExt, StreamExt};
use ros2_client::action::ActionClient;
use ros2_client::{Message, Node, Publisher, Subscription};

use super::events::{StepEvent, StepEvents};
use super::outputs::Outputs;
use super::overlay::{CacheOverlay, OverlayPublisher};
use super::params::Settings;
use super::ros::args::Names;
use super::ros::entities::{subscription_qos, Reliability, Wiring};
use super::shared::{Fault, Shared};
use crate::msgs;
use crate::ros::{
    ACTION_TOPIC, CACHE_DIAGNOSTICS_TOPIC, CACHE_OVERLAY_TOPIC, CHUNK_TOPIC, CLOCK_TOPIC,
    COMPRESSED_TOPIC, EE_POSE_TOPIC, GRIPPER_ACTION, GRIPPER_TOPIC, IMAGE_TOPIC, INSTRUCTION_TOPIC,
    POSE_TOPIC, PROPRIO_TOPIC, TF_STATIC_TOPIC, TF_TOPIC, TWIST_TOPIC, WRIST_COMPRESSED_TOPIC,
    WRIST_TOPIC,
};
use crate::runtime::image::EncodedFrame;

/// The compressed stream of an image topic: image_transport's `<raw>/compressed`, unless
/// a rule remaps it on its own.
pub fn compressed_topic(names: &Names, raw: &str, compressed: &str) -> String {
    if names.is_remapped(compressed) {
        compressed.to_string()
    } else {
        format!("{}/compressed", names.resolve(raw))
    }
}

/// The parameters the DDS entities are made from: a configure that finds them changed makes
/// the entities again (the rest of the parameters are read where they are used).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WiredSettings {
    /// The image and instruction subscriptions' QoS.
    inputs: (Reliability, usize, Reliability, bool),
    /// Which command outputs exist: twist, pose, gripper value, gripper action.
    outputs: [bool; 4],
}

impl WiredSettings {
    pub fn of(settings: &Settings) -> Self {
        let c = &settings.commands;
        Self {
            inputs: (
                settings.image_reliability,
                settings.image_depth,
                settings.instruction_reliability,
                settings.instruction_transient_local,
            ),
            outputs: [
                c.twist_output,
                c.pose_output,
                c.gripper_output,
                c.gripper_action,
            ],
        }
    }

    pub fn inputs_differ(&self, other: &Self) -> bool {
        self.inputs != other.inputs
    }

    pub fn outputs_differ(&self, other: &Self) -> bool {
        self.outputs != other.outputs
    }
}

/// DDS entities made again by a configure, kept (unread, unwritten) until the node exits.
/// Dropped, they would linger in every peer's graph: RustDDS announces a dropped endpoint's
/// disposal, but rclpy's DDS keeps the endpoint matched (measured: a dropped reader stayed
/// in `get_subscriptions_info_by_topic` and a reliable rclpy publisher waited for its acks
/// until it timed out). Kept, a reader still acknowledges what it is sent; the participant's
/// end at exit removes them all.
#[derive(Default)]
pub struct KeptEntities(Mutex<Vec<Box<dyn std::any::Any + Send>>>);

impl KeptEntities {
    pub fn keep<T: Send + 'static>(&self, entities: T) {
        self.0
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .push(Box::new(entities));
    }
}

/// New subscriptions for the settings of a configure, and where to say they are made.
pub struct Resubscribe {
    pub settings: Settings,
    pub done: smol::channel::Sender<Result<(), String>>,
}

/// Hands the subscriptions' messages to `shared`; a configure that changed their QoS sends
/// [`Resubscribe`] and they are made again (a failure keeps the old ones and says why).
pub async fn serve_inputs(
    node: &RefCell<Node>,
    names: &Names,
    shared: &Shared,
    (mut inputs, kept): (Subscriptions, &KeptEntities),
    requests: smol::channel::Receiver<Resubscribe>,
) {
    loop {
        let request = {
            let forward = inputs.forward_all(shared).fuse();
            let request = requests.recv().fuse();
            pin_mut!(forward, request);
            futures::select! {
                () = forward => return,
                request = request => request,
            }
        };
        let Ok(Resubscribe { settings, done }) = request else {
            return;
        };
        let made = Subscriptions::subscribe(
            &mut Wiring {
                node: &mut node.borrow_mut(),
                names,
            },
            &settings,
        );
        let answer = match made {
            Ok(new) => {
                kept.keep(std::mem::replace(&mut inputs, new));
                Ok(())
            }
            Err(e) => Err(format!("{e:#}")),
        };
        let _ = done.try_send(answer);
    }
}

/// Runs the gripper action client, replaced by each configure that changed the command
/// outputs (`None`: no client).
pub async fn serve_gripper(
    (mut client, kept): (Option<GripperClient>, &KeptEntities),
    replacements: smol::channel::Receiver<Option<GripperClient>>,
) {
    loop {
        let replacement = {
            let run = async {
                match &client {
                    Some(c) => c.run().await,
                    None => futures::future::pending().await,
                }
            }
            .fuse();
            let replacement = replacements.recv().fuse();
            pin_mut!(run, replacement);
            futures::select! {
                // Its goal channel closed: idle until the next client.
                () = run => Ok(None),
                replacement = replacement => replacement,
            }
        };
        match replacement {
            Ok(new) => kept.keep(std::mem::replace(&mut client, new)),
            Err(_) => return,
        }
    }
}

/// Every subscription of the node.
pub struct Subscriptions {
    image: Subscription<msgs::Image>,
    compressed: Subscription<msgs::CompressedImage>,
    wrist: Subscription<msgs::Image>,
    wrist_compressed: Subscription<msgs::CompressedImage>,
    proprio: Subscription<msgs::JointState>,
    ee_pose: Subscription<msgs::PoseStamped>,
    tf: Subscription<msgs::TfMessage>,
    tf_static: Subscription<msgs::TfMessage>,
    instruction: Subscription<msgs::StringMsg>,
    clock: Subscription<msgs::Clock>,
    /// The resolved camera topics, raw and compressed, for the publisher count.
    pub image_topics: [String; 2],
}

const IMAGE: (&str, &str) = ("sensor_msgs", "Image");
const POSE_STAMPED: (&str, &str) = ("geometry_msgs", "PoseStamped");
const COMPRESSED: (&str, &str) = ("sensor_msgs", "CompressedImage");
const TF_MESSAGE: (&str, &str) = ("tf2_msgs", "TFMessage");

impl Subscriptions {
    pub fn subscribe(w: &mut Wiring, settings: &Settings) -> Result<Self> {
        let image_qos = subscription_qos(settings.image_reliability, settings.image_depth, false);
        let instruction_qos = subscription_qos(
            settings.instruction_reliability,
            10,
            settings.instruction_transient_local,
        );
        // rclcpp's ClockQoS: best effort, keep last 1 (it matches reliable publishers too).
        let clock_qos = subscription_qos(Reliability::BestEffort, 1, false);
        let compressed = compressed_topic(w.names, IMAGE_TOPIC, COMPRESSED_TOPIC);
        let wrist_compressed = compressed_topic(w.names, WRIST_TOPIC, WRIST_COMPRESSED_TOPIC);
        // OpenVLA-OFT's proprio as JointState rather than Float64MultiArray: its header
        // stamp lets the node check it belongs with the camera frame.
        let proprio_qos = subscription_qos(settings.image_reliability, 1, false);
        Ok(Self {
            image: w.subscribe(IMAGE_TOPIC, IMAGE, &image_qos)?,
            compressed: w.subscribe(&compressed, COMPRESSED, &image_qos)?,
            wrist: w.subscribe(WRIST_TOPIC, IMAGE, &image_qos)?,
            wrist_compressed: w.subscribe(&wrist_compressed, COMPRESSED, &image_qos)?,
            proprio: w.subscribe(PROPRIO_TOPIC, ("sensor_msgs", "JointState"), &proprio_qos)?,
            ee_pose: w.subscribe(EE_POSE_TOPIC, POSE_STAMPED, &proprio_qos)?,
            // tf2's listener QoS: reliable; /tf_static transient local, so a static
            // broadcaster that started first is heard.
            tf: w.subscribe(
                TF_TOPIC,
                TF_MESSAGE,
                &subscription_qos(Reliability::Reliable, 100, false),
            )?,
            tf_static: w.subscribe(
                TF_STATIC_TOPIC,
                TF_MESSAGE,
                &subscription_qos(Reliability::Reliable, 100, true),
            )?,
            instruction: w.subscribe(
                INSTRUCTION_TOPIC,
                ("std_msgs", "String"),
                &instruction_qos,
            )?,
            clock: w.subscribe(CLOCK_TOPIC, ("rosgraph_msgs", "Clock"), &clock_qos)?,
            image_topics: [w.names.resolve(IMAGE_TOPIC), w.names.resolve(&compressed)],
        })
    }

    /// Hands every message to `shared` until the subscriptions end.
    pub async fn forward_all(&self, shared: &Shared) {
        futures::join!(
            forward(&self.image, shared, "image", |s, m| s
                .offer_frame(EncodedFrame::Raw(m))),
            forward(&self.compressed, shared, "image", |s, m| s
                .offer_frame(EncodedFrame::Compressed(m))),
            forward(&self.wrist, shared, "wrist image", |s, m| s
                .offer_wrist(EncodedFrame::Raw(m))),
            forward(&self.wrist_compressed, shared, "wrist image", |s, m| s
                .offer_wrist(EncodedFrame::Compressed(m))),
            forward(&self.proprio, shared, "proprio", Shared::offer_proprio),
            forward(
                &self.ee_pose,
                shared,
                "end-effector pose",
                Shared::offer_ee_pose
            ),
            forward(&self.tf, shared, "transform", |s, m| s.offer_tf(m, false)),
            forward(&self.tf_static, shared, "static transform", |s, m| s
                .offer_tf(m, true)),
            forward(&self.instruction, shared, "instruction", |s, m| s
                .offer_instruction(m.data)),
            forward(&self.clock, shared, "clock", Shared::offer_clock),
        );
    }
}

/// Hands every message of a subscription to `offer`; undecodable ones are counted.
async fn forward<M: serde::de::DeserializeOwned + 'static>(
    sub: &Subscription<M>,
    shared: &Shared,
    what: &str,
    offer: impl Fn(&Shared, M),
) {
    let stream = sub.async_stream();
    pin_mut!(stream);
    while let Some(item) = stream.next().await {
        match item {
            Ok((msg, _info)) => offer(shared, msg),
            Err(e) => shared.fault(
                Fault::Undecodable,
                format!("undecodable {what} message: {e:?}"),
            ),
        }
    }
}

/// The worker's outputs as DDS publishers; the command outputs exist when configured.
pub struct DdsOutputs {
    action: Publisher<msgs::Action>,
    chunk: Publisher<msgs::ActionChunk>,
    diagnostics: Publisher<msgs::CacheDiagnostics>,
    twist: Option<Publisher<msgs::TwistStamped>>,
    pose: Option<Publisher<msgs::PoseStamped>>,
    gripper: Option<Publisher<msgs::Float64>>,
    /// To the task that sends GripperCommand goals ([`GripperClient::run`]).
    gripper_goals: Option<smol::channel::Sender<msgs::GripperCommandGoal>>,
    /// Every step and action, to the RunPolicy action server.
    events: StepEvents,
    overlay: OverlayPublisher,
}

const OURS: &str = "gated_vla_msgs";

impl DdsOutputs {
    /// The publishers, and the gripper action client when `gripper_action` is set.
    pub fn advertise(
        w: &mut Wiring,
        settings: &Settings,
        events: StepEvents,
    ) -> Result<(Self, Option<GripperClient>)> {
        let c = &settings.commands;
        let gripper_client = c
            .gripper_action
            .then(|| GripperClient::new(w))
            .transpose()?;
        let outputs = Self {
            action: w.advertise(ACTION_TOPIC, (OURS, "Action"))?,
            chunk: w.advertise(CHUNK_TOPIC, (OURS, "ActionChunk"))?,
            diagnostics: w.advertise(CACHE_DIAGNOSTICS_TOPIC, (OURS, "CacheDiagnostics"))?,
            twist: c
                .twist_output
                .then(|| w.advertise(TWIST_TOPIC, ("geometry_msgs", "TwistStamped")))
                .transpose()?,
            pose: c
                .pose_output
                .then(|| w.advertise(POSE_TOPIC, POSE_STAMPED))
                .transpose()?,
            gripper: c
                .gripper_output
                .then(|| w.advertise(GRIPPER_TOPIC, ("std_msgs", "Float64")))
                .transpose()?,
            gripper_goals: gripper_client.as_ref().map(|g| g.goals.0.clone()),
            events,
            overlay: OverlayPublisher::start(
                w.advertise(CACHE_OVERLAY_TOPIC, IMAGE)?,
                w.names.resolve(CACHE_OVERLAY_TOPIC),
            )?,
        };
        Ok((outputs, gripper_client))
    }
}

fn publish<M: serde::Serialize + std::fmt::Debug>(
    publisher: &Option<Publisher<M>>,
    msg: M,
) -> Result<(), String> {
    match publisher {
        Some(p) => p.publish(msg).map_err(|e| format!("{e:?}")),
        None => Ok(()),
    }
}

impl Outputs for DdsOutputs {
    fn action(&self, msg: msgs::Action) -> Result<(), String> {
        let _ = self.events.try_send(StepEvent::Action(msg.clone()));
        self.action.publish(msg).map_err(|e| format!("{e:?}"))
    }

    fn chunk(&self, msg: msgs::ActionChunk) -> Result<(), String> {
        self.chunk.publish(msg).map_err(|e| format!("{e:?}"))
    }

    fn diagnostics(&self, msg: msgs::CacheDiagnostics) -> Result<(), String> {
        let _ = self.events.try_send(StepEvent::Step(msg.clone()));
        self.diagnostics.publish(msg).map_err(|e| format!("{e:?}"))
    }

    fn twist(&self, msg: msgs::TwistStamped) -> Result<(), String> {
        publish(&self.twist, msg)
    }

    fn pose(&self, msg: msgs::PoseStamped) -> Result<(), String> {
        publish(&self.pose, msg)
    }

    fn gripper(&self, msg: msgs::Float64) -> Result<(), String> {
        publish(&self.gripper, msg)
    }

    fn gripper_goal(&self, goal: msgs::GripperCommandGoal) -> Result<(), String> {
        match &self.gripper_goals {
            Some(goals) => goals
                .try_send(goal)
                .map_err(|_| "the gripper action client is behind: goal dropped".to_string()),
            None => Ok(()),
        }
    }

    fn overlay(&self, overlay: CacheOverlay) -> Result<bool, String> {
        self.overlay.offer(overlay)
    }
}

impl Message for msgs::GripperCommandGoal {}
impl Message for msgs::GripperCommandResult {}

type GripperAction =
    ActionClient<msgs::GripperCommandGoal, msgs::GripperCommandResult, msgs::GripperCommandResult>;

/// control_msgs/action/GripperCommand's client: sends the worker's goals in order, each
/// once its server has answered the one before (a controller takes one goal at a time).
pub struct GripperClient {
    client: GripperAction,
    goals: (
        smol::channel::Sender<msgs::GripperCommandGoal>,
        smol::channel::Receiver<msgs::GripperCommandGoal>,
    ),
    name: String,
}

/// How long a goal waits for the server's answer before the next is sent.
const GOAL_ANSWER_TIMEOUT: Duration = Duration::from_secs(2);

impl GripperClient {
    fn new(w: &mut Wiring) -> Result<Self> {
        let name = w.name(GRIPPER_ACTION)?;
        let client = w.action_client(GRIPPER_ACTION, ("control_msgs", "GripperCommand"))?;
        Ok(Self {
            client,
            goals: smol::channel::bounded(4),
            name: name.to_string(),
        })
    }

    /// Sends every goal the worker queues until the node stops.
    pub async fn run(&self) {
        let mut said_unanswered = false;
        while let Ok(goal) = self.goals.1.recv().await {
            let send = self.client.async_send_goal(goal).fuse();
            let timeout = FutureExt::fuse(smol::Timer::after(GOAL_ANSWER_TIMEOUT));
            pin_mut!(send, timeout);
            futures::select! {
                answer = send => match answer {
                    Ok((_, response)) if response.accepted => said_unanswered = false,
                    Ok(_) => tracing::warn!(action = %self.name, "the gripper controller rejected a goal"),
                    Err(e) => tracing::warn!(action = %self.name, "cannot send a gripper goal: {e:?}"),
                },
                _ = timeout => if !said_unanswered {
                    said_unanswered = true;
                    tracing::warn!(
                        action = %self.name,
                        "no gripper action server answered within 2 s: is the gripper controller \
                         running, or does gripper_cmd need a remap?"
                    );
                },
            }
        }
    }
}
