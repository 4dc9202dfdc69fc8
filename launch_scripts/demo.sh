#!/usr/bin/env bash
# The demo: gated_vla_node on the embedded demo model (params/demo.yaml) and an rclpy test
# publisher that streams the demo episode with an instruction and prints the actions and
# diagnostics. Sets up the venv and the message package on first use, like the tests.
#   launch_scripts/demo.sh                      # on your ROS network (ROS_DOMAIN_ID honored)
#   tests/ros/netns.sh launch_scripts/demo.sh   # isolated in a private network namespace
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
. launch_scripts/ros_venv.sh
# Incremental: rebuilt only when msg/ changed.
launch_scripts/build_msgs.sh
NODE=${GATED_VLA_NODE:-}
if [ -z "$NODE" ]; then
    # The dev profile (dependencies optimized) is plenty for the tiny demo model and shares
    # the build with the tests.
    cargo build --quiet --bin gated_vla_node
    NODE=${CARGO_TARGET_DIR:-$ROOT/target}/debug/gated_vla_node
fi

"$NODE" --ros-args --params-file params/demo.yaml &
NODE_PID=$!
trap 'kill -INT $NODE_PID 2>/dev/null; wait $NODE_PID' EXIT
# shellcheck disable=SC1091
. launch_scripts/env.sh
python launch_scripts/demo_publisher.py "$@"
