#!/usr/bin/env bash
# Starts gated_vla_node with a parameters file; further arguments are ROS arguments.
#   launch_scripts/run_node.sh params/openvla_7b_libero.yaml -p checkpoint:=/path -r __ns:=/arm
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PARAMS=${1:-$ROOT/params/demo.yaml}
shift || true
NODE=${GATED_VLA_NODE:-}
if [ -z "$NODE" ]; then
    . "$ROOT/launch_scripts/build_deps.sh"
    cargo build --release --quiet --manifest-path "$ROOT/Cargo.toml" --bin gated_vla_node
    NODE=${CARGO_TARGET_DIR:-$ROOT/target}/release/gated_vla_node
fi
# --autostart: configure and activate at once (without it the node waits, unconfigured,
# for a lifecycle manager).
exec "$NODE" --autostart --ros-args --params-file "$PARAMS" "$@"
