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
. tests/replay/venv.sh
cargo test --all-targets
tests/ros/run.sh
