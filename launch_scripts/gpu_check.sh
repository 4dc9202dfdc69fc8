#!/usr/bin/env bash
# The GPU check, in one short call on a GPU machine with a binary built here
# (launch_scripts/build_cuda.sh; the working tree carries it), nothing fetched; its steps'
# time limits add up to 590 s (under 10 min):
#
#   OUT=/some/dir launch_scripts/gpu_check.sh build/cuda/gvla.xz   # (or the binary itself)
#   OUT=/some/dir launch_scripts/gpu_check.sh --dry-run target/release/gvla   # on the CPU
#
# 1. goldens: the fixtures' tokens / margins / actions against their PyTorch references, f32
#    and bf16, and VLA-Cache on a repeated frame against full (gvla check);
# 2. OpenVLA-7B's shapes, weights generated in GPU memory (no 15 GB file), bf16: full,
#    vla_cache and gated, the median of 24 steps after warm-up, stages, GPU memory;
# 3. OpenVLA-OFT-7B's shapes (two images, proprio, chunks of 8): the same;
# 4. OpenVLA-7B's shapes with the LLM in q4k blocks (candle's quantized kernels: a 16 GB board's 7B);
# 5. PyTorch eager (this machine's torch + timm + transformers) on the same shapes, same GPU,
#    alternated step by step with our full: the ratio;
# 6. the fleet: 1, 2, 4, 8 and 16 robots on OpenVLA-7B's shapes, each its own episode and
#    K/V store, every step one batched forward (gvla bench --robots): throughput against one.
# Writes $OUT/gpu_check.json and $OUT/gpu_check.md (and each step's own JSON / log).
#
# --dry-run runs the same steps on the CPU at the tiny preset with --kernels portable (candle's
# ops, the code the GPU runs): the test suite runs it, so that the script never rots.
set -uo pipefail
cd "$(dirname "$0")/.."

dry_run=0
if [[ ${1:-} == --dry-run ]]; then dry_run=1; shift; fi
bin=${1:?usage: gpu_check.sh [--dry-run] BIN}
out=${OUT:-gpu-check-out}
mkdir -p "$out"
out=$(realpath "$out")
log() { echo "gpu_check: $*" >&2; }
if [[ $bin == *.xz ]]; then
    # The compressed binary the working tree carries: unpacked beside the results' directory.
    unpacked=$(mktemp -d)/gvla
    xz -dc "$bin" >"$unpacked" && chmod +x "$unpacked" || { log "cannot unpack $bin"; exit 1; }
    bin=$unpacked
fi
bin=$(realpath "$bin")

# Where the CUDA libraries are: the driver's libcuda beside the system's, the rest from the
# PyTorch venv's nvidia wheels (or a toolkit). Each library's directory goes on the path.
find_cuda_libraries() {
    local roots=()
    # The PyTorch venv's site-packages first: its nvidia wheels are CUDA 13's libraries.
    [[ -n $torch_python ]] && roots+=("$("$torch_python" -c 'import os, torch; print(os.path.dirname(os.path.dirname(torch.__file__)))')")
    roots+=(/usr/local/cuda /usr/lib /usr/local/lib /opt /root /home /venv /workspace)
    [[ -n ${VIRTUAL_ENV:-} ]] && roots+=("$VIRTUAL_ENV")
    local lib dir dirs=()
    for lib in libcublas.so.13 libcublasLt.so.13 libcurand.so.10 libcudart.so.13; do
        dir=$(find "${roots[@]}" -maxdepth 9 -name "$lib" -not -path '*/stubs/*' 2>/dev/null | head -1)
        [[ -n $dir ]] && dirs+=("$(dirname "$dir")")
    done
    local joined
    joined=$(printf '%s\n' "${dirs[@]}" | awk '!seen[$0]++' | paste -sd:)
    export LD_LIBRARY_PATH=${joined}${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
}

# A Python with torch, timm and transformers for the PyTorch peer.
find_torch_python() {
    local candidates=("${PYTHON:-}" python3 python)
    candidates+=($(find / -maxdepth 6 \( -path /proc -o -path /sys \) -prune -o -path '*/bin/python3' -print 2>/dev/null))
    local py
    for py in "${candidates[@]}"; do
        [[ -n $py ]] || continue
        if "$py" -c 'import torch, timm, transformers' 2>/dev/null; then
            command -v "$py" || echo "$py"
            return 0
        fi
    done
    return 1
}

torch_python=$(find_torch_python) || torch_python=
# The tables are written with Python: the torch venv's where there is no python3.
py=$(command -v python3 || echo "$torch_python")
[[ -n $py ]] || { log "no Python to write the tables with"; exit 1; }
if ((dry_run)); then
    device=cpu kernels=(--kernels portable) dtypes=f32,bf16 frames=4
    preset=tiny oft_preset=oft-tiny peer_preset=tiny quant=q8_0 fleet=1,2,4
else
    device=cuda kernels=() dtypes=f32,bf16 frames=24
    preset=openvla-7b-shape oft_preset=openvla-oft-7b-shape peer_preset=openvla-7b-shape quant=q4k
    fleet=1,2,4,8,16
    find_cuda_libraries
fi

missing=$(ldd "$bin" 2>&1 | grep 'not found' | awk '{print $1}' | paste -sd' ')
ldd "$bin" >"$out/ldd.txt" 2>&1
if [[ -n $missing ]]; then
    log "the binary cannot start: missing $missing (LD_LIBRARY_PATH=$LD_LIBRARY_PATH)"
fi
gpu=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | head -1)
log "binary $bin on ${gpu:-the CPU}; torch python: ${torch_python:-none}"

steps_file="$out/steps.jsonl"
: >"$steps_file"
# run NAME TIMEOUT CMD...: its stdout to NAME.md, stderr to NAME.log, a line in steps.jsonl.
run() {
    local name=$1 limit=$2
    shift 2
    local start=$SECONDS status
    if [[ -n $missing ]]; then
        status="not run: missing $missing"
    else
        log "$name: $*"
        timeout "$limit" "$@" >"$out/$name.md" 2>"$out/$name.log"
        case $? in
            0) status=ok ;;
            124) status="timed out after $limit s" ;;
            *) status="failed: $(grep -m1 '^error' "$out/$name.log" || tail -1 "$out/$name.log")" ;;
        esac
    fi
    log "$name: $status ($((SECONDS - start)) s)"
    "$py" -c 'import json,sys; print(json.dumps(dict(step=sys.argv[1], status=sys.argv[2], seconds=int(sys.argv[3]))))' \
        "$name" "$status" "$((SECONDS - start))" >>"$steps_file"
}

# GPU memory in use, sampled while the benchmarks run (MiB).
if [[ -n $gpu ]]; then
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 250 >"$out/gpu_memory.log" 2>/dev/null &
    sampler=$!
    trap 'kill $sampler 2>/dev/null' EXIT
fi

run goldens 60 "$bin" "${kernels[@]}" check --device "$device" --dtypes "$dtypes" \
    --fixtures tests/fixtures --out "$out/goldens.json"
run openvla 100 "$bin" "${kernels[@]}" bench --preset "$preset" --weights in-memory --device "$device" \
    --frames "$frames" --modes full,vla_cache,gated --out "$out/openvla.json"
run oft 100 "$bin" "${kernels[@]}" bench --preset "$oft_preset" --weights in-memory --device "$device" \
    --frames "$frames" --modes full,vla_cache,gated --out "$out/oft.json"
# Quantizing at load runs on the host (each weight copied back once): fewer frames.
run quantized 110 "$bin" "${kernels[@]}" bench --preset "$preset" --weights in-memory --device "$device" \
    --frames $((frames / 2)) --modes full,gated --quantize "$quant" --out "$out/quantized.json"
if [[ -n $torch_python ]]; then
    run pytorch 100 "$bin" "${kernels[@]}" bench --preset "$peer_preset" --weights in-memory --device "$device" \
        --frames "$frames" --modes full --peer "$torch_python" --peer-script tests/reference/torch_peer.py \
        --out "$out/pytorch.json"
else
    log "pytorch: SKIPPED: no Python with torch, timm and transformers (set PYTHON=...)"
    echo '{"step": "pytorch", "status": "skipped: no Python with torch, timm and transformers", "seconds": 0}' >>"$steps_file"
fi

run fleet 120 "$bin" "${kernels[@]}" bench --preset "$preset" --weights in-memory --device "$device" \
    --frames $((frames > 6 ? frames / 3 : frames)) --modes full --robots "$fleet" --out "$out/fleet.json"

"$py" - "$out" "$bin" "$device" "${gpu:-cpu}" "$dry_run" <<'EOF'
import json, sys
from pathlib import Path

out, binary, device, gpu, dry_run = Path(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5] == "1"
steps = [json.loads(l) for l in (out / "steps.jsonl").read_text().splitlines() if l.strip()]

def read(name):
    p = out / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else None

def mode(report, name):
    return next((m for m in (report or {}).get("modes", []) if m["mode"] == name), None)

memory = out / "gpu_memory.log"
mib = [int(x) for x in memory.read_text().split() if x.isdigit()] if memory.is_file() else []
openvla, oft, peer, quantized = read("openvla"), read("oft"), read("pytorch"), read("quantized")
fleet = (read("fleet") or {}).get("rows", [])
rows, checks = [], []

def target(what, value, limit, kind):
    ok = value is not None and value <= limit
    checks.append(dict(target=what, value=value, limit=limit, kind=kind, met=ok))

models = (("OpenVLA-7B shape", "tiny", openvla), ("OFT-7B shape", "oft-tiny", oft),
          ("OpenVLA-7B shape, LLM q4k", "tiny, LLM q8_0", quantized))
for gpu_label, cpu_label, report in models:
    label = cpu_label if dry_run else gpu_label
    for name in ("full", "vla_cache", "gated"):
        m = mode(report, name)
        if m:
            rows.append(f"| {label} | {name} | {m['median_step_ms']:.1f} | {m['median_vision_ms']:.1f} | "
                        f"{m['median_prefill_ms']:.1f} | {m['median_decode_ms']:.1f} | {m['step_time_ratio']:.3f} | "
                        f"{m['mean_reused_patches']:.1f} | {m['gate_rate']:.2f} |")
full, gated, oft_full = mode(openvla, "full"), mode(openvla, "gated"), mode(oft, "full")
if not dry_run:
    target("OpenVLA-7B bf16 full step (ms), must", full and full["median_step_ms"], 120, "must")
    target("OpenVLA-7B bf16 full step (ms), aim", full and full["median_step_ms"], 60, "aim")
    target("gated step / full", gated and gated["step_time_ratio"], 0.85, "must")
    target("OFT-7B chunk (ms)", oft_full and oft_full["median_step_ms"], 90, "must")
    target("ours / PyTorch eager", peer and peer.get("peer") and peer["peer"]["step_time_ratio"], 0.8, "must")
    eight = next((r for r in fleet if r["robots"] == 8), None)
    # At least 5x one robot's throughput: the inverse under the limit.
    target("one robot's throughput / 8 robots'", eight and 1 / eight["throughput_vs_one"], 0.2, "must")
goldens = read("goldens") or []
summary = dict(device=device, gpu=gpu, binary=binary, dry_run=dry_run, steps=steps,
               goldens=[dict(dtype=g["dtype"], passed=g["pass"]) for g in goldens],
               peak_gpu_memory_mib=max(mib) if mib else None, targets=checks,
               pytorch=peer and peer.get("peer"), fleet=fleet)
(out / "gpu_check.json").write_text(json.dumps(summary, indent=2))

md = [f"# GPU check on {gpu}" + (" (dry run: CPU, portable kernels, small shapes)" if dry_run else ""), "",
      "| step | status | seconds |", "|---|---|---|"]
md += [f"| {s['step']} | {s['status']} | {s['seconds']} |" for s in steps]
md += ["", "| model | mode | median step ms | vision ms | prefill ms | decode ms | step / full | reused patches | gate rate |",
       "|---|---|---|---|---|---|---|---|---|"] + rows
if peer and peer.get("peer"):
    p = peer["peer"]
    md += ["", f"PyTorch {p['torch']} eager, same shapes and device, alternated: {p['median_step_ms']:.1f} ms a step "
           f"(vision {p['median_vision_ms']:.1f}, prefill {p['median_prefill_ms']:.1f}, decode {p['median_decode_ms']:.1f}); "
           f"ours / PyTorch **{p['step_time_ratio']:.3f}**"]
if fleet:
    md += ["", "| robots | batch step ms | robot steps/s | vs 1 robot | decode tok/s | vs 1 robot | robot 0 tokens equal |",
           "|---|---|---|---|---|---|---|"]
    md += [f"| {r['robots']} robots | {r['median_batch_ms']:.1f} | {r['steps_per_s']:.2f} | {r['throughput_vs_one']:.2f}x | "
           f"{r['decode_tokens_per_s']:.1f} | {r['decode_throughput_vs_one']:.2f}x | {r['robot0_tokens_equal']:.0%} |" for r in fleet]
if mib:
    md += ["", f"peak GPU memory in use while the steps ran: {max(mib)} MiB"]
if checks:
    md += ["", "| target | value | limit | met |", "|---|---|---|---|"]
    md += [f"| {c['target']} | {c['value'] if c['value'] is None else round(c['value'], 3)} | {c['limit']} | "
           f"{'yes' if c['met'] else '**no**'} |" for c in checks]
for g in ("goldens",):
    p = out / f"{g}.md"
    if p.is_file():
        md += ["", p.read_text().strip()]
(out / "gpu_check.md").write_text("\n".join(md) + "\n")
print("\n".join(md))
EOF
# The check fails when a step failed; a skipped peer is said above and in the table.
! grep -q '"status": "\(failed\|timed out\|not run\)' "$out/steps.jsonl"
