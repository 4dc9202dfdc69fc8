#!/usr/bin/env bash
# Token agreement of quantized LLM weights with float on simulator frames: the expert's
# episodes of the goal suite (unseen seeds) through the shipped policy, full inference,
# float and quantized on the same frames.
#   launch_scripts/quant_sim_agreement.sh [TYPE=q8_0] [EPISODES=6] [CHECKPOINT=tests/fixtures/sim-policy]
set -euo pipefail
cd "$(dirname "$0")/.."
quant=${1:-q8_0}
episodes=${2:-6}
checkpoint=${3:-tests/fixtures/sim-policy}
gvla=${GVLA:-target/release/gvla}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
for i in $(seq 0 $((episodes - 1))); do
    seed=$((1000000 + i))
    "$gvla" sim render --suite goal --seed "$seed" --out "$work/$seed" 2>/dev/null
    instruction=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["instruction"])' "$work/$seed/task.json")
    for weights in float "$quant"; do
        flag=()
        [ "$weights" = float ] || flag=(--quantize "$weights")
        "$gvla" predict --checkpoint "$checkpoint" --instruction "$instruction" "${flag[@]}" \
            "$work/$seed"/frame_*.png 2>/dev/null > "$work/$seed.$weights.jsonl"
    done
done
python3 - "$work" "$quant" <<'PY'
import json, pathlib, sys
work, quant = pathlib.Path(sys.argv[1]), sys.argv[2]
frames = steps = tokens = same_tokens = 0
for f in sorted(work.glob("*.float.jsonl")):
    a = [json.loads(l) for l in f.open()]
    b = [json.loads(l) for l in f.with_name(f.name.replace(".float.", f".{quant}.")).open()]
    assert len(a) == len(b), f
    for x, y in zip(a, b):
        frames += 1
        steps += x["token_ids"] == y["token_ids"]
        tokens += len(x["token_ids"])
        same_tokens += sum(p == q for p, q in zip(x["token_ids"], y["token_ids"]))
print(f"{quant} vs float on {frames} simulator frames: all 7 tokens equal on {steps / frames:.3f} "
      f"of frames, {same_tokens / tokens:.3f} of tokens")
PY
