//! `gvla-zenoh-bridge`: one host's DDS graph carried over a Zenoh session to another host's,
//! for robots on networks that drop multicast. The ROS 2 side is zenoh-plugin-ros2dds
//! (Cyclone DDS, the same domain as the node); this main only loads its config, starts the
//! Zenoh runtime with the plugin linked in, and stops on SIGINT / SIGTERM.

use std::path::PathBuf;

use anyhow::{anyhow, Context, Result};
use clap::Parser;
use zenoh::config::Config;
use zenoh::internal::plugins::PluginsManager;
use zenoh::internal::runtime::RuntimeBuilder;
use zenoh_plugin_trait::Plugin;

#[derive(Parser)]
#[command(about = "Carries the ROS 2 (DDS) graph of this host to another over Zenoh")]
struct Args {
    /// The bridge's JSON5 config (params/zenoh/*.json5): mode, listen / connect, the
    /// `plugins.ros2dds` section (namespace, domain, allow lists).
    #[arg(long, short)]
    config: PathBuf,
    /// Overrides the config's `connect.endpoints` (e.g. tcp/10.0.0.1:7447).
    #[arg(long)]
    connect: Vec<String>,
    /// Overrides the config's `listen.endpoints` (e.g. tcp/0.0.0.0:7447).
    #[arg(long)]
    listen: Vec<String>,
    /// The ROS namespace this host's names get on the other side (a robot's `/robot1`).
    #[arg(long)]
    namespace: Option<String>,
    /// The ROS domain of this host's DDS side (default: the config's, else ROS_DOMAIN_ID, else 0).
    #[arg(long, env = "ROS_DOMAIN_ID")]
    domain: Option<u32>,
}

fn config(args: &Args) -> Result<Config> {
    let mut config = Config::from_file(&args.config)
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("reading {}", args.config.display()))?;
    let mut set = |key: &str, json5: String| {
        config
            .insert_json5(key, &json5)
            .map_err(|e| anyhow!("{key}: {e}"))
    };
    if !args.connect.is_empty() {
        set("connect/endpoints", json_list(&args.connect))?;
    }
    if !args.listen.is_empty() {
        set("listen/endpoints", json_list(&args.listen))?;
    }
    if let Some(namespace) = &args.namespace {
        set("plugins/ros2dds/namespace", format!("{namespace:?}"))?;
    }
    if let Some(domain) = args.domain {
        set("plugins/ros2dds/domain", domain.to_string())?;
    }
    // The plugin caches TRANSIENT_LOCAL publications (the instruction) by timestamp.
    set("timestamping/enabled", "true".into())?;
    set("plugins_loading/enabled", "true".into())?;
    Ok(config)
}

const SPDP_EVERY_SECOND: &str =
    "<CycloneDDS><Domain><Discovery><SPDPInterval>1s</SPDPInterval></Discovery></Domain></CycloneDDS>";

/// How long a connecting bridge waits for its peer before it says it has not reached it.
const UNREACHED_AFTER: std::time::Duration = std::time::Duration::from_secs(2);

fn config_json(config: &Config, key: &str) -> String {
    config.get_json(key).unwrap_or_else(|_| "[]".into())
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// `RUST_LOG` if set, else warnings and the lines that say where the bridge listens, whom it
/// reaches and what it routes; colours only on a terminal (and not under NO_COLOR).
fn init_logging() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        "warn,gvla_zenoh_bridge=info,zenoh::net::runtime::orchestrator=info".into()
    });
    let colour = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(colour)
        .with_writer(std::io::stderr)
        .init();
}

fn main() -> Result<()> {
    init_logging();
    // The plugin reads the distro for ros_discovery_info's layout; the node and rclpy are
    // Jazzy's. Set before any thread starts.
    if std::env::var_os("ROS_DISTRO").is_none() {
        std::env::set_var("ROS_DISTRO", "jazzy");
    }
    // Localhost discovery is unicast to the host's participant ports; Cyclone repeats it every
    // 30 s by default, so a node started after the bridge would wait that long to be seen.
    if std::env::var_os("CYCLONEDDS_URI").is_none() {
        std::env::set_var("CYCLONEDDS_URI", SPDP_EVERY_SECOND);
    }
    let args = Args::parse();
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?
        .block_on(run(args))
}

async fn run(args: Args) -> Result<()> {
    let config = config(&args)?;
    let peers = config_json(&config, "connect/endpoints");
    let mut plugins = PluginsManager::static_plugins_only();
    plugins.declare_static_plugin::<zenoh_plugin_ros2dds::ROS2Plugin, &str>("ros2dds", true);
    let mut runtime = RuntimeBuilder::new(config)
        .plugins_manager(plugins)
        .build()
        .await
        .map_err(|e| anyhow!("starting Zenoh: {e}"))?;
    // A connecting side's start waits for its peer (retrying quietly): say so once.
    let start = runtime.start();
    tokio::pin!(start);
    let started = tokio::select! {
        started = &mut start => started,
        _ = tokio::time::sleep(UNREACHED_AFTER) => {
            tracing::warn!("cannot reach the peer bridge at {peers} yet: retrying until it answers");
            start.await
        }
    };
    started.map_err(|e| anyhow!("starting Zenoh: {e}"))?;
    tracing::info!(
        "gvla-zenoh-bridge up (zenoh-plugin-ros2dds {}), peers {peers}",
        zenoh_plugin_ros2dds::ROS2Plugin::PLUGIN_VERSION
    );
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    // Exit without Runtime::close: zenoh 1.10's router panics closing a session with peers
    // ("Undefined face context"); the peer sees the link go and drops its routes all the same.
    tracing::info!("gvla-zenoh-bridge stopping");
    std::process::exit(0)
}
