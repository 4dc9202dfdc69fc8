#!/usr/bin/env bash
# Every test of the project:
#   - the Rust suites: golden parity with the PyTorch reference (OpenVLA and OFT), the gated
#     VLA-Cache engine, bad input, preprocessing, the node's units, and replay on bags written
#     by the real rosbags library (its venv is made first);
#   - the ROS 2 tests: real rclpy from PyPI against gated_vla_node, in a private network
#     namespace (tests/ros/run.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
. launch_scripts/build_deps.sh
# The Zenoh bridge (test_zenoh.py; ~7 min fresh on 2 cores) builds meanwhile at the lowest
# priority, on the cores the rest leaves idle: pip's downloads, one-threaded tests. Its log is
# build/zenoh-bridge-build.log; tests/ros/run.sh runs the same build, which waits on this one's
# cargo lock and then takes seconds (or fails there with the error in view).
mkdir -p build
nice -n 19 launch_scripts/build_zenoh_bridge.sh >/dev/null 2>build/zenoh-bridge-build.log &
bridge_build=$!
# Stopped early, the tests leave no build behind (errexit is off here: pkill finds none on a
# normal exit, and under set -e the trap would turn the run's status into its own).
trap 'set +e; pkill -P "$bridge_build" 2>/dev/null; kill "$bridge_build" 2>/dev/null' EXIT
. tests/replay/venv.sh
cargo test --all-targets
tests/ros/run.sh
