#!/usr/bin/env python3
"""llama.cpp beside `gvla bench`, alternated: the quantized peer of our LLM's products.

Writes GGUF files of random weights in the LLM shape of a `gvla` preset (read from the
config.json that `gvla random-checkpoint` writes, so the shapes are ours by construction),
quantizes them with `llama-quantize --pure`, then alternates, pair by pair:

- ours: `gvla --threads T bench --preset P --modes full --frames 6 [--quantize Q] --out J`
  (the full step's LLM prefill, and decoding per token);
- llama.cpp: `llama-bench -t T -p PROMPT -n 0 -fa 1` (prefill) and
  `-p 0 -n 7 -d PROMPT -fa 0` (decoding at the prompt's depth).

and prints, per weight type, the median of the per-pair ratios ours / llama.cpp with their
quartiles. The machine drifts by tens of percent within minutes: only pairs are compared.

Needs a Python with `gguf` and `numpy`, and llama.cpp's `llama-bench` and `llama-quantize`
(built as ../shared/notes/llama-cpp-peer.md says).

    python tests/reference/llama_cpp_peer.py --llama-cpp BUILD/bin --gvla target/release/gvla \
        --types q8_0,q4k,f32 --pairs 8 --work /tmp/peer
"""

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np

# Our weight types and llama.cpp's names for them (`--pure`: every tensor that type).
LLAMA_TYPES = {"f32": None, "q8_0": "Q8_0", "q4k": "Q4_K_S"}


def llm_shape(args):
    """The LLM's config: of --checkpoint, or of the checkpoint `gvla random-checkpoint` writes
    for --preset."""
    ckpt = args.checkpoint or args.work / f"ckpt-{args.preset}"
    if not (ckpt / "config.json").exists():
        run([args.gvla, "random-checkpoint", "--preset", args.preset, "--out", ckpt])
    text = json.loads((ckpt / "config.json").read_text())["text_config"]
    return {
        "hidden": text["hidden_size"],
        "ffn": text["intermediate_size"],
        "layers": text["num_hidden_layers"],
        "heads": text["num_attention_heads"],
        "kv_heads": text.get("num_key_value_heads", text["num_attention_heads"]),
        "vocab": text["vocab_size"],
        "eps": text.get("rms_norm_eps", 1e-6),
        "rope_theta": text.get("rope_theta", 10000.0),
    }


# Bytes of a Q4_K block of 256 weights: f16 d and dmin, 12 bytes of 6-bit scales, 128 of nibbles.
Q4_K_BLOCK_BYTES = 144


def write_gguf(path, shape, q4k_blocks=False, seed=0):
    """A llama-arch GGUF of random weights, with a dummy vocabulary of the right size: f32,
    or (`q4k_blocks`) random Q4_K blocks written directly, for shapes whose f32 file would not
    fit (the 7B's is 28 GB): random nibbles and scales, d and dmin a fixed small f16."""
    import gguf

    rng = np.random.default_rng(seed)
    h, f, v = shape["hidden"], shape["ffn"], shape["vocab"]
    kv = h * shape["kv_heads"] // shape["heads"]
    w = gguf.GGUFWriter(str(path), "llama")
    w.add_context_length(2048)
    w.add_embedding_length(h)
    w.add_block_count(shape["layers"])
    w.add_feed_forward_length(f)
    w.add_head_count(shape["heads"])
    w.add_head_count_kv(shape["kv_heads"])
    w.add_layer_norm_rms_eps(shape["eps"])
    w.add_rope_freq_base(shape["rope_theta"])
    w.add_rope_dimension_count(h // shape["heads"])
    w.add_file_type(gguf.LlamaFileType.MOSTLY_Q4_K_S if q4k_blocks else gguf.LlamaFileType.ALL_F32)
    w.add_tokenizer_model("llama")
    w.add_token_list([f"<t{i}>".encode() for i in range(v)])
    w.add_token_scores([0.0] * v)
    w.add_token_types([gguf.TokenType.NORMAL] * v)
    w.add_bos_token_id(1)
    w.add_eos_token_id(2)

    def tensor(name, rows, cols):
        if not q4k_blocks:
            w.add_tensor(name, rng.standard_normal((rows, cols), dtype=np.float32) * 0.02)
            return
        blocks = rng.integers(0, 256, (rows, cols // 256, Q4_K_BLOCK_BYTES), dtype=np.uint8)
        blocks[..., 0:4] = np.frombuffer(np.array([0.001, 0.001], dtype=np.float16).tobytes(), np.uint8)
        w.add_tensor(name, blocks.reshape(rows, -1), raw_dtype=gguf.GGMLQuantizationType.Q4_K)

    tensor("token_embd.weight", v, h)
    w.add_tensor("output_norm.weight", np.ones(h, dtype=np.float32))
    tensor("output.weight", v, h)
    for i in range(shape["layers"]):
        b = f"blk.{i}"
        w.add_tensor(f"{b}.attn_norm.weight", np.ones(h, dtype=np.float32))
        w.add_tensor(f"{b}.ffn_norm.weight", np.ones(h, dtype=np.float32))
        tensor(f"{b}.attn_q.weight", h, h)
        tensor(f"{b}.attn_k.weight", kv, h)
        tensor(f"{b}.attn_v.weight", kv, h)
        tensor(f"{b}.attn_output.weight", h, h)
        tensor(f"{b}.ffn_gate.weight", f, h)
        tensor(f"{b}.ffn_up.weight", f, h)
        tensor(f"{b}.ffn_down.weight", h, f)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()


def run(cmd, **kw):
    cmd = [str(c) for c in cmd]
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return r.stdout


def ours(args, quant, out):
    """Our full step's LLM prefill (ms) and decoding (ms a token), median over the frames."""
    model = ["--checkpoint", args.checkpoint] if args.checkpoint else ["--preset", args.preset]
    cmd = [args.gvla, "--threads", args.threads, "bench", *model,
           "--modes", "full", "--frames", args.frames, "--out", out]
    if quant != "f32" and not args.checkpoint:
        cmd += ["--quantize", quant]
    run(cmd)
    report = json.loads(Path(out).read_text())
    full = next(m for m in report["modes"] if m["mode"] == "full")
    return full["median_prefill_ms"], report["bounds"]["decode_ms_per_token"]


# Models whose repacked weights crash llama-bench here (its q8_0 repack on AVX-512 did,
# at commit f5e6915c2): they run unrepacked, which is said once.
UNREPACKED = set()


def llama_bench(args, model, extra):
    base = [args.llama_cpp / "llama-bench", "-m", model, "-t", args.threads, "-r", "1",
            "-o", "json", "-b", "512", "-ub", "512"]
    if model not in UNREPACKED:
        cmd = [str(c) for c in base + extra]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode == 0:
            return json.loads(r.stdout)[0]
        if r.returncode > 0:
            sys.exit(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
        UNREPACKED.add(model)
        print(f"WARNING: llama-bench died of signal {-r.returncode} on {model} with its weights "
              "repacked; it runs that model with --repack 0 from here on", file=sys.stderr)
    return json.loads(run(base + extra + ["--repack", "0"]))[0]


def llama(args, model, prompt):
    """llama.cpp's prefill of `prompt` tokens (ms) and decoding at that depth (ms a token)."""
    pre = llama_bench(args, model, ["-p", prompt, "-n", "0", "-fa", "1"])
    dec = llama_bench(args, model, ["-p", "0", "-n", "7", "-d", prompt, "-fa", "0"])
    return pre["avg_ns"] / 1e6, dec["avg_ns"] / 1e6 / 7


def summary(ratios):
    q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
    return f"{statistics.median(ratios):.2f} ({q[0]:.2f}-{q[2]:.2f})"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--llama-cpp", type=Path, required=True, help="directory of llama-bench and llama-quantize")
    p.add_argument("--gvla", type=Path, default=Path("target/release/gvla"))
    p.add_argument("--preset", default="mid")
    p.add_argument("--checkpoint", type=Path,
                   help="ours runs this checkpoint (a `gvla quantize` one holds its type) instead of --preset")
    p.add_argument("--q4k-blocks", action="store_true",
                   help="write llama.cpp's model as random Q4_K blocks directly (no f32 file: the 7B shape)")
    p.add_argument("--types", default="q8_0,q4k,f32")
    p.add_argument("--pairs", type=int, default=8)
    p.add_argument("--threads", default="2")
    p.add_argument("--frames", default="6")
    p.add_argument("--prompt", default="282", help="prefill tokens: the mid preset's prompt with 256 patches")
    p.add_argument("--work", type=Path, default=Path("/tmp/llama-cpp-peer"))
    p.add_argument("--out", type=Path, help="write every pair's figures here (JSON)")
    args = p.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    types = args.types.split(",")
    unknown = [t for t in types if t not in LLAMA_TYPES]
    if unknown:
        sys.exit(f"unknown weight types {unknown} (known: {', '.join(LLAMA_TYPES)})")

    shape = llm_shape(args)
    name = args.checkpoint.name if args.checkpoint else args.preset
    models = {}
    if args.q4k_blocks:
        if types != ["q4k"]:
            sys.exit("--q4k-blocks writes q4k only: give --types q4k")
        models["q4k"] = args.work / f"{name}-q4k-blocks.gguf"
        if not models["q4k"].exists():
            write_gguf(models["q4k"], shape, q4k_blocks=True)
    f32 = args.work / f"{name}-f32.gguf"
    if not args.q4k_blocks and not f32.exists():
        write_gguf(f32, shape)
    for t in types:
        if t in models:
            continue
        if LLAMA_TYPES[t] is None:
            models[t] = f32
            continue
        models[t] = args.work / f"{name}-{t}.gguf"
        if not models[t].exists():
            run([args.llama_cpp / "llama-quantize", "--pure", f32, models[t], LLAMA_TYPES[t]])

    pairs = {t: [] for t in types}
    for i in range(args.pairs):
        for t in types:
            # Alternate who goes first, so that neither always meets the warmer machine.
            first_ours = i % 2 == 0
            if not first_ours:
                theirs = llama(args, models[t], args.prompt)
            mine = ours(args, t, args.work / f"ours-{t}.json")
            if first_ours:
                theirs = llama(args, models[t], args.prompt)
            pairs[t].append({"ours": mine, "llama_cpp": theirs})
            print(f"pair {i + 1}/{args.pairs} {t}: prefill {mine[0]:.1f} vs {theirs[0]:.1f} ms, "
                  f"decode {mine[1]:.2f} vs {theirs[1]:.2f} ms a token", file=sys.stderr)

    print(f"\n{name}: {shape['layers']} x {shape['hidden']}, FFN {shape['ffn']}, "
          f"{shape['heads']} heads, vocab {shape['vocab']}; {args.prompt}-token prefill, then 7 tokens; "
          f"{args.threads} threads, {args.pairs} pairs (median of per-pair ratios, quartiles)\n")
    print("| weights | prefill, ours / llama.cpp | decode per token, ours / llama.cpp | ours prefill ms | llama.cpp prefill ms | ours decode ms | llama.cpp decode ms |")
    print("|---|---|---|---:|---:|---:|---:|")
    for t in types:
        rows = pairs[t]
        repacked = "" if models[t] not in UNREPACKED else " (llama.cpp unrepacked)"
        med = lambda k, j: statistics.median(r[k][j] for r in rows)
        print(f"| {t}{repacked} | {summary([r['ours'][0] / r['llama_cpp'][0] for r in rows])} "
              f"| {summary([r['ours'][1] / r['llama_cpp'][1] for r in rows])} "
              f"| {med('ours', 0):.1f} | {med('llama_cpp', 0):.1f} | {med('ours', 1):.2f} | {med('llama_cpp', 1):.2f} |")
    if args.out:
        args.out.write_text(json.dumps({"shape": shape, "pairs": pairs}, indent=1) + "\n")


if __name__ == "__main__":
    main()
