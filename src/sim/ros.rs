//! The simulator as a ROS 2 participant: it publishes its camera on `/camera/image_raw` and
//! the task on `/vla/instruction`, and steps the scene on the node's `/vla/action`, so the
//! node runs closed loop over DDS. Each frame's action is matched by the frame's stamp,
//! which the node copies into the action and its `/vla/cache_diagnostics`.

use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context as _, Result};
use image::RgbImage;
use ros2_client::qos::Durability;
use ros2_client::{
    Client, Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher,
    QosProfile, ServiceMapping, ServiceTypeName, Subscription,
};

use crate::msgs::{
    Action, CacheDiagnostics, Header, Image, StringMsg, Time, TriggerRequest, TriggerResponse,
};
use crate::ros::{
    domain_id, publisher_qos, ACTION_TOPIC, CACHE_DIAGNOSTICS_TOPIC, IMAGE_TOPIC, INSTRUCTION_TOPIC,
};

/// A frame the node did not answer (dropped as best-effort, or seen before the instruction)
/// is sent again, with a fresh stamp, after this long.
const RESEND_AFTER: Duration = Duration::from_millis(1500);
const POLL: Duration = Duration::from_millis(1);

pub struct RosPolicy {
    node: Node,
    image: Publisher<Image>,
    instruction: Publisher<StringMsg>,
    actions: Subscription<Action>,
    diagnostics: Subscription<CacheDiagnostics>,
    reset: Client<TriggerRequest, TriggerResponse>,
    /// How long a frame may wait for its action before the loop gives up.
    timeout: Duration,
}

impl RosPolicy {
    /// Joins the ROS domain (`ROS_DOMAIN_ID`) and waits for the node (`node`: its fully
    /// qualified name) to match the camera publisher and offer its reset service.
    pub fn connect(node: &str, timeout: Duration) -> Result<Self> {
        let domain = domain_id()?;
        let context = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| anyhow!("cannot create the DDS participant on domain {domain}: {e:?}"))?;
        let name = NodeName::new("/", "gvla_sim").map_err(|e| anyhow!("node name: {e:?}"))?;
        let mut me = context
            .new_node(name, NodeOptions::new().enable_rosout(true))
            .map_err(|e| anyhow!("cannot create the sim node: {e:?}"))?;
        let topic = |me: &Node, name: &str, pkg: &str, ty: &str, qos: &QosProfile| {
            let ros = Name::parse(name).map_err(|e| anyhow!("bad name {name:?}: {e:?}"))?;
            me.create_topic(&ros, MessageTypeName::new(pkg, ty), qos)
                .map_err(|e| anyhow!("cannot create topic {name}: {e:?}"))
        };
        let create = |what: &'static str| {
            move |e: ros2_client::ros2::CreateError| anyhow!("cannot create {what}: {e:?}")
        };
        let volatile = publisher_qos();
        let t = topic(&me, IMAGE_TOPIC, "sensor_msgs", "Image", &volatile)?;
        let image = me.create_publisher(&t, None).map_err(create("camera"))?;
        // Latched, as a task for late joiners should be.
        let latched = publisher_qos().durability(Durability::TransientLocal);
        let t = topic(&me, INSTRUCTION_TOPIC, "std_msgs", "String", &latched)?;
        let instruction = me
            .create_publisher(&t, Some(latched.clone()))
            .map_err(create("instruction"))?;
        let t = topic(&me, ACTION_TOPIC, "gated_vla_msgs", "Action", &volatile)?;
        let actions = me
            .create_subscription(&t, None)
            .map_err(create("actions"))?;
        let t = topic(
            &me,
            CACHE_DIAGNOSTICS_TOPIC,
            "gated_vla_msgs",
            "CacheDiagnostics",
            &volatile,
        )?;
        let diagnostics = me
            .create_subscription(&t, None)
            .map_err(create("diagnostics"))?;
        let service = format!("{}/reset", node.trim_end_matches('/'));
        let service_name =
            Name::parse(&service).map_err(|e| anyhow!("bad node name {node:?}: {e:?}"))?;
        let reset = me
            .create_client(
                ServiceMapping::Enhanced,
                &service_name,
                &ServiceTypeName::new("std_srvs", "Trigger"),
                volatile.clone(),
                volatile,
            )
            .map_err(create("the reset client"))?;
        let spinner = me.spinner().map_err(create("the spinner"))?;
        std::thread::Builder::new()
            .name("ros-spinner".into())
            .spawn(move || smol::block_on(spinner.spin()))
            .context("cannot start the spinner thread")?;
        let policy = Self {
            node: me,
            image,
            instruction,
            actions,
            diagnostics,
            reset,
            timeout,
        };
        policy.wait_for_node(&service)?;
        Ok(policy)
    }

    fn wait_for_node(&self, service: &str) -> Result<()> {
        let start = Instant::now();
        // By topic, from DDS discovery: the per-endpoint counts log an ERROR until they match.
        while self.node.subscription_count(IMAGE_TOPIC) == 0
            || self.node.publisher_count(ACTION_TOPIC) == 0
        {
            if start.elapsed() > self.timeout {
                bail!(
                    "no node subscribes to /camera/image_raw and publishes /vla/action within {:.0} s (is gated_vla_node running on this ROS domain?)",
                    self.timeout.as_secs_f64()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let ready = smol::block_on(async {
            futures::select! {
                _ = futures::FutureExt::fuse(self.reset.wait_for_service(&self.node)) => true,
                _ = futures::FutureExt::fuse(smol::Timer::after(self.timeout)) => false,
            }
        });
        if !ready {
            bail!("the node's {service} service did not appear");
        }
        tracing::info!(%service, "node matched");
        Ok(())
    }

    /// Starts a new episode on the node (its reset service) with this instruction.
    pub fn start_episode(&mut self, instruction: &str) -> Result<()> {
        smol::block_on(async {
            let call = self.reset.async_call_service(TriggerRequest::default());
            futures::select! {
                r = futures::FutureExt::fuse(call) => r.map(|_| ()).map_err(|e| anyhow!("reset call failed: {e:?}")),
                _ = futures::FutureExt::fuse(smol::Timer::after(self.timeout)) => Err(anyhow!("the reset service did not answer")),
            }
        })?;
        self.instruction
            .publish(StringMsg {
                data: instruction.to_string(),
            })
            .map_err(|e| anyhow!("cannot publish the instruction: {e:?}"))?;
        Ok(())
    }

    /// Publishes the frame and waits for the node's action and diagnostics of it.
    pub fn step(&mut self, frame: &RgbImage) -> Result<(Action, CacheDiagnostics)> {
        let start = Instant::now();
        loop {
            let stamp = self.publish(frame)?;
            let sent = Instant::now();
            let (mut action, mut diagnostics) = (None, None);
            while sent.elapsed() < RESEND_AFTER {
                while let Some((a, _)) = self.actions.take().map_err(|e| anyhow!("{e:?}"))? {
                    if a.header.stamp == stamp {
                        action = Some(a);
                    }
                }
                while let Some((d, _)) = self.diagnostics.take().map_err(|e| anyhow!("{e:?}"))? {
                    if d.header.stamp == stamp {
                        diagnostics = Some(d);
                    }
                }
                if let (Some(a), Some(d)) = (&action, &diagnostics) {
                    return Ok((a.clone(), d.clone()));
                }
                std::thread::sleep(POLL);
            }
            if start.elapsed() > self.timeout {
                bail!(
                    "the node answered no frame within {:.0} s",
                    self.timeout.as_secs_f64()
                );
            }
            tracing::debug!("no action yet: sending the frame again");
        }
    }

    fn publish(&self, frame: &RgbImage) -> Result<Time> {
        let stamp = Time::now();
        let msg = Image {
            header: Header {
                stamp,
                frame_id: "sim_camera".into(),
            },
            height: frame.height(),
            width: frame.width(),
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 3 * frame.width(),
            data: frame.as_raw().clone(),
        };
        self.image
            .publish(msg)
            .map_err(|e| anyhow!("cannot publish the frame: {e:?}"))?;
        Ok(stamp)
    }
}
