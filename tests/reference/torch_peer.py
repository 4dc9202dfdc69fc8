#!/usr/bin/env python3
"""The PyTorch peer of `gvla bench --peer`: one OpenVLA step in PyTorch eager, on demand.

Loads a checkpoint directory in the published OpenVLA layout (config.json, safetensors shards)
into the real reference stack (timm ``VisionTransformer`` towers, OpenVLA's MLP projector,
transformers ``LlamaForCausalLM`` with eager attention) on ``--device`` in ``--dtype``, or with
``--random-init`` builds it from config.json alone with PyTorch's own random init (the peer of
``gvla bench --weights in-memory``: a 7B shape without a 15 GB file), then serves a line protocol
on stdin/stdout so that the Rust bench can alternate its steps with ours frame by frame:

* stdin ``step``: run one full step (both towers from pixels, projector, prefill of the whole
  prompt, greedy decode of the remaining action tokens with the KV cache) and print one JSON
  line ``{"step_ms", "vision_ms", "prefill_ms", "decode_ms", "tokens"}``;
* EOF: exit.

The first line printed is ``{"ready": true, "torch": VERSION, "threads": N}`` once the model
is loaded. Prefill computes the logits of the last prompt row only (``logits_to_keep=1``,
what ``generate`` does), the strongest eager configuration, not the default of every row.

    python tests/reference/torch_peer.py --checkpoint DIR --threads 2 --prompt-ids 1,2,3 \
        --action-tokens 7
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from timm.models.vision_transformer import VisionTransformer
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM


def make_tower(vc: dict, attn_pool: bool) -> VisionTransformer:
    act = vc.get("act_layer", "gelu")
    act_layer = functools.partial(nn.GELU, approximate="tanh") if act == "gelu_tanh" else nn.GELU
    # SigLIP checkpoints carry timm's attention-pool head (never run by Prismatic): build it so
    # that its tensors load.
    kw = dict(img_size=vc["image_size"], patch_size=vc["patch_size"], embed_dim=vc["embed_dim"],
              depth=vc["depth"], num_heads=vc["num_heads"], mlp_ratio=vc["mlp_hidden_dim"] / vc["embed_dim"],
              qkv_bias=True, num_classes=0, act_layer=act_layer, global_pool="map" if attn_pool else "")
    kw.update(class_token=vc["class_token"], reg_tokens=vc["num_reg_tokens"],
              no_embed_class=vc["class_token"] or vc["num_reg_tokens"] > 0)
    if vc.get("layer_scale"):
        kw["init_values"] = 1e-5
    return VisionTransformer(**kw).eval()


class Projector(nn.Module):
    """OpenVLA's PrismaticProjector (fused-gelu-mlp for two towers, gelu-mlp for one)."""

    def __init__(self, fused: bool, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fused = fused
        if fused:
            self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
            self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
            self.fc3 = nn.Linear(llm_dim, llm_dim)
        else:
            self.fc1 = nn.Linear(vision_dim, llm_dim)
            self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, x):
        if self.fused:
            return self.fc3(F.gelu(self.fc2(F.gelu(self.fc1(x)))))
        return self.fc2(F.gelu(self.fc1(x)))


def read_weights(d: Path) -> dict[str, torch.Tensor]:
    index = d / "model.safetensors.index.json"
    files = sorted(set(json.loads(index.read_text())["weight_map"].values())) if index.exists() \
        else ["model.safetensors"]
    sd = {}
    for f in files:
        sd.update(load_file(str(d / f)))
    return {k: v.to(torch.float32) for k, v in sd.items()}


def load_strict(module: nn.Module, sd: dict, prefix: str, rename=lambda k: k) -> set[str]:
    """Loads `prefix`-named tensors; every tensor the module uses at inference must be there."""
    sub = {rename(k[len(prefix):]): v for k, v in sd.items() if k.startswith(prefix)}
    missing, unexpected = module.load_state_dict(sub, strict=False)
    if unexpected:
        raise SystemExit(f"{prefix}: unexpected tensors {unexpected[:5]}")
    return {prefix + k for k in missing}


def tower_configs(cfg: dict) -> list[dict | str]:
    """The towers' shapes, or (a config naming the published towers) their timm ids."""
    return cfg.get("vision_configs") or cfg["timm_model_ids"]


def make_published_tower(timm_id: str, size: int) -> VisionTransformer:
    """A published tower by its timm id, as Prismatic creates it (no pretrained download)."""
    import timm
    return timm.create_model(timm_id, pretrained=False, num_classes=0, img_size=size).eval()


def build_random(cfg: dict):
    """The whole model from the config, PyTorch's random init, on the current default device."""
    size = cfg["image_sizes"][0]
    towers = [make_tower(vc, False) if isinstance(vc, dict) else make_published_tower(vc, size)
              for vc in tower_configs(cfg)]
    tc = cfg["text_config"]
    vision_dim = sum(t.embed_dim for t in towers)
    proj = Projector(len(towers) == 2, vision_dim, tc["hidden_size"]).eval()
    return cfg, towers, proj, LlamaForCausalLM(llama_config(tc)).eval()


def llama_config(tc: dict) -> LlamaConfig:
    lc = LlamaConfig(vocab_size=tc["vocab_size"], hidden_size=tc["hidden_size"],
                     intermediate_size=tc["intermediate_size"], num_hidden_layers=tc["num_hidden_layers"],
                     num_attention_heads=tc["num_attention_heads"],
                     num_key_value_heads=tc.get("num_key_value_heads", tc["num_attention_heads"]),
                     rms_norm_eps=tc.get("rms_norm_eps", 1e-6), rope_theta=tc.get("rope_theta", 10000.0),
                     max_position_embeddings=tc.get("max_position_embeddings", 2048), tie_word_embeddings=False)
    lc._attn_implementation = "eager"
    return lc


def load(d: Path):
    cfg = json.loads((d / "config.json").read_text())
    sd = read_weights(d)
    towers, missing, never_run = [], set(), []
    for i, vc in enumerate(tower_configs(cfg)):
        prefix = "vision_backbone.featurizer." if i == 0 else "vision_backbone.fused_featurizer."
        m = make_tower(vc, any(k.startswith(prefix + "attn_pool.") for k in sd)) if isinstance(vc, dict) \
            else make_published_tower(vc, cfg["image_sizes"][0])
        missing |= load_strict(m, sd, prefix, lambda k: k.replace(".scale_factor", ".gamma"))
        # Prismatic never runs a tower's last block or final norm: only those may be absent.
        never_run += [f"{prefix}blocks.{len(m.blocks) - 1}.", f"{prefix}norm.", f"{prefix}attn_pool.",
                      f"{prefix}fc_norm.", f"{prefix}head."]
        towers.append(m)
    tc = cfg["text_config"]
    vision_dim = sum(t.embed_dim for t in towers)
    proj = Projector(len(towers) == 2, vision_dim, tc["hidden_size"]).eval()
    missing |= load_strict(proj, sd, "projector.")
    llm = LlamaForCausalLM(llama_config(tc)).eval()
    missing |= load_strict(llm, sd, "language_model.")
    absent = sorted(k for k in missing if not k.startswith(tuple(never_run)))
    if absent:
        raise SystemExit(f"tensors missing from the checkpoint: {absent[:5]}")
    return cfg, towers, proj, llm


_CACHE_KW = "cache" if "cache" in inspect.signature(LlamaForCausalLM.forward).parameters else "past_key_values"
_KEEP_KW = next((k for k in ("logits_to_keep", "num_logits_to_keep")
                 if k in inspect.signature(LlamaForCausalLM.forward).parameters), None)


def _cache_of(out):
    c = getattr(out, "cache", None)
    return c if c is not None else out.past_key_values


def synchronize(device: torch.device) -> None:
    """A GPU runs ahead of the host: a stage's time is taken once its work is done."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.no_grad()
def step(cfg, towers, proj, llm, pixels, ids: list[int], action_tokens: int) -> dict:
    dev = pixels.device
    synchronize(dev)
    t0 = time.perf_counter()
    feats = []
    for i, m in enumerate(towers):
        # Prismatic's featurizer: the patch tokens of the second-to-last block, no final norm.
        depth = len(m.blocks)
        feats.append(m.get_intermediate_layers(pixels[:, 3 * i:3 * i + 3], n={depth - 2})[0])
    vis = proj(torch.cat(feats, dim=-1))
    emb = llm.model.embed_tokens
    te = emb(torch.tensor([ids], device=dev))
    x = torch.cat([te[:, :1], vis, te[:, 1:]], dim=1)
    synchronize(dev)
    t1 = time.perf_counter()
    length = x.shape[1]
    keep = {_KEEP_KW: 1} if _KEEP_KW else {}
    out = llm(inputs_embeds=x, position_ids=torch.arange(length, device=dev)[None], use_cache=True, **keep)
    logits, cache = out.logits[0, -1], _cache_of(out)
    synchronize(dev)
    t2 = time.perf_counter()
    tokens = [int(torch.argmax(logits))]
    for t in range(action_tokens - 1):
        out = llm(inputs_embeds=emb(torch.tensor([[tokens[-1]]], device=dev)),
                  position_ids=torch.tensor([[length + t]], device=dev),
                  use_cache=True, **{_CACHE_KW: cache})
        cache = _cache_of(out)
        tokens.append(int(torch.argmax(out.logits[0, -1])))
    t3 = time.perf_counter()
    ms = lambda a, b: 1e3 * (b - a)
    return dict(step_ms=ms(t0, t3), vision_ms=ms(t0, t1), prefill_ms=ms(t1, t2), decode_ms=ms(t2, t3),
                tokens=tokens)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--threads", type=int, required=True)
    p.add_argument("--prompt-ids", required=True, help="comma-separated text token ids, BOS first")
    p.add_argument("--action-tokens", type=int, default=7)
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    p.add_argument("--random-init", action="store_true",
                   help="build from config.json with PyTorch's random init; read no weights")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    dev, dtype = torch.device(args.device), getattr(torch, args.dtype)
    if args.random_init:
        # Made where it runs, in its dtype: a 7B in f32 on the host would be 28 GB.
        torch.set_default_dtype(dtype)
        with dev:
            cfg, towers, proj, llm = build_random(json.loads((args.checkpoint / "config.json").read_text()))
    else:
        cfg, towers, proj, llm = load(args.checkpoint)
        for m in (*towers, proj, llm):
            m.to(device=dev, dtype=dtype)
    ids = [int(i) for i in args.prompt_ids.split(",")]
    size = cfg["image_sizes"][0]
    pixels = torch.randn(1, 3 * len(towers), size, size, generator=torch.Generator().manual_seed(0))
    pixels = pixels.to(device=dev, dtype=dtype)
    step(cfg, towers, proj, llm, pixels, ids, args.action_tokens)  # warm-up
    print(json.dumps(dict(ready=True, torch=torch.__version__, threads=torch.get_num_threads())), flush=True)
    for line in sys.stdin:
        if line.strip() != "step":
            raise SystemExit(f"unknown command {line.strip()!r}")
        print(json.dumps(step(cfg, towers, proj, llm, pixels, ids, args.action_tokens)), flush=True)


if __name__ == "__main__":
    main()
