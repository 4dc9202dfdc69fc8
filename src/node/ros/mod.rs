//! The ROS 2 layer: what any node on ros2-client needs, knowing nothing of VLAs. The ROS
//! command line, parameters files and name resolution ([`args`]), `tracing` to /rosout
//! ([`logging`]), the managed-node state machine ([`lifecycle`]), DDS entities with the QoS
//! of what each is for ([`entities`]) and the rcl_interfaces parameter services
//! ([`param_services`]), which follow the node's
//! [`ParameterRules`](param_services::ParameterRules).
//!
//! It must not import from the serving code above it (`node::shared`, `node::worker`,
//! `node::planner`, `node::params`, `crate::policy`, `crate::model`, `crate::runtime`): what
//! it needs of the node comes in through a trait. ROS messages (`crate::msgs`) and the ROS
//! names and QoS the crate shares (`crate::ros`) are fine.

pub mod args;
pub mod entities;
pub mod lifecycle;
pub mod logging;
pub mod param_services;

#[cfg(test)]
mod tests {
    /// The layer's other sources, each with its name (this one declares modules only).
    const SOURCES: [(&str, &str); 5] = [
        ("args.rs", include_str!("args.rs")),
        ("entities.rs", include_str!("entities.rs")),
        ("lifecycle.rs", include_str!("lifecycle.rs")),
        ("logging.rs", include_str!("logging.rs")),
        ("param_services.rs", include_str!("param_services.rs")),
    ];

    /// The rule of the module doc, so that it holds as the code changes: no path into the
    /// serving code outside a comment.
    #[test]
    fn the_ros_layer_uses_nothing_of_the_serving_code() {
        let serving = [
            "super::super",
            "node::shared",
            "node::worker",
            "node::planner",
            "node::params",
            "crate::policy",
            "crate::model",
            "crate::runtime",
        ];
        for (file, text) in SOURCES {
            for line in text.lines().filter(|l| !l.trim_start().starts_with("//")) {
                for path in serving {
                    assert!(!line.contains(path), "ros/{file} uses {path}: {line}");
                }
            }
        }
    }
}
