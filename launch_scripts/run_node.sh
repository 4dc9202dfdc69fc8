#!/usr/bin/env bash
# Starts gated_vla_node with a parameters file; further arguments are ROS arguments.
#   launch_scripts/run_node.sh params/openvla_7b_libero.yaml -p checkpoint:=/path -r __ns:=/arm
# A file or argument naming device cuda builds and runs the CUDA binary (build_cuda.sh);
# -p device:=cpu -p dtype:=f16 runs such a file on the CPU instead.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PARAMS=${1:-$ROOT/params/demo.yaml}
shift || true
NODE=${GATED_VLA_NODE:-}
# A GPU's parameters (device: cuda in the file, or -p device:=cuda...) take the CUDA build.
wants_gpu() {
    grep -Eq '^[[:space:]]*device:[[:space:]]*cuda' "$PARAMS" && ! printf '%s\n' "$@" | grep -q '^device:=cpu$' \
        || printf '%s\n' "$@" | grep -q '^device:=cuda'
}
if [ -z "$NODE" ] && wants_gpu "$@"; then
    "$ROOT/launch_scripts/build_cuda.sh" >&2
    NODE=$ROOT/build/cuda/gated_vla_node
elif [ -z "$NODE" ]; then
    . "$ROOT/launch_scripts/build_deps.sh"
    cargo build --release --quiet --manifest-path "$ROOT/Cargo.toml" --bin gated_vla_node
    NODE=${CARGO_TARGET_DIR:-$ROOT/target}/release/gated_vla_node
fi
# --autostart: configure and activate at once (without it the node waits, unconfigured,
# for a lifecycle manager).
exec "$NODE" --autostart --ros-args --params-file "$PARAMS" "$@"
