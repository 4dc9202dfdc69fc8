#!/usr/bin/env bash
# The LIBERO policy trained here, from nothing: the scripted expert's demos on freshly sampled
# start states (never the suites' 50 init states), merged into `gvla train`'s dataset, then
# `gvla train` (the OpenVLA architecture at the sim-tiny size, OpenVLA's random crops). Every
# stage resumes where a cut-off run stopped: demos per task (shards), training per checkpoint
# (--save-every). Run it again to go on.
#
#   launch_scripts/libero_policy.sh [--suite libero_spatial] [--demos-per-task 50]
#       [--dart-per-task 0] [--perturb 0.3] [--oft-chunk K] [--init-from DIR]
#       [--steps 30000] [--out out/libero-policy] [--checkpoint NAME] [--jobs 2]
#       [-- extra gvla train flags]
#
# OUT/demos/ (shards/, then demos.safetensors, episodes.json, dataset_statistics.json,
# start_states/), OUT/NAME/ (default checkpoint/: config.json, model.safetensors,
# tokenizer.json, training_log.json; train_state.* while it trains).
# --dart-per-task N adds N DART demos a task (OUT/demos-dart/: the arm executes the expert's
# action plus bursts of noise on --perturb of the steps, the demo keeps the expert's action).
# --oft-chunk K trains OpenVLA-OFT's parallel decoding of K actions with the proprio (the
# demos recorded before proprio was kept get theirs by replay, without rendering);
# --init-from DIR starts from a trained checkpoint (its action statistics kept). Such runs
# train on OUT/dataset/, the merge of both demo sets. Evaluate through the node with
#   launch_scripts/libero_eval.sh --checkpoint OUT/NAME --suite libero_spatial
# (OUT/NAME/node_params.yaml, written here, says how its frames were prepared: the
# hf_processor pipeline with the centre crop of the random crops it trained on).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
die() { echo "libero_policy: error: $1" >&2; exit 2; }

SUITE=libero_spatial DEMOS=50 DART=0 PERTURB=0.3 OFT="" INIT="" STEPS=30000
OUT=out/libero-policy NAME=checkpoint JOBS=2 TRAIN=()
while (($#)); do
    case $1 in
        --suite | --demos-per-task | --dart-per-task | --perturb | --oft-chunk | --init-from | \
            --steps | --out | --checkpoint | --jobs)
            (($# >= 2)) || die "$1 needs a value"
            case $1 in
                --suite) SUITE=$2 ;;
                --demos-per-task) DEMOS=$2 ;;
                --dart-per-task) DART=$2 ;;
                --perturb) PERTURB=$2 ;;
                --oft-chunk) OFT=$2 ;;
                --init-from) INIT=$2 ;;
                --steps) STEPS=$2 ;;
                --out) OUT=$2 ;;
                --checkpoint) NAME=$2 ;;
                --jobs) JOBS=$2 ;;
            esac
            shift 2 ;;
        --) shift; TRAIN=("$@"); break ;;
        -h | --help) sed -n '2,24p' "$0"; exit 0 ;;
        *) die "unknown argument $1 (see --help)" ;;
    esac
done
[[ $JOBS =~ ^[1-9][0-9]*$ ]] || die "--jobs takes a positive count, not $JOBS"
[[ $DART =~ ^[0-9]+$ ]] || die "--dart-per-task takes a count, not $DART"
[[ -z $OFT || $OFT =~ ^[1-9][0-9]*$ ]] || die "--oft-chunk takes a positive count, not $OFT"
[[ -z $INIT || -f $INIT/config.json ]] || die "--init-from $INIT: no config.json there"

VENV=${LIBERO_VENV:-$ROOT/.venv-libero}
[[ -x $VENV/bin/python ]] || die "no LIBERO venv at $VENV: run launch_scripts/libero_venv.sh"
PY=$VENV/bin/python
# The count is the last line: LIBERO prints its own [info] lines on import.
TASKS=$("$PY" -c "
import sys; sys.path.insert(0, 'launch_scripts/libero')
import envs; print(envs.load_suite('$SUITE').n_tasks)" 2>/dev/null | tail -n 1) || die "no LIBERO suite $SUITE"
[[ $TASKS =~ ^[0-9]+$ ]] || die "no LIBERO suite $SUITE"

# Demos into DIR, one process per slice of the tasks (the simulator is single-threaded).
generate() {
    local dir=$1 count=$2 pids=() j lo hi pid
    shift 2
    mkdir -p "$dir"
    for ((j = 0; j < JOBS; j++)); do
        lo=$((j * TASKS / JOBS)) hi=$(((j + 1) * TASKS / JOBS - 1))
        ((lo <= hi)) || continue
        MUJOCO_GL=egl "$PY" launch_scripts/libero/make_demos.py --suite "$SUITE" --tasks "$lo-$hi" \
            --demos-per-task "$count" --no-merge --out "$dir" "$@" >"$dir/gen_$lo-$hi.log" 2>&1 &
        pids+=($!)
    done
    for pid in "${pids[@]}"; do wait "$pid" || die "demo generation failed: see $dir/gen_*.log"; done
}
generate "$OUT/demos" "$DEMOS"
# DART's seeds apart from the clean demos' (both apart from the suites' init states).
((DART == 0)) || generate "$OUT/demos-dart" "$DART" --perturb "$PERTURB" --seed-base 200000

merged() { "$PY" -c "import json; print(len(json.load(open('$1/episodes.json'))))" 2>/dev/null || echo 0; }
if [[ $DART == 0 && -z $OFT && -z $INIT ]]; then
    DATASET=$OUT/demos
    # Merged again unless the dataset already holds every demo asked for (the trainer
    # refuses to resume on statistics other than its checkpoint's).
    (($(merged "$DATASET") == TASKS * DEMOS)) ||
        "$PY" launch_scripts/libero/make_demos.py --suite "$SUITE" --demos-per-task "$DEMOS" \
            --merge-only --out "$OUT/demos"
else
    DATASET=$OUT/dataset
    [[ -z $OFT ]] || MUJOCO_GL=egl "$PY" launch_scripts/libero/make_demos.py --suite "$SUITE" \
        --add-proprio --no-merge --out "$OUT/demos"
    MERGE=(--merge-only --out "$OUT/demos" --dataset "$DATASET")
    ((DART == 0)) || MERGE+=(--merge-with "$OUT/demos-dart")
    [[ -z $INIT ]] || MERGE+=(--stats-from "$INIT/config.json")
    (($(merged "$DATASET") == TASKS * (DEMOS + DART))) ||
        "$PY" launch_scripts/libero/make_demos.py --suite "$SUITE" \
            --demos-per-task "$((DEMOS > DART ? DEMOS : DART))" "${MERGE[@]}"
fi

. launch_scripts/build_deps.sh
cargo build --release --quiet --bin gvla
ARGS=(--dataset "$DATASET" --out "$OUT/$NAME" --preset sim-tiny --steps "$STEPS" --random-crop 0.9
    --eval-every 1000)
[[ -z $OFT ]] || ARGS+=(--oft-chunk "$OFT" --proprio)
# Fine-tuning starts once; after that the run resumes.
if [[ -n $INIT && ! -f $OUT/$NAME/train_state.json ]]; then ARGS+=(--init-from "$INIT"); else ARGS+=(--resume); fi
"${CARGO_TARGET_DIR:-target}/release/gvla" train "${ARGS[@]}" "${TRAIN[@]}"
cat >"$OUT/$NAME/node_params.yaml" <<'EOF'
# How this checkpoint's frames were prepared in training (launch_scripts/libero_policy.sh:
# the node's hf_processor pipeline on the bridge's 256x256 frames, random crops of 0.9 of the
# area), so the node prepares LIBERO's frames the same way: libero_eval.sh reads this file
# before its own parameters (an official LIBERO fine-tune has none and gets tf_eval).
/**:
  ros__parameters:
    image_pipeline: hf_processor
    center_crop: true
EOF
