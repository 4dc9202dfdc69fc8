//! `gated_vla_node`: the policy between a camera and an arm controller, as a ROS 2 node.

use std::process::ExitCode;

use clap::Parser;

use gated_vla::node::{self, params::specs, ros::args::split_args};

fn parameter_help() -> String {
    let mut text = String::from(
        "ROS arguments (after --ros-args): -p NAME:=VALUE, --params-file FILE, -r FROM:=TO \
         (also __node:=NAME, __ns:=/NS), --log-level LEVEL. ROS_DOMAIN_ID selects the domain.\n\n\
         Parameters (* : changes live, from the next step on; c : set while unconfigured\n\
         (cleanup first), read at configure: the model, the subscriptions' QoS and the command\n\
         outputs are made again then; s : read when the process starts):\n",
    );
    for spec in specs() {
        let live = match spec.when {
            node::params::When::Live => "*",
            node::params::When::Configure => "c",
            node::params::When::Startup => "s",
        };
        text.push_str(&format!(
            "  {live} {:<28} {}\n",
            spec.name, spec.description
        ));
    }
    text.push_str("\nTopics and services (remap with -r FROM:=TO):\n");
    for (name, msg_type, role) in node::TOPICS {
        text.push_str(&format!("  {name:<36} {msg_type:<32} {role}\n"));
    }
    text
}

#[derive(Parser)]
#[command(
    name = "gated_vla_node",
    version,
    about = "OpenVLA with gated VLA-Cache as a ROS 2 node",
    after_help = parameter_help()
)]
struct Cli {
    /// Configure and activate at start (the one-command use; a checkpoint that does not
    /// load ends the node). Without it the node starts unconfigured, as a managed node,
    /// and waits for ~/change_state.
    #[arg(long)]
    autostart: bool,
}

fn main() -> ExitCode {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let (own, ros) = match split_args(&argv) {
        Ok(split) => split,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::from(2);
        }
    };
    let cli = Cli::parse_from(std::iter::once("gated_vla_node".to_string()).chain(own));
    node::ros::logging::init(ros.log_level.as_deref());
    node::ros::logging::settle_ros_distro(true);
    match node::run(ros, cli.autostart) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // Once, on stderr and /rosout (the subscriber writes both).
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}
