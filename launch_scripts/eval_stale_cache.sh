#!/usr/bin/env bash
# The closed-loop runs behind the README's "Caching that cannot go stale": the signal and goal
# suites, unseen seeds, the aggressive or the paper's scaled settings, each fix alone and
# combined. Usage: launch_scripts/eval_stale_cache.sh OUT [aggressive|paper]
# (EPISODES=100, SEED=4000000 by default; 2-core machine: about 30 minutes for both suites.)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:?usage: $0 OUT [aggressive|paper]}
SETTINGS=${2:-aggressive}
N=${EPISODES:-100}
SEED=${SEED:-4000000}
cargo build --release --quiet --bin gvla
G=target/release/gvla
case $SETTINGS in
    aggressive) KNOBS="--reuse-layers 1,2 --max-reused-patches 56 --task-relevant-patches 8 --similarity-threshold 0.98" ;;
    paper) KNOBS="" ;;
    *) echo "settings: aggressive or paper" >&2; exit 2 ;;
esac
SCENE="--scene-gate max_drift --scene-gate-threshold 0.005"
run() {
    local name=$1 suite=$2; shift 2
    local checkpoint=()
    [ "$suite" = signal ] && checkpoint=(--checkpoint tests/fixtures/sim-policy-signal)
    # shellcheck disable=SC2086
    $G --threads 1 sim eval "${checkpoint[@]}" --suites "$suite" --episodes "$N" --seed "$SEED" \
        $KNOBS "$@" --jobs 2 --out "$OUT/$suite-$name" > "$OUT/$suite-$name.log" 2>&1
    echo "## $suite, $name"
    grep -E '^\| (full|vla_cache|gated|quantile)' "$OUT/$suite-$name.log"
}
mkdir -p "$OUT"
for suite in signal goal; do
    run previous "$suite" --modes full,vla_cache,gated --thresholds 0.95 --target-gate-rates 0.2
    run anchor "$suite" --modes vla_cache,gated --thresholds 0.95 --target-gate-rates 0.2 --static-reference anchor
    run age5 "$suite" --modes vla_cache,gated --thresholds 0.95 --max-reuse-age 5
    run anchor-age5 "$suite" --modes vla_cache --static-reference anchor --max-reuse-age 5
    # shellcheck disable=SC2086
    run scene "$suite" --modes gated --thresholds 0,0.95 $SCENE
    # shellcheck disable=SC2086
    run anchor-scene "$suite" --modes gated --thresholds 0 --static-reference anchor $SCENE
done
