#!/usr/bin/env bash
# The demo: gated_vla_node on the embedded checkpoint (the policy trained in this repository
# on the simulated tabletop, params/demo.yaml) and the simulator driving it over DDS
# (`gvla sim eval --ros`): the simulator publishes its camera on /camera/image_raw and the
# task on /vla/instruction, steps its scene on the node's /vla/action and prints the success
# rate per suite with the cache figures the node reported (TFLOPs, ratio to full, gate rate).
# By default the goal suite, the one the shipped policy solves (about 35-45%); SUITES=
# spatial,object,goal,long for all four (the others stay at 0%: see the README).
#   launch_scripts/demo.sh [EPISODES_PER_SUITE]     # on your ROS network (ROS_DOMAIN_ID honored)
#   tests/ros/netns.sh launch_scripts/demo.sh       # isolated in a private network namespace
# Writes table.md, table.json and the plots to $DEMO_OUT (default: out/demo/, untracked;
# the README's copy in sim-demo/ was made with DEMO_OUT=sim-demo).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
EPISODES=${1:-6}
. launch_scripts/build_deps.sh
cargo build --release --quiet --bin gated_vla_node --bin gvla
BIN=${CARGO_TARGET_DIR:-$ROOT/target}/release
"$BIN/gated_vla_node" --autostart --ros-args --params-file params/demo.yaml &
NODE_PID=$!
trap 'kill -INT $NODE_PID 2>/dev/null; wait $NODE_PID' EXIT
"$BIN/gvla" sim eval --ros --suites "${SUITES:-goal}" --episodes "$EPISODES" --out "${DEMO_OUT:-out/demo}"
