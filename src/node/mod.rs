//! `gated_vla_node`: the policy as a ROS 2 node on ros2-client / RustDDS.
//!
//! ROS wiring only. DDS callbacks put the latest frame in a one-slot inbox and return; a
//! worker thread decodes it, runs the [`Engine`](crate::policy::Engine) and publishes
//! `/vla/action` and `/vla/cache_diagnostics`; a 1 Hz task publishes `/diagnostics`.

pub mod args;
pub mod decode;
pub mod logging;
pub mod param_services;
pub mod params;
pub mod worker;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use futures::{pin_mut, FutureExt, StreamExt};
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, ContextOptions, Message, MessageTypeName, Name, Node, NodeName, NodeOptions,
    ParameterValue, QosProfile, ServiceMapping, ServiceTypeName, Subscription,
};

use crate::demo;
use crate::model::{Checkpoint, LoadOptions, OpenVla};
use crate::msgs;
use crate::policy::{Engine, EngineConfig};
use args::{read_params_file, Names, ParamSource, RosArgs};
use params::{Reliability, Settings, When};
use worker::{Fault, Frame, Outputs, Shared, Worker};

pub const DEFAULT_NODE_NAME: &str = "gated_vla_node";
const IMAGE_TOPIC: &str = "/camera/image_raw";
const COMPRESSED_TOPIC: &str = "/camera/image_raw/compressed";
const WRIST_TOPIC: &str = "/camera/wrist/image_raw";
const WRIST_COMPRESSED_TOPIC: &str = "/camera/wrist/image_raw/compressed";
const PROPRIO_TOPIC: &str = "/vla/proprio";
const INSTRUCTION_TOPIC: &str = "/vla/instruction";
const ACTION_TOPIC: &str = "/vla/action";
const CHUNK_TOPIC: &str = "/vla/action_chunk";
const CACHE_DIAGNOSTICS_TOPIC: &str = "/vla/cache_diagnostics";
const DIAGNOSTICS_TOPIC: &str = "/diagnostics";

/// Every topic the node reads and writes: (name, type, role), for `--help`.
pub const TOPICS: [(&str, &str, &str); 11] = [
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
];

impl Message for msgs::TriggerRequest {}
impl Message for msgs::TriggerResponse {}

/// The parameter values the node starts with, and the names the user set.
pub struct StartupParameters {
    pub settings: Settings,
    pub values: BTreeMap<String, ParameterValue>,
    pub explicit: std::collections::BTreeSet<String>,
}

/// The parameter values the node starts with: defaults, then parameters files, then `-p`.
pub fn startup_parameters(ros: &RosArgs, fqn: &str) -> Result<StartupParameters> {
    let mut settings = Settings::default();
    let mut values: BTreeMap<String, ParameterValue> = params::SPECS
        .iter()
        .map(|s| (s.name.to_string(), (s.default)()))
        .collect();
    // As in rcl: parameters files in order, then `-p` in order, so `-p` wins.
    let mut assignments = Vec::new();
    for source in &ros.params {
        if let ParamSource::File(path) = source {
            assignments.extend(read_params_file(path, fqn)?);
        }
    }
    for source in &ros.params {
        if let ParamSource::Single(a) = source {
            assignments.push(a.clone());
        }
    }
    let mut explicit = std::collections::BTreeSet::new();
    for a in assignments {
        let Some(declared) = values.get(&a.name) else {
            tracing::warn!(origin = %a.origin, "ignoring unknown parameter {:?}", a.name);
            continue;
        };
        let value = params::coerce(declared, a.value);
        settings
            .apply(&a.name, &value)
            .map_err(|reason| anyhow::anyhow!("{}: {reason}", a.origin))?;
        explicit.insert(a.name.clone());
        values.insert(a.name, value);
    }
    Ok(StartupParameters {
        settings,
        values,
        explicit,
    })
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

fn load_engine(settings: &Settings) -> Result<Engine> {
    if settings.num_threads > 0 {
        crate::threads::set_num_threads(settings.num_threads)?;
    }
    let dir = match &settings.checkpoint {
        Some(dir) => dir.clone(),
        None => demo::checkpoint_dir()?,
    };
    let ckpt = Checkpoint::open(&dir)?;
    let load = LoadOptions {
        dtype: settings.dtype,
        quantize: settings.quantize,
    };
    let vla = OpenVla::load(&ckpt, &load, &candle_core::Device::Cpu)
        .with_context(|| format!("cannot load the model from {}", dir.display()))?;
    tracing::info!(
        checkpoint = %dir.display(),
        dtype = ?settings.dtype,
        quantization = vla.quantization.map_or("none", |q| q.as_str()),
        "model loaded"
    );
    Engine::new(
        vla,
        &ckpt,
        EngineConfig {
            cache: settings.cache.clone(),
            center_crop: settings.center_crop,
            unnorm_key: settings.unnorm_key.clone(),
        },
    )
}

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

fn ros_name(names: &Names, name: &str) -> Result<Name> {
    let resolved = names.resolve(name);
    Name::parse(&resolved)
        .map_err(|e| anyhow::anyhow!("bad name {resolved:?} (from {name:?}): {e:?}"))
}

/// Declares every parameter with its start-up value; the validator refuses bad values and
/// changes to start-up-only parameters, the set action hands good ones to the worker. The
/// parameter services are ours ([`param_services`]), for descriptions and ranges.
fn node_options(
    values: &BTreeMap<String, ParameterValue>,
    shared: &Arc<Shared>,
    started: &Arc<AtomicBool>,
) -> NodeOptions {
    let mut options = NodeOptions::new()
        .enable_rosout(true)
        .start_parameter_services(false);
    for (name, value) in values {
        options = options.declare_parameter(name, value.clone());
    }
    let (check, is_started) = (Arc::clone(shared), Arc::clone(started));
    let (apply, log) = (Arc::clone(shared), Arc::clone(started));
    options
        .parameter_validator(Box::new(move |name, value| {
            let Some(spec) = params::spec(name) else {
                return Ok(()); // use_sim_time and the like: the store's own rules apply.
            };
            if spec.when == When::Startup && is_started.load(Ordering::SeqCst) {
                return Err(format!(
                    "{name} is read at start-up only; restart the node to change it"
                ));
            }
            check.check_setting(name, value)
        }))
        .parameter_set_action(Box::new(move |name, value| {
            if params::spec(name).is_none() {
                return Ok(());
            }
            apply.apply_setting(name, value)?;
            if log.load(Ordering::SeqCst) {
                tracing::info!("parameter {name} = {value:?}");
            }
            Ok(())
        }))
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

/// The compressed stream of an image topic: image_transport's `<raw>/compressed`, unless
/// a rule remaps it on its own.
fn compressed_topic(names: &Names, raw: &str, compressed: &str) -> String {
    if names.is_remapped(compressed) {
        compressed.to_string()
    } else {
        format!("{}/compressed", names.resolve(raw))
    }
}

/// Model-dependent defaults: an OpenVLA-OFT checkpoint takes the gated paper's OFT cache
/// settings, and a model whose patch grid is not 16 x 16 the patch counts scaled to it, for
/// every cache parameter the user did not set.
fn apply_model_defaults(
    engine: &Engine,
    explicit: &std::collections::BTreeSet<String>,
    settings: &mut Settings,
    values: &mut BTreeMap<String, ParameterValue>,
) -> Result<()> {
    let model = engine.model();
    let defaults = crate::policy::CacheConfig::for_model(model.oft.is_some(), model.num_patches());
    let values_of = [
        (
            "margin_threshold",
            ParameterValue::Double(f64::from(defaults.margin_threshold)),
        ),
        (
            "max_reused_patches",
            ParameterValue::Integer(defaults.max_reused_patches as i64),
        ),
        (
            "task_relevant_patches",
            ParameterValue::Integer(defaults.task_relevant_patches as i64),
        ),
    ];
    for (name, value) in values_of {
        if !explicit.contains(name) {
            settings
                .apply(name, &value)
                .map_err(|e| anyhow::anyhow!("model default of {name}: {e}"))?;
            values.insert(name.to_string(), value);
        }
    }
    Ok(())
}

/// Runs the node until Ctrl-C (SIGINT) or SIGTERM.
pub fn run(ros: RosArgs) -> Result<()> {
    let names = Names::new(DEFAULT_NODE_NAME, &ros);
    let fqn = names.fully_qualified_node();
    let StartupParameters {
        mut settings,
        mut values,
        explicit,
    } = startup_parameters(&ros, &fqn)?;
    let domain = domain_id()?;
    let mut engine = load_engine(&settings)?;
    apply_model_defaults(&engine, &explicit, &mut settings, &mut values)?;
    // The engine was built before the model's defaults were known.
    engine.set_cache_config(settings.cache.clone())?;
    settings.depth = Some(engine.model().config.text_config.num_hidden_layers);
    let shared = Arc::new(Shared::new(settings.clone()));
    let started = Arc::new(AtomicBool::new(false));

    let context = Context::with_options(ContextOptions::new().domain_id(domain)).map_err(|e| {
        anyhow::anyhow!("cannot create the DDS participant on domain {domain}: {e:?}")
    })?;
    let node_name = NodeName::new(&names.namespace, &names.node)
        .map_err(|e| anyhow::anyhow!("bad node name {fqn:?}: {e:?}"))?;
    let mut node = context
        .new_node(node_name, node_options(&values, &shared, &started))
        .map_err(|e| anyhow::anyhow!("cannot create node {fqn}: {e:?}"))?;
    logging::attach_rosout(node.logging_handle());

    let image_qos = subscription_qos(settings.image_reliability, settings.image_depth, false);
    let instruction_qos = subscription_qos(
        settings.instruction_reliability,
        10,
        settings.instruction_transient_local,
    );
    let topic = |node: &Node,
                 name: &str,
                 pkg: &str,
                 ty: &str,
                 qos: &QosProfile|
     -> Result<ros2_client::dds::rustdds::Topic> {
        let ros = ros_name(&names, name)?;
        node.create_topic(&ros, MessageTypeName::new(pkg, ty), qos)
            .map_err(|e| anyhow::anyhow!("cannot create topic {ros}: {e:?}"))
    };
    let create = |what: &str| {
        let what = what.to_string();
        move |e: ros2_client::ros2::CreateError| anyhow::anyhow!("cannot create {what}: {e:?}")
    };
    let t = topic(&node, IMAGE_TOPIC, "sensor_msgs", "Image", &image_qos)?;
    let image_sub = node
        .create_subscription::<msgs::Image>(&t, Some(image_qos.clone()))
        .map_err(create("image subscription"))?;
    let compressed = compressed_topic(&names, IMAGE_TOPIC, COMPRESSED_TOPIC);
    let t = topic(
        &node,
        &compressed,
        "sensor_msgs",
        "CompressedImage",
        &image_qos,
    )?;
    let compressed_sub = node
        .create_subscription::<msgs::CompressedImage>(&t, Some(image_qos.clone()))
        .map_err(create("compressed image subscription"))?;
    // OpenVLA-OFT's wrist camera and proprio. JointState rather than Float64MultiArray:
    // its header stamp lets the node check they belong with the camera frame.
    let t = topic(&node, WRIST_TOPIC, "sensor_msgs", "Image", &image_qos)?;
    let wrist_sub = node
        .create_subscription::<msgs::Image>(&t, Some(image_qos.clone()))
        .map_err(create("wrist image subscription"))?;
    let wrist_compressed = compressed_topic(&names, WRIST_TOPIC, WRIST_COMPRESSED_TOPIC);
    let t = topic(
        &node,
        &wrist_compressed,
        "sensor_msgs",
        "CompressedImage",
        &image_qos,
    )?;
    let wrist_compressed_sub = node
        .create_subscription::<msgs::CompressedImage>(&t, Some(image_qos.clone()))
        .map_err(create("compressed wrist image subscription"))?;
    let proprio_qos = subscription_qos(settings.image_reliability, 1, false);
    let t = topic(
        &node,
        PROPRIO_TOPIC,
        "sensor_msgs",
        "JointState",
        &proprio_qos,
    )?;
    let proprio_sub = node
        .create_subscription::<msgs::JointState>(&t, Some(proprio_qos.clone()))
        .map_err(create("proprio subscription"))?;
    let t = topic(
        &node,
        INSTRUCTION_TOPIC,
        "std_msgs",
        "String",
        &instruction_qos,
    )?;
    let instruction_sub = node
        .create_subscription::<msgs::StringMsg>(&t, Some(instruction_qos.clone()))
        .map_err(create("instruction subscription"))?;
    let out_qos = publisher_qos();
    let t = topic(&node, ACTION_TOPIC, "gated_vla_msgs", "Action", &out_qos)?;
    let action_pub = node
        .create_publisher::<msgs::Action>(&t, None)
        .map_err(create("action publisher"))?;
    let t = topic(
        &node,
        CHUNK_TOPIC,
        "gated_vla_msgs",
        "ActionChunk",
        &out_qos,
    )?;
    let chunk_pub = node
        .create_publisher::<msgs::ActionChunk>(&t, None)
        .map_err(create("action chunk publisher"))?;
    let t = topic(
        &node,
        CACHE_DIAGNOSTICS_TOPIC,
        "gated_vla_msgs",
        "CacheDiagnostics",
        &out_qos,
    )?;
    let cache_pub = node
        .create_publisher::<msgs::CacheDiagnostics>(&t, None)
        .map_err(create("diagnostics publisher"))?;
    let t = topic(
        &node,
        DIAGNOSTICS_TOPIC,
        "diagnostic_msgs",
        "DiagnosticArray",
        &out_qos,
    )?;
    let diag_pub = node
        .create_publisher::<msgs::DiagnosticArray>(&t, None)
        .map_err(create("/diagnostics publisher"))?;
    let service_qos = publisher_qos();
    let reset_server = node
        .create_server::<msgs::TriggerRequest, msgs::TriggerResponse>(
            ServiceMapping::Enhanced,
            &ros_name(&names, "~/reset")?,
            &ServiceTypeName::new("std_srvs", "Trigger"),
            service_qos.clone(),
            service_qos,
        )
        .map_err(create("the reset service"))?;
    let parameter_services = param_services::ParameterServices::new(&mut node, &fqn)?;
    let spinner = node.spinner().map_err(create("the spinner"))?;
    started.store(true, Ordering::SeqCst);

    let (stop_tx, stop_rx) = smol::channel::bounded::<()>(1);
    ctrlc::set_handler(move || {
        let _ = stop_tx.try_send(());
    })
    .context("cannot install the Ctrl-C handler")?;

    let engine_oft = engine.model().oft.is_some();
    let worker = Worker::new(
        engine,
        Arc::clone(&shared),
        Outputs {
            action: action_pub,
            chunk: chunk_pub,
            diagnostics: cache_pub,
        },
    );
    let worker = std::thread::Builder::new()
        .name("inference".into())
        .spawn(move || worker.run())
        .context("cannot start the inference thread")?;
    tracing::info!(
        node = %fqn,
        domain,
        image = %names.resolve(IMAGE_TOPIC),
        oft = engine_oft,
        instruction = %names.resolve(INSTRUCTION_TOPIC),
        "ready"
    );

    let instructions = async {
        let stream = instruction_sub.async_stream();
        pin_mut!(stream);
        while let Some(item) = stream.next().await {
            match item {
                Ok((msg, _)) => shared.offer_instruction(msg.data),
                Err(e) => shared.fault(
                    Fault::Undecodable,
                    format!("undecodable instruction: {e:?}"),
                ),
            }
        }
    };
    let resets = async {
        let stream = reset_server.receive_request_stream();
        pin_mut!(stream);
        while let Some(item) = stream.next().await {
            match item {
                Ok((id, _)) => {
                    shared.request_reset();
                    let response = msgs::TriggerResponse {
                        success: true,
                        message: "the next frame starts a new episode".into(),
                    };
                    if let Err(e) = reset_server.async_send_response(id, response).await {
                        tracing::warn!("cannot answer ~/reset: {e:?}");
                    }
                }
                Err(e) => tracing::warn!("bad ~/reset request: {e:?}"),
            }
        }
    };
    // Counted by topic from DDS discovery: ros2-client's per-subscription count logs an ERROR
    // for a subscription that has never matched (node.rs:936-947), e.g. the compressed topic
    // when only raw images are published.
    let image_topics = [names.resolve(IMAGE_TOPIC), names.resolve(&compressed)];
    let diagnostics = async {
        let mut had_publishers = false;
        loop {
            smol::Timer::after(Duration::from_secs(1)).await;
            if let Err(e) = diag_pub.publish(shared.diagnostic_array(&fqn)) {
                tracing::warn!("cannot publish /diagnostics: {e:?}");
            }
            let publishers: usize = image_topics.iter().map(|t| node.publisher_count(t)).sum();
            if had_publishers && publishers == 0 {
                shared.fault(Fault::PublisherLost, "every image publisher is gone".into());
            } else if !had_publishers && publishers > 0 {
                tracing::info!(publishers, "image publisher(s) matched");
            }
            had_publishers = publishers > 0;
        }
    };
    let all = async {
        futures::join!(
            forward(&image_sub, &shared, "image", |s, m| s
                .offer_frame(Frame::Raw(m))),
            forward(&compressed_sub, &shared, "image", |s, m| s
                .offer_frame(Frame::Compressed(m))),
            forward(&wrist_sub, &shared, "wrist image", |s, m| s
                .offer_wrist(Frame::Raw(m))),
            forward(&wrist_compressed_sub, &shared, "wrist image", |s, m| s
                .offer_wrist(Frame::Compressed(m))),
            forward(&proprio_sub, &shared, "proprio", Shared::offer_proprio),
            instructions,
            resets,
            diagnostics,
            parameter_services.run(&node, &shared),
        )
    };
    // The node signals its spinner to stop when dropped, over a channel the spinner owns
    // (ros2-client node.rs:641-648, 1467-1474): the spinner must outlive the node.
    let mut spin = Box::pin(spinner.spin().fuse());
    let result = smol::block_on(async {
        futures::select! {
            r = spin => r.map_err(|e| anyhow::anyhow!("the spinner stopped: {e:?}")),
            _ = all.fuse() => Ok(()),
            _ = stop_rx.recv().fuse() => {
                tracing::info!("shutting down");
                Ok(())
            }
        }
    });
    shared.shutdown();
    if worker.join().is_err() {
        tracing::error!("the inference thread panicked");
    }
    drop(node);
    drop(spin);
    result
}
