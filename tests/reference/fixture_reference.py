"""The reference computation (towers, projector, greedy decoding with the KV cache, each cross-checked)
and the seed search that tunes the random weights.
"""

from __future__ import annotations

import inspect
import math

import numpy as np
import torch
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer
from transformers import LlamaForCausalLM

from fixture_models import KNOBS, from_openvla_state, random_state
from fixture_spec import (ACTION_DIM, MAX_SEED_TRIES, MIN_ACTION_FRAC, N_BINS, N_PATCHES, PATCH, SEARCH_MIN_STEP_MARGIN,
                          TARGET_MEAN_MARGIN, TOWERS, V)

def pixel_values(frame: np.ndarray, tower_ids: list[str]) -> torch.Tensor:
    x = torch.from_numpy(frame).permute(2, 0, 1).to(torch.float32) / 255.0  # TVF.to_tensor
    outs = []
    for tid in tower_ids:
        mean = torch.tensor(TOWERS[tid]["mean"], dtype=torch.float32)[:, None, None]
        std = torch.tensor(TOWERS[tid]["std"], dtype=torch.float32)[:, None, None]
        outs.append((x - mean) / std)  # TVF.normalize
    return torch.cat(outs, dim=0).contiguous()


def manual_vit_features(m: VisionTransformer, px: torch.Tensor) -> torch.Tensor:
    """Independent forward: patchify by reshaping, explicit attention; output of block depth-2."""
    D = m.embed_dim
    w = m.patch_embed.proj.weight.reshape(D, -1)
    patches = px.reshape(3, 16, PATCH, 16, PATCH).permute(1, 3, 0, 2, 4).reshape(N_PATCHES, -1)
    x = patches @ w.T + m.patch_embed.proj.bias
    x = x + m.pos_embed[0]
    prefix = []
    if m.cls_token is not None:
        prefix.append(m.cls_token[0])
    if m.reg_token is not None:
        prefix.append(m.reg_token[0])
    npre = sum(p.shape[0] for p in prefix)
    x = torch.cat(prefix + [x], dim=0)
    for i, blk in enumerate(m.blocks):
        h = F.layer_norm(x, (D,), blk.norm1.weight, blk.norm1.bias, 1e-6)
        qkv = h @ blk.attn.qkv.weight.T + blk.attn.qkv.bias
        nh = blk.attn.num_heads
        hd = D // nh
        q, k, v = qkv.reshape(-1, 3, nh, hd).permute(1, 2, 0, 3)
        a = torch.softmax((q @ k.transpose(-1, -2)) * hd ** -0.5, dim=-1) @ v
        a = a.transpose(0, 1).reshape(-1, D) @ blk.attn.proj.weight.T + blk.attn.proj.bias
        ls1 = blk.ls1.gamma if hasattr(blk.ls1, "gamma") else 1.0
        x = x + ls1 * a
        h = F.layer_norm(x, (D,), blk.norm2.weight, blk.norm2.bias, 1e-6)
        h = blk.mlp.fc2(blk.mlp.act(blk.mlp.fc1(h)))
        ls2 = blk.ls2.gamma if hasattr(blk.ls2, "gamma") else 1.0
        x = x + ls2 * h
        if i == len(m.blocks) - 2:
            return x[npre:]
    raise AssertionError


def tower_features(m: VisionTransformer, px: torch.Tensor, check: bool) -> torch.Tensor:
    (out,) = m.get_intermediate_layers(px[None], n={len(m.blocks) - 2})  # what OpenVLA calls
    out = out[0]
    assert out.shape == (N_PATCHES, m.embed_dim)
    if check:
        ref = manual_vit_features(m, px)
        err = (out - ref).abs().max().item()
        assert err < 1e-4 * max(1.0, ref.abs().max().item()), err
    return out


def margins_of(logits: torch.Tensor) -> float:
    p = torch.softmax(logits.double(), dim=-1)
    top = torch.topk(p, 2).values
    return (top[0] - top[1]).item()


def bin_centers() -> np.ndarray:
    bins = np.linspace(-1, 1, N_BINS)
    return (bins[:-1] + bins[1:]) / 2.0


def detokenize(token_ids: list[int], stats: dict) -> list[float]:
    idx = np.clip(V - np.asarray(token_ids) - 1, 0, bin_centers().shape[0] - 1)
    a = bin_centers()[idx]
    mask = np.asarray(stats["mask"], dtype=bool)
    hi, lo = np.asarray(stats["q99"]), np.asarray(stats["q01"])
    return np.where(mask, 0.5 * (a + 1) * (hi - lo) + lo, a).tolist()


# transformers >= 5.x renamed `past_key_values` to `cache`
_CACHE_KW = "cache" if "cache" in inspect.signature(LlamaForCausalLM.forward).parameters else "past_key_values"


def _cache_of(out):
    c = getattr(out, "cache", None)
    return c if c is not None else out.past_key_values


@torch.no_grad()
def run_model(towers, proj, llm, frame: np.ndarray, ids: list[int], spec: dict, check: bool = False) -> dict:
    px = pixel_values(frame, spec["towers"])
    feats = []
    for i, m in enumerate(towers):
        feats.append(tower_features(m, px[3 * i:3 * i + 3], check))
    vis = torch.cat(feats, dim=-1)
    pr = proj(vis)
    emb = llm.model.embed_tokens
    te = emb(torch.tensor(ids))
    x = torch.cat([te[:1], pr, te[1:]], dim=0)[None]
    L = x.shape[1]
    out = llm(inputs_embeds=x, position_ids=torch.arange(L)[None], use_cache=True)
    logits, pkv = out.logits[0, -1], _cache_of(out)
    toks, step_logits = [], []
    for t in range(ACTION_DIM):
        step_logits.append(logits.clone())
        tok = int(torch.argmax(logits))
        toks.append(tok)
        if t == ACTION_DIM - 1:
            break
        out = llm(inputs_embeds=emb(torch.tensor([[tok]])), position_ids=torch.tensor([[L + t]]), use_cache=True,
                  **{_CACHE_KW: pkv})
        logits, pkv = out.logits[0, -1], _cache_of(out)
    step_logits = torch.stack(step_logits)
    if check:  # no-cache recomputation of every step
        seq = x
        for t in range(ACTION_DIM):
            full = llm(inputs_embeds=seq, position_ids=torch.arange(seq.shape[1])[None], use_cache=False).logits[0, -1]
            err = (full - step_logits[t]).abs().max().item()
            assert err < 1e-4, err
            assert int(torch.argmax(full)) == toks[t]
            seq = torch.cat([seq, emb(torch.tensor([[toks[t]]]))], dim=1)
    return dict(pixel_values=px, features=feats, vision_features=vis, projector=pr, step_logits=step_logits,
                tokens=toks)


def evaluate(outs: list[dict], temp: float = 1.0) -> dict:
    steps = [[margins_of(o["step_logits"][t] * temp) for t in range(ACTION_DIM)] for o in outs]
    tuples = [tuple(o["tokens"]) for o in outs]
    all_toks = [t for tp in tuples for t in tp]
    return dict(
        tuples=tuples,
        step_margins=steps,
        frame_margins=[float(np.mean(s)) for s in steps],
        mean_margin=float(np.mean(steps)),
        min_margin=float(np.min(steps)),
        action_frac=float(np.mean([256 <= t < 512 for t in all_toks])),
        distinct=len(set(tuples[i] for i in (0, 1, 2, 4, 5))),
        within=[len(set(tp)) for tp in tuples],
    )


def calibrate_temperature(outs: list[dict]) -> float:
    """Pick a scalar for lm_head so the mean margin hits the target (argmax invariant)."""
    lo, hi = math.log(1e-3), math.log(1e3)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if evaluate(outs, math.exp(mid))["mean_margin"] < TARGET_MEAN_MARGIN:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def acceptable(ev: dict, min_margin: float) -> bool:
    # no </s> (HF generate would stop on it) and the repeated frame decodes identically
    no_eos = all(2 not in tp for tp in ev["tuples"])
    return (no_eos and ev["distinct"] == 5 and ev["tuples"][2] == ev["tuples"][3] and min(ev["within"]) >= 3
            and ev["action_frac"] >= MIN_ACTION_FRAC and ev["min_margin"] >= min_margin
            and 0.2 <= ev["mean_margin"] <= 0.8
            and max(ev["frame_margins"]) - min(ev["frame_margins"]) >= 0.1)


def search_weights(name: str, spec: dict, frames, ids) -> tuple[dict, int, float]:
    for trial in range(MAX_SEED_TRIES):
        seed = spec["seed"] + trial
        sd = random_state(spec, seed, KNOBS)
        outs = [run_model(*from_openvla_state(sd, spec), f, ids, spec) for f in frames]
        ev0 = evaluate(outs)
        if ev0["distinct"] < 5 or min(ev0["within"]) < 3 or ev0["action_frac"] < MIN_ACTION_FRAC:
            continue
        temp = calibrate_temperature(outs)
        if not acceptable(evaluate(outs, temp), SEARCH_MIN_STEP_MARGIN):
            continue
        # bake the temperature into lm_head (in float32, then round to the storage dtype) and re-check
        key = "language_model.lm_head.weight"
        sd[key] = (sd[key].to(torch.float32) * temp).to(sd[key].dtype).contiguous()
        outs = [run_model(*from_openvla_state(sd, spec), f, ids, spec) for f in frames]
        if not acceptable(evaluate(outs), SEARCH_MIN_STEP_MARGIN):
            continue
        print(f"[{name}] seed {seed} accepted after {trial + 1} tries (lm_head temperature {temp:.4f})")
        return sd, seed, temp
    raise SystemExit(f"[{name}] no acceptable weights in {MAX_SEED_TRIES} tries; retune KNOBS")
