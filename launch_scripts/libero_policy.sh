#!/usr/bin/env bash
# The LIBERO policy trained here, from nothing: the scripted expert's demos on freshly sampled
# start states (never the suites' 50 init states), merged into `gvla train`'s dataset, then
# `gvla train` (the OpenVLA architecture at the sim-tiny size, OpenVLA's random crops). Every
# stage resumes where a cut-off run stopped: demos per task (shards), training per checkpoint
# (--save-every). Run it again to go on.
#
#   launch_scripts/libero_policy.sh [--suite libero_spatial] [--demos-per-task 50]
#       [--steps 30000] [--out out/libero-policy] [--jobs 2] [-- extra gvla train flags]
#
# OUT/demos/ (shards/, then demos.safetensors, episodes.json, dataset_statistics.json,
# start_states/), OUT/checkpoint/ (config.json, model.safetensors, tokenizer.json,
# training_log.json; train_state.* while it trains). Evaluate it through the node with
#   launch_scripts/libero_eval.sh --checkpoint OUT/checkpoint --suite libero_spatial \
#       -p image_pipeline:=hf_processor -p center_crop:=true
# (its frames were prepared as the hf_processor pipeline prepares them, with random crops).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
die() { echo "libero_policy: error: $1" >&2; exit 2; }

SUITE=libero_spatial DEMOS=50 STEPS=30000 OUT=out/libero-policy JOBS=2 TRAIN=()
while (($#)); do
    case $1 in
        --suite | --demos-per-task | --steps | --out | --jobs)
            (($# >= 2)) || die "$1 needs a value"
            case $1 in
                --suite) SUITE=$2 ;;
                --demos-per-task) DEMOS=$2 ;;
                --steps) STEPS=$2 ;;
                --out) OUT=$2 ;;
                --jobs) JOBS=$2 ;;
            esac
            shift 2 ;;
        --) shift; TRAIN=("$@"); break ;;
        -h | --help) sed -n '2,17p' "$0"; exit 0 ;;
        *) die "unknown argument $1 (see --help)" ;;
    esac
done
[[ $JOBS =~ ^[1-9][0-9]*$ ]] || die "--jobs takes a positive count, not $JOBS"

VENV=${LIBERO_VENV:-$ROOT/.venv-libero}
[[ -x $VENV/bin/python ]] || die "no LIBERO venv at $VENV: run launch_scripts/libero_venv.sh"
PY=$VENV/bin/python
TASKS=$("$PY" -c "
import sys; sys.path.insert(0, 'launch_scripts/libero')
import envs; print(envs.load_suite('$SUITE').n_tasks)" 2>/dev/null) || die "no LIBERO suite $SUITE"

# The demos, one process per slice of the tasks (the simulator is single-threaded).
mkdir -p "$OUT/demos"
pids=()
for ((j = 0; j < JOBS; j++)); do
    lo=$((j * TASKS / JOBS)) hi=$(((j + 1) * TASKS / JOBS - 1))
    ((lo <= hi)) || continue
    MUJOCO_GL=egl "$PY" launch_scripts/libero/make_demos.py --suite "$SUITE" --tasks "$lo-$hi" \
        --demos-per-task "$DEMOS" --no-merge --out "$OUT/demos" >"$OUT/demos/gen_$lo-$hi.log" 2>&1 &
    pids+=($!)
done
for pid in "${pids[@]}"; do wait "$pid" || die "demo generation failed: see $OUT/demos/gen_*.log"; done
# Merged again unless the dataset already holds every demo asked for (the trainer refuses
# to resume on statistics other than its checkpoint's).
merged=$("$PY" -c "import json; print(len(json.load(open('$OUT/demos/episodes.json'))))" 2>/dev/null || echo 0)
((merged == TASKS * DEMOS)) ||
    "$PY" launch_scripts/libero/make_demos.py --suite "$SUITE" --demos-per-task "$DEMOS" \
        --merge-only --out "$OUT/demos"

. launch_scripts/build_deps.sh
cargo build --release --quiet --bin gvla
"${CARGO_TARGET_DIR:-target}/release/gvla" train --dataset "$OUT/demos" --out "$OUT/checkpoint" \
    --preset sim-tiny --steps "$STEPS" --random-crop 0.9 --eval-every 1000 --resume "${TRAIN[@]}"
