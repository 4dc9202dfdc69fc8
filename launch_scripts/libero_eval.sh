#!/usr/bin/env bash
# LIBERO through gated_vla_node over ROS 2: starts the node, then the LIBERO bridge
# (launch_scripts/libero_bridge.py) as its robot, and runs every (mode, task, start state)
# episode; the mode is switched on the one node by its cache_mode parameter.
#
#   launch_scripts/libero_eval.sh [--checkpoint DIR] --suite NAME [--tasks 0,3,..]
#       [--init-states A-B | --init-file FILE.npy] [--modes full,vla_cache,gated] [--out DIR]
#       [-p name:=value ...] [--params-file FILE] [--node-bin PATH] [--control-rate 20]
#       [--max-steps N] [--timeout S] [--retry-faults] [--no-progress] [--bag BAG]
#
# --bag BAG also writes what the bridge sends the node (each episode's instruction, the cameras,
# proprio) as a rosbag2 MCAP bag, for `gvla replay --bag BAG --episode-per-instruction`; a
# resumed run needs a new BAG.
# Results: OUT/episodes.jsonl (one line per episode, appended as each ends: a rerun resumes),
# OUT/traces/, OUT/table.json (`runs`: per mode episodes, successes, 95% Wilson interval,
# tflops_per_step, ratio_to_full, gate_rate, and per task), OUT/node.log, and the plots
# (`gvla libero-plots`: OUT/accuracy_compute.png, OUT/gating_trace.png). OUT defaults to
# build/libero_eval/SUITE.
#
# Without --checkpoint the node runs the LIBERO policy trained here, OpenVLA-OFT's architecture
# with proprio and chunks of 4 (tests/fixtures/libero-policy-oft, remade by
# launch_scripts/libero_policy.sh; tests/fixtures/libero-policy is its OpenVLA start). A checkpoint
# folder's node_params.yaml, when it has one, says how its frames were prepared; without it
# the node gets OpenVLA's LIBERO frame preparation (image_pipeline tf_eval, center_crop true),
# as the official fine-tunes need. --params-file (e.g. params/openvla_7b_libero.yaml) comes
# next, then what LIBERO needs (enable_output true, action_scale 1, use_sim_time, reliable
# images, no watchdog), then each -p.
# A parameters file or -p naming device cuda runs build/cuda/gated_vla_node (build_cuda.sh).
#
# Needs the LIBERO venv ($LIBERO_VENV, default .venv-libero: launch_scripts/libero_venv.sh);
# gated_vla_msgs is built for it on first use. ROS_DOMAIN_ID is honoured; prefix
# tests/ros/netns.sh to keep the DDS traffic inside a private network namespace.
# Exit codes: 2 bad input, 3 no node (or it went away), 4 LIBERO, rclpy or EGL missing.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
die() { echo "libero_eval: error: $2" >&2; exit "$1"; }

CHECKPOINT="" SUITE="" OUT="" PARAMS_FILE="" NODE_BIN=${GATED_VLA_NODE_BIN:-}
PARAMS=() BRIDGE=()
while (($#)); do
    case $1 in
        --checkpoint | --suite | --out | --params-file | --node-bin | --tasks | --init-states | --init-file | --modes | \
            --control-rate | --max-steps | --timeout | --connect-timeout | --reset-timeout | --open-loop | --bag | -p)
            (($# >= 2)) || die 2 "$1 needs a value"
            case $1 in
                --checkpoint) CHECKPOINT=$2 ;;
                --suite) SUITE=$2; BRIDGE+=("$1" "$2") ;;
                --out) OUT=$2 ;;
                --params-file) PARAMS_FILE=$2 ;;
                --node-bin) NODE_BIN=$2 ;;
                -p) [[ $2 == *:=* ]] || die 2 "-p takes name:=value, not $2"; PARAMS+=(-p "$2") ;;
                --init-file | --bag) BRIDGE+=("$1" "$(realpath -m "$2")") ;;
                *) BRIDGE+=("$1" "$2") ;;
            esac
            shift 2 ;;
        --retry-faults | --no-progress | --wrist | --no-wrist | --proprio | --no-proprio) BRIDGE+=("$1"); shift ;;
        -h | --help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) die 2 "unknown argument $1 (see --help)" ;;
    esac
done
[ -n "$SUITE" ] || die 2 "--suite is required (libero_spatial, libero_object, libero_goal, libero_10, libero_90)"
CHECKPOINT=${CHECKPOINT:-$ROOT/tests/fixtures/libero-policy-oft}
[ -d "$CHECKPOINT" ] || die 2 "no checkpoint folder $CHECKPOINT"
CHECKPOINT=$(realpath "$CHECKPOINT")
BRIDGE+=(--checkpoint "$CHECKPOINT")
[ -z "$PARAMS_FILE" ] || [ -f "$PARAMS_FILE" ] || die 2 "no parameters file $PARAMS_FILE"
OUT=$(realpath -m "${OUT:-$ROOT/build/libero_eval/$SUITE}")

# The LIBERO venv (LIBERO, robosuite, MuJoCo, rclpy) and gated_vla_msgs built for it.
# Another venv's message packages (a shell that sourced env.sh for .venv-ros) must not leak in,
# nor the ROS wheels' re-exec guard of a parent Python (its LD_LIBRARY_PATH is not this venv's).
unset PYTHONPATH LD_LIBRARY_PATH AMENT_PREFIX_PATH VIRTUAL_ENV _ROS_WHEELS_BOOTSTRAP_COMPLETE
LIBERO_VENV=$(realpath -m "${LIBERO_VENV:-$ROOT/.venv-libero}")
MSGS=$(realpath -m "${GATED_VLA_LIBERO_MSGS_DIR:-$ROOT/build/gated_vla_msgs-libero}")
[ -x "$LIBERO_VENV/bin/python" ] || die 4 "no LIBERO venv at $LIBERO_VENV: make it with . launch_scripts/libero/bridge_venv.sh (LIBERO + rclpy; or set LIBERO_VENV)"
"$LIBERO_VENV/bin/python" -c 'import rclpy' 2>/dev/null ||
    die 4 "rclpy is not installed in $LIBERO_VENV: run . launch_scripts/libero/bridge_venv.sh"
# Evaluations started side by side share the build: the first makes it, the others wait.
mkdir -p "$(dirname "$MSGS")"
exec 9>"$MSGS.lock"
flock 9
if ! compgen -G "$MSGS/install/lib/python3*/site-packages/gated_vla_msgs" >/dev/null; then
    echo "libero_eval: building gated_vla_msgs for $LIBERO_VENV in $MSGS" >&2
    ROS_VENV=$LIBERO_VENV "$ROOT/launch_scripts/build_msgs.sh" "$MSGS" >&2 || die 4 "cannot build gated_vla_msgs for $LIBERO_VENV"
    touch "$MSGS/.built"
fi
exec 9>&-
# shellcheck disable=SC1091
ROS_VENV=$LIBERO_VENV GATED_VLA_MSGS_DIR=$MSGS . "$ROOT/launch_scripts/env.sh"
export MUJOCO_GL=${MUJOCO_GL:-egl}

# Bad input, a missing LIBERO or EGL: said before the node starts.
python "$ROOT/launch_scripts/libero_bridge.py" "${BRIDGE[@]}" --check-only --out "$OUT" >/dev/null

# The node.
wants_gpu() {
    { [ -n "$PARAMS_FILE" ] && grep -Eq '^[[:space:]]*device:[[:space:]]*cuda' "$PARAMS_FILE" &&
        ! printf '%s\n' "${PARAMS[@]}" | grep -q '^device:=cpu$'; } || printf '%s\n' "${PARAMS[@]}" | grep -q '^device:=cuda'
}
if [ -z "$NODE_BIN" ]; then
    if wants_gpu; then
        NODE_BIN=$ROOT/build/cuda/gated_vla_node
        [ -x "$NODE_BIN" ] || "$ROOT/launch_scripts/build_cuda.sh" >&2
    else
        NODE_BIN=${CARGO_TARGET_DIR:-$ROOT/target}/release/gated_vla_node
        if [ ! -x "$NODE_BIN" ]; then
            (cd "$ROOT" && . launch_scripts/build_deps.sh && cargo build --release --quiet --bin gated_vla_node) >&2
        fi
    fi
fi
[ -x "$NODE_BIN" ] || die 3 "no node binary $NODE_BIN"
ARGS=(--autostart --ros-args -p "checkpoint:=$CHECKPOINT")
if [ -f "$CHECKPOINT/node_params.yaml" ]; then
    ARGS+=(--params-file "$CHECKPOINT/node_params.yaml")
else
    ARGS+=(-p image_pipeline:=tf_eval -p center_crop:=true)
fi
[ -z "$PARAMS_FILE" ] || ARGS+=(--params-file "$PARAMS_FILE")
ARGS+=(-p enable_output:=true -p action_scale:=1.0 -p use_sim_time:=true -p image_qos_reliability:=reliable
    -p watchdog_timeout:=0.0 "${PARAMS[@]}")
mkdir -p "$OUT"
LOG=$OUT/node.log
echo "=== $(date -u +%FT%TZ) $NODE_BIN ${ARGS[*]}" >>"$LOG"
"$NODE_BIN" "${ARGS[@]}" >>"$LOG" 2>&1 &
NODE_PID=$!
stop_node() {
    if kill -0 "$NODE_PID" 2>/dev/null; then
        kill -INT "$NODE_PID" 2>/dev/null || true
        for _ in $(seq 100); do kill -0 "$NODE_PID" 2>/dev/null || break; sleep 0.1; done
        kill -KILL "$NODE_PID" 2>/dev/null || true
    fi
    wait "$NODE_PID" 2>/dev/null || true
}
trap stop_node EXIT
# A 7B loads for minutes: wait until it says ready (or exits).
START=$(wc -l <"$LOG")
deadline=$((SECONDS + ${GATED_VLA_NODE_READY_TIMEOUT:-900}))
until tail -n +"$START" "$LOG" | grep -q ' ready: node'; do
    if ! kill -0 "$NODE_PID" 2>/dev/null; then
        why=$(tail -n +"$START" "$LOG" | sed 's/\x1b\[[0-9;]*m//g' | grep -E 'ERROR|error' | tail -1)
        die 3 "the node exited before it was ready: ${why:-see $LOG}"
    fi
    ((SECONDS < deadline)) || die 3 "the node was not ready after ${GATED_VLA_NODE_READY_TIMEOUT:-900} s (see $LOG)"
    sleep 0.2
done

set +e
python "$ROOT/launch_scripts/libero_bridge.py" "${BRIDGE[@]}" --out "$OUT"
rc=$?
set -e
if ((rc == 3)) && ! kill -0 "$NODE_PID" 2>/dev/null; then
    echo "libero_eval: the node exited during the run (see $LOG); rerun to resume" >&2
fi
# The pictures: success against compute, and a gated episode's gating trace.
if ((rc == 0)); then
    GVLA=$(dirname "$NODE_BIN")/gvla
    if [ -x "$GVLA" ]; then
        "$GVLA" libero-plots "$OUT" >/dev/null || echo "libero_eval: the plots failed (the table stands)" >&2
    else
        echo "libero_eval: plots: no $GVLA beside the node; cargo build --release --bin gvla, then target/release/gvla libero-plots $OUT" >&2
    fi
fi
exit $rc
