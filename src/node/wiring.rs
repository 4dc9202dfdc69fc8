//! The node's DDS entities: its subscriptions (camera, wrist camera, proprio, instruction,
//! /clock), its publishers, and the tasks that hand every message to [`Shared`].

use anyhow::Result;
use futures::{pin_mut, StreamExt};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{MessageTypeName, Name, Node, Publisher, QosProfile, Subscription};

use super::args::Names;
use super::params::{Reliability, Settings};
use super::shared::{Fault, Frame, Shared};
use super::worker::Outputs;
use super::{
    ACTION_TOPIC, CACHE_DIAGNOSTICS_TOPIC, CHUNK_TOPIC, CLOCK_TOPIC, COMPRESSED_TOPIC, IMAGE_TOPIC,
    INSTRUCTION_TOPIC, PROPRIO_TOPIC, WRIST_COMPRESSED_TOPIC, WRIST_TOPIC,
};
use crate::msgs;

fn subscription_qos(reliability: Reliability, depth: usize, transient_local: bool) -> QosProfile {
    let qos = QosProfile::subscription_default().history(History::KeepLast { depth });
    let qos = match reliability {
        Reliability::BestEffort => qos.reliability_best_effort(),
        Reliability::Reliable => qos.reliability_reliable(WhenFull::DEFAULT),
    };
    qos.durability(if transient_local {
        Durability::TransientLocal
    } else {
        Durability::Volatile
    })
}

/// Reliable, keep-last 10: what the node publishes with, and the simulator's loop too.
pub fn publisher_qos() -> QosProfile {
    QosProfile::publisher_default()
        .reliability_reliable(WhenFull::DEFAULT)
        .history(History::KeepLast { depth: 10 })
}

pub fn ros_name(names: &Names, name: &str) -> Result<Name> {
    let resolved = names.resolve(name);
    Name::parse(&resolved)
        .map_err(|e| anyhow::anyhow!("bad name {resolved:?} (from {name:?}): {e:?}"))
}

/// The compressed stream of an image topic: image_transport's `<raw>/compressed`, unless
/// a rule remaps it on its own.
pub fn compressed_topic(names: &Names, raw: &str, compressed: &str) -> String {
    if names.is_remapped(compressed) {
        compressed.to_string()
    } else {
        format!("{}/compressed", names.resolve(raw))
    }
}

/// Creates topics, subscriptions and publishers of one node under its name rules.
pub struct Wiring<'a> {
    pub node: &'a mut Node,
    pub names: &'a Names,
}

impl Wiring<'_> {
    fn subscribe<M: 'static>(
        &mut self,
        name: &str,
        (pkg, ty): (&str, &str),
        qos: &QosProfile,
    ) -> Result<Subscription<M>> {
        let ros = ros_name(self.names, name)?;
        let topic = self
            .node
            .create_topic(&ros, MessageTypeName::new(pkg, ty), qos)
            .map_err(|e| anyhow::anyhow!("cannot create topic {ros}: {e:?}"))?;
        self.node
            .create_subscription::<M>(&topic, Some(qos.clone()))
            .map_err(|e| anyhow::anyhow!("cannot subscribe to {ros}: {e:?}"))
    }

    pub fn advertise<M: serde::Serialize>(
        &mut self,
        name: &str,
        (pkg, ty): (&str, &str),
    ) -> Result<Publisher<M>> {
        let ros = ros_name(self.names, name)?;
        let qos = publisher_qos();
        let topic = self
            .node
            .create_topic(&ros, MessageTypeName::new(pkg, ty), &qos)
            .map_err(|e| anyhow::anyhow!("cannot create topic {ros}: {e:?}"))?;
        self.node
            .create_publisher::<M>(&topic, None)
            .map_err(|e| anyhow::anyhow!("cannot publish on {ros}: {e:?}"))
    }
}

/// Every subscription of the node.
pub struct Inputs {
    image: Subscription<msgs::Image>,
    compressed: Subscription<msgs::CompressedImage>,
    wrist: Subscription<msgs::Image>,
    wrist_compressed: Subscription<msgs::CompressedImage>,
    proprio: Subscription<msgs::JointState>,
    instruction: Subscription<msgs::StringMsg>,
    clock: Subscription<msgs::Clock>,
    /// The resolved camera topics, raw and compressed, for the publisher count.
    pub image_topics: [String; 2],
}

const IMAGE: (&str, &str) = ("sensor_msgs", "Image");
const COMPRESSED: (&str, &str) = ("sensor_msgs", "CompressedImage");

impl Inputs {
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
                .offer_frame(Frame::Raw(m))),
            forward(&self.compressed, shared, "image", |s, m| s
                .offer_frame(Frame::Compressed(m))),
            forward(&self.wrist, shared, "wrist image", |s, m| s
                .offer_wrist(Frame::Raw(m))),
            forward(&self.wrist_compressed, shared, "wrist image", |s, m| s
                .offer_wrist(Frame::Compressed(m))),
            forward(&self.proprio, shared, "proprio", Shared::offer_proprio),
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

/// The worker's outputs as DDS publishers.
pub struct DdsOutputs {
    action: Publisher<msgs::Action>,
    chunk: Publisher<msgs::ActionChunk>,
    diagnostics: Publisher<msgs::CacheDiagnostics>,
}

const OURS: &str = "gated_vla_msgs";

impl DdsOutputs {
    pub fn advertise(w: &mut Wiring) -> Result<Self> {
        Ok(Self {
            action: w.advertise(ACTION_TOPIC, (OURS, "Action"))?,
            chunk: w.advertise(CHUNK_TOPIC, (OURS, "ActionChunk"))?,
            diagnostics: w.advertise(CACHE_DIAGNOSTICS_TOPIC, (OURS, "CacheDiagnostics"))?,
        })
    }
}

impl Outputs for DdsOutputs {
    fn action(&self, msg: msgs::Action) -> Result<(), String> {
        self.action.publish(msg).map_err(|e| format!("{e:?}"))
    }

    fn chunk(&self, msg: msgs::ActionChunk) -> Result<(), String> {
        self.chunk.publish(msg).map_err(|e| format!("{e:?}"))
    }

    fn diagnostics(&self, msg: msgs::CacheDiagnostics) -> Result<(), String> {
        self.diagnostics.publish(msg).map_err(|e| format!("{e:?}"))
    }
}
