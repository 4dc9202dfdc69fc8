#!/usr/bin/env python3
"""Golden-fixture generator for the OpenVLA-OFT variant (tests/fixtures/tiny-oft).

Run by hand from the repository root, after make_fixtures.py (it reads frames/frame_00k.png):

    /work/venvs/ref/bin/python tests/reference/make_oft_fixtures.py

Writes tests/fixtures/tiny-oft/** and tests/fixtures/frames/wrist_00k.png.  Deterministic.

The VLA has the shapes of tiny-sharded (fused dino/siglip-like towers, 64-d 4-layer Llama, vocab 576) and
is built with make_fixtures.py's pieces.  The reference follows moojink/openvla-oft's
``OpenVLAForActionPrediction.predict_action`` (L1-regression / discrete parallel decoding, no diffusion,
no FiLM):

* input ids: prompt (BOS ... "Out:" "▁") + ACTION_DIM*CHUNK placeholder ids (1) + stop id (2); the
  placeholder embeddings are zeroed, the stop token's is kept;
* pixel values: [third-person image (6 ch), wrist image (6 ch)] -> per image both towers, concatenated on
  features -> 256 patches per image, image 1 then image 2 -> projector -> 512 rows;
* proprio: q01/q99 bounds normalisation (mask honoured, clip to [-1, 1]) -> ProprioProjector -> 1 row
  appended after the patches;
* LLM rows: [emb(BOS)] + 512 patches + proprio + emb(ids[1:]); one forward pass with fully
  bidirectional attention (4-D additive zero mask), positions 0..N-1;
* both heads read the SAME slice  NUM_PATCHES + NUM_PROMPT_TOKENS : ... + 56  (NUM_PATCHES = 513,
  NUM_PROMPT_TOKENS = P - 1), i.e. the last prompt token and the first 55 placeholders -- exactly as
  OFT's ``_regression_or_discrete_prediction`` (and its training code, which reads ``hidden[:, p:-1]``
  against the labels shifted by one): discrete = argmax of the logits there; L1 = MLPResNet on the final
  (normed) hidden states there, reshaped (CHUNK, ACTION_DIM * D);
* un-normalisation: 0.5 * (a + 1) * (q99 - q01 + 1e-8) + q01 where mask (OFT's form).

The hidden states / L1 output at the placeholder positions themselves (one further) are stored in the
intermediates as ``placeholder_hidden`` / ``l1_normalized_at_placeholders`` for diagnosis only.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_fixtures as mf  # noqa: E402  (sets torch threads / determinism)

ROOT = mf.ROOT
FIX = mf.FIX
OUT = FIX / "tiny-oft"
FRAMES = FIX / "frames"
N_FRAMES = mf.N_FRAMES
IMG = mf.IMG
PATCH = mf.PATCH

ACTION_DIM = 7
CHUNK = 8
N_ACT = ACTION_DIM * CHUNK  # 56
PROPRIO_DIM = 8
N_IMAGES = 2
PLACEHOLDER_ID = 1
STOP_ID = 2
HIDDEN = mf.LLM["hidden_size"]
UNNORM_KEY = "libero_spatial_no_noops"

SPEC = dict(mf.VARIANTS["tiny-sharded"], sharded=False, seed=7000)

OFT_CONFIG = {"num_images_in_input": N_IMAGES, "chunk_size": CHUNK, "action_dim": ACTION_DIM,
              "proprio_dim": PROPRIO_DIM, "use_proprio": True, "action_head": "l1_regression"}

# acceptance thresholds
MIN_ROW_MARGIN = 1e-3  # asserted on the written fixture
SEARCH_MIN_ROW_MARGIN = 4e-3  # head-room for the seed search
TARGET_MEAN_MARGIN = 0.45
MIN_ACTION_FRAC = 0.8
MIN_WITHIN = 12  # distinct token ids among a frame's 56
MIN_L1_FRAME_DIFF = 0.05  # max |delta| of normalised L1 actions between any two distinct frames
MAX_SEED_TRIES = 300

HEAD_KNOBS = dict(pp_fc1=1.5, pp_fc2=1.0, ah_fc1=1.5, ah_block=1.0)


# ----------------------------------------------------------------------------
# norm stats, proprio
# ----------------------------------------------------------------------------

def r6(a):
    return [round(float(v), 6) for v in a]


def stats_block(q01, q99, mask):
    q01, q99 = np.asarray(q01, dtype=np.float64), np.asarray(q99, dtype=np.float64)
    mid, half = (q01 + q99) / 2, (q99 - q01) / 2
    return dict(mean=r6(mid + 0.05 * half), std=r6(0.4 * half), max=r6(q99 + 0.3 * half),
                min=r6(q01 - 0.3 * half), q01=r6(q01), q99=r6(q99), mask=list(mask))


ACTION_STATS = stats_block([-0.7446, -0.7232, -0.8964, -0.0997, -0.1505, -0.2143, -1.0],
                           [0.9375, 0.8679, 0.9375, 0.1312, 0.1757, 0.1436, 1.0], [True] * 6 + [False])
# LIBERO-like 8-D state: eef xyz, axis-angle (3), two gripper finger joints.  OFT's published proprio stats
# carry no mask (normalize_proprio then uses all-True); the fixture stores an all-True one.
PROPRIO_STATS = stats_block([-0.48, -0.31, 0.02, 2.55, -0.62, -0.55, 0.001, -0.040],
                            [0.14, 0.35, 1.28, 3.30, 0.88, 0.42, 0.040, -0.001], [True] * PROPRIO_DIM)
NORM_STATS = {UNNORM_KEY: dict(action=ACTION_STATS, proprio=PROPRIO_STATS, num_transitions=52970,
                               num_trajectories=432)}

# raw proprio per frame (frame 3 repeats frame 2; frame 0 dim 6 below q01, frame 5 dim 0 above q99 -> clipped)
PROPRIO_RAW = [
    [-0.21, 0.05, 0.62, 3.05, 0.12, -0.08, 0.0005, -0.030],
    [-0.15, 0.08, 0.55, 3.01, 0.20, -0.02, 0.012, -0.025],
    [-0.06, 0.13, 0.47, 2.96, 0.31, 0.05, 0.021, -0.018],
    [-0.06, 0.13, 0.47, 2.96, 0.31, 0.05, 0.021, -0.018],
    [0.04, 0.19, 0.38, 2.90, 0.43, 0.13, 0.030, -0.010],
    [0.17, 0.26, 0.30, 2.83, 0.57, 0.22, 0.038, -0.004],
]


def normalize_proprio(x, st) -> np.ndarray:
    """OFT's experiments/robot/openvla_utils.normalize_proprio (BOUNDS_Q99)."""
    x = np.asarray(x, dtype=np.float64)
    hi, lo = np.asarray(st["q99"]), np.asarray(st["q01"])
    mask = np.asarray(st.get("mask", [True] * len(st["q01"])), dtype=bool)
    return np.clip(np.where(mask, 2 * (x - lo) / (hi - lo + 1e-8) - 1, x), -1.0, 1.0)


def unnormalize(a: np.ndarray, st) -> np.ndarray:
    """OFT's _unnormalize_actions (BOUNDS_Q99)."""
    hi, lo = np.asarray(st["q99"]), np.asarray(st["q01"])
    mask = np.asarray(st.get("mask", [True] * len(st["q01"])), dtype=bool)
    return np.where(mask, 0.5 * (a + 1) * (hi - lo + 1e-8) + lo, a)


# ----------------------------------------------------------------------------
# wrist images
# ----------------------------------------------------------------------------

# (finger-pair centre x, finger gap, block y) per frame; frame 3 repeats frame 2
WRIST_POSE = [(100, 70, 28), (106, 64, 40), (112, 58, 52), (112, 58, 52), (118, 52, 64), (124, 46, 76)]


def wrist_background() -> np.ndarray:
    y, x = np.mgrid[0:IMG, 0:IMG].astype(np.float64)
    r = 70 + 60 * (1 - y / IMG) + 12 * np.sin(x / 5.0 + y / 13.0)
    g = 80 + 45 * x / IMG + 10 * np.cos(y / 9.0)
    b = 105 + 35 * np.sin((x - y) / 23.0) + 15 * y / IMG
    img = np.stack([r, g, b], axis=-1)
    checker = ((x.astype(int) // 28 + y.astype(int) // 28) % 2 == 0)
    img[checker] *= 0.82
    diag = ((x + y).astype(int) % 37) < 3
    img[diag] = img[diag] * 0.6 + np.array([60.0, 50.0, 20.0])
    ring = np.abs(np.hypot(x - 60, y - 170) - 30) < 4
    img[ring] = [210.0, 205.0, 190.0]
    rng = np.random.default_rng(20250214)
    img = np.floor(img) + rng.integers(-2, 3, size=(IMG, IMG, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def paint_wrist(bg: np.ndarray, cx: int, gap: int, by: int) -> np.ndarray:
    out = bg.astype(np.float64).copy()
    y, x = np.mgrid[0:IMG, 0:IMG].astype(np.float64)
    # target block (red, seen from above, growing as it approaches)
    s = 30 + (by - 28) // 4
    bx0, by0 = cx - s // 2, by
    blk = (x >= bx0) & (x < bx0 + s) & (y >= by0) & (y < by0 + s)
    out[blk] = np.stack([215 - 0.6 * (y[blk] - by0), 40 + 0.8 * (x[blk] - bx0), 45 + 0 * x[blk]], axis=-1)
    sticker = (x - (bx0 + s * 0.65)) ** 2 + (y - (by0 + s * 0.3)) ** 2 < (s * 0.15) ** 2
    out[sticker] = [240, 220, 40]
    # gripper palm: a dark bar at the bottom
    palm = (y >= 192) & (np.abs(x - cx) < gap // 2 + 26)
    out[palm] = np.stack([55 + 20 * np.sin(x[palm] / 3.0), 58 + 0 * x[palm], 64 + 0 * x[palm]], axis=-1)
    # two fingers rising from the palm, with a metallic highlight and rubber tips
    for side in (-1, 1):
        fx = cx + side * (gap // 2 + 8)
        fin = (np.abs(x - fx) < 9) & (y >= 120) & (y < 192)
        shade = 120 + 70 * np.cos((x - fx) / 9.0 * 1.5)
        out[fin] = np.stack([shade[fin], shade[fin] + 5, shade[fin] + 12], axis=-1)
        tip = (np.abs(x - fx) < 9) & (y >= 120) & (y < 132)
        out[tip] = [35, 35, 38]
    return np.clip(np.floor(out), 0, 255).astype(np.uint8)


def make_wrist_frames() -> list[np.ndarray]:
    bg = wrist_background()
    for i, (cx, gap, by) in enumerate(WRIST_POSE):
        path = FRAMES / f"wrist_{i:03d}.png"
        if i == 3:
            shutil.copyfile(FRAMES / "wrist_002.png", path)
        else:
            mf.save_png(paint_wrist(bg, cx, gap, by), path)
    assert (FRAMES / "wrist_002.png").read_bytes() == (FRAMES / "wrist_003.png").read_bytes()
    return [read_png(FRAMES / f"wrist_{i:03d}.png") for i in range(N_FRAMES)]


def read_png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        assert im.mode == "RGB" and im.size == (IMG, IMG), path
        return np.asarray(im, dtype=np.uint8).copy()


# ----------------------------------------------------------------------------
# heads
# ----------------------------------------------------------------------------

class ProprioProjector(nn.Module):
    """prismatic/models/projectors.py"""

    def __init__(self, llm_dim: int, proprio_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim, bias=True)
        self.fc2 = nn.Linear(llm_dim, llm_dim, bias=True)
        self.act_fn1 = nn.GELU()

    def forward(self, x):
        return self.fc2(self.act_fn1(self.fc1(x)))


class MLPResNetBlock(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x):
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    def __init__(self, num_blocks, input_dim, hidden_dim, output_dim):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x):
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for b in self.mlp_resnet_blocks:
            x = b(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """prismatic/models/action_heads.py (input_dim = hidden_dim = llm_dim)."""

    def __init__(self, input_dim, hidden_dim, action_dim):
        super().__init__()
        self.model = MLPResNet(num_blocks=2, input_dim=input_dim * ACTION_DIM, hidden_dim=hidden_dim,
                               output_dim=action_dim)

    def predict_action(self, h):  # h: (B, CHUNK*ACTION_DIM, D)
        return self.model(h.reshape(h.shape[0], CHUNK, -1))


def manual_head(sd: dict[str, torch.Tensor], h: torch.Tensor) -> torch.Tensor:
    """Independent L1 head from the state dict: (56, D) -> (CHUNK, ACTION_DIM)."""
    x = h.reshape(CHUNK, -1)
    x = F.layer_norm(x, (x.shape[-1],), sd["model.layer_norm1.weight"], sd["model.layer_norm1.bias"], 1e-5)
    x = torch.relu(x @ sd["model.fc1.weight"].T + sd["model.fc1.bias"])
    for b in range(2):
        p = f"model.mlp_resnet_blocks.{b}.ffn."
        y = F.layer_norm(x, (x.shape[-1],), sd[p + "0.weight"], sd[p + "0.bias"], 1e-5)
        x = x + torch.relu(y @ sd[p + "1.weight"].T + sd[p + "1.bias"])
    x = F.layer_norm(x, (x.shape[-1],), sd["model.layer_norm2.weight"], sd["model.layer_norm2.bias"], 1e-5)
    return x @ sd["model.fc2.weight"].T + sd["model.fc2.bias"]


def random_heads(seed: int, kn: dict) -> tuple[ProprioProjector, L1RegressionActionHead]:
    g = torch.Generator().manual_seed(seed * 7919 + 13)
    torch.manual_seed(seed + 1)

    def randn(*s):
        return torch.randn(s, generator=g, dtype=torch.float32)

    pp = ProprioProjector(HIDDEN, PROPRIO_DIM).eval()
    ah = L1RegressionActionHead(HIDDEN, HIDDEN, ACTION_DIM).eval()
    with torch.no_grad():
        pp.fc1.weight.copy_(randn(HIDDEN, PROPRIO_DIM) * kn["pp_fc1"] / math.sqrt(PROPRIO_DIM))
        pp.fc1.bias.copy_(0.1 * randn(HIDDEN))
        pp.fc2.weight.copy_(randn(HIDDEN, HIDDEN) * kn["pp_fc2"] / math.sqrt(HIDDEN))
        pp.fc2.bias.copy_(0.05 * randn(HIDDEN))
        for name, p in sorted(ah.named_parameters()):
            if name.endswith("weight") and p.ndim == 1:  # LayerNorm
                p.copy_(1.0 + 0.1 * randn(*p.shape))
            elif name.endswith("bias"):
                p.copy_(0.05 * randn(*p.shape))
            else:
                gain = kn["ah_fc1"] if name == "model.fc1.weight" else kn["ah_block"]
                p.copy_(randn(*p.shape) * gain / math.sqrt(p.shape[1]))
    return pp, ah


# ----------------------------------------------------------------------------
# reference computation
# ----------------------------------------------------------------------------

def layout(P: int) -> dict:
    """Indices in the multimodal sequence (P = prompt length incl. BOS and the trailing '▁')."""
    n_patches = mf.N_PATCHES * N_IMAGES  # 512
    num_patches = n_patches + 1  # OFT's NUM_PATCHES (incl. the proprio row)
    num_prompt_tokens = P - 1  # OFT's NUM_PROMPT_TOKENS
    start = num_patches + num_prompt_tokens  # = index of the last prompt token ('▁')
    d = dict(bos=0, patches=[1, 1 + n_patches], proprio=1 + n_patches, prompt_text=[2 + n_patches, 2 + n_patches + P - 1],
             placeholders=[2 + n_patches + P - 1, 2 + n_patches + P - 1 + N_ACT], stop=2 + n_patches + P - 1 + N_ACT,
             n=3 + n_patches + P - 1 + N_ACT, read=[start, start + N_ACT], NUM_PATCHES=num_patches,
             NUM_PROMPT_TOKENS=num_prompt_tokens)
    assert d["prompt_text"][1] - 1 == start  # the read slice starts at the last prompt token
    assert d["placeholders"][0] == start + 1
    return d


def full_ids(ids: list[int]) -> list[int]:
    return ids + [PLACEHOLDER_ID] * N_ACT + [STOP_ID]


def bidirectional_mask(n: int) -> torch.Tensor:
    return torch.zeros((1, 1, n, n), dtype=torch.float32)


@torch.no_grad()
def build_inputs(towers, proj, llm, pp, frame, wrist, proprio_norm, ids, check=False):
    px = [mf.pixel_values(img, SPEC["towers"]) for img in (frame, wrist)]  # 2 x (6, 224, 224)
    per_image = []
    for p in px:
        per_image.append(torch.cat([mf.tower_features(m, p[3 * i:3 * i + 3], check) for i, m in enumerate(towers)],
                                   dim=-1))  # (256, 80)
    vis = torch.cat(per_image, dim=0)  # (512, 80): image 1 then image 2
    patches = proj(vis)  # (512, 64)
    if check:  # projector row-wise: per-image projection equals projection of the concatenation
        assert torch.allclose(torch.cat([proj(v) for v in per_image]), patches, atol=1e-6)
    pe = pp(torch.as_tensor(proprio_norm, dtype=torch.float32)[None])[0]  # (64,)
    fid = full_ids(ids)
    P = len(ids)
    emb = llm.model.embed_tokens(torch.tensor(fid))
    act_mask = torch.zeros(len(fid), dtype=torch.bool)
    act_mask[P:P + N_ACT] = True
    emb = emb * ~act_mask[:, None]
    x = torch.cat([emb[:1], patches, pe[None], emb[1:]], dim=0)
    return x, patches, pe


@torch.no_grad()
def llm_forward(llm, x: torch.Tensor, causal: bool = False):
    n = x.shape[0]
    kw = {} if causal else dict(attention_mask=bidirectional_mask(n))
    out = llm(inputs_embeds=x[None], position_ids=torch.arange(n)[None], use_cache=False,
              output_hidden_states=True, **kw)
    return out.hidden_states[-1][0], out.logits[0]


@torch.no_grad()
def run_oft(towers, proj, llm, pp, ah, frame, wrist, proprio_norm, ids, check=False) -> dict:
    L = layout(len(ids))
    x, patches, pe = build_inputs(towers, proj, llm, pp, frame, wrist, proprio_norm, ids, check)
    assert x.shape[0] == L["n"]
    hs, logits = llm_forward(llm, x)
    a, b = L["read"]
    act_hidden, act_logits = hs[a:b], logits[a:b]
    l1 = ah.predict_action(act_hidden[None])[0]  # (8, 7)
    ph = hs[a + 1:b + 1]
    l1_ph = ah.predict_action(ph[None])[0]
    if check:
        # hidden_states[-1] is after the final RMSNorm: lm_head of it reproduces the logits
        assert torch.allclose(llm.lm_head(hs), logits, atol=1e-5)
        assert torch.allclose(manual_head(ah.state_dict(), act_hidden), l1, atol=1e-5)
    return dict(x=x, patches=patches, proprio_embedding=pe, hidden=hs, logits=logits, action_hidden=act_hidden,
                action_logits=act_logits, tokens=[int(t) for t in act_logits.argmax(-1)], l1=l1,
                placeholder_hidden=ph, l1_placeholders=l1_ph)


def manual_llama(llm, x: torch.Tensor) -> torch.Tensor:
    """Independent Llama forward, no mask at all (fully bidirectional); returns the final normed hidden."""
    cfg = llm.config
    nh, nkv, D = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.hidden_size
    hd = D // nh
    n = x.shape[0]
    inv = 1.0 / (mf.LLM["rope_theta"] ** (torch.arange(0, hd, 2, dtype=torch.float32) / hd))
    ang = torch.arange(n, dtype=torch.float32)[:, None] * inv[None]
    cos, sin = torch.cat([ang.cos(), ang.cos()], -1), torch.cat([ang.sin(), ang.sin()], -1)

    def rope(t):  # (h, n, hd)
        t1, t2 = t[..., : hd // 2], t[..., hd // 2:]
        return t * cos + torch.cat([-t2, t1], -1) * sin

    def rms(t, w):
        return w * (t * torch.rsqrt(t.pow(2).mean(-1, keepdim=True) + mf.LLM["rms_norm_eps"]))

    h = x.clone()
    for layer in llm.model.layers:
        a = layer.self_attn
        y = rms(h, layer.input_layernorm.weight)
        q = (y @ a.q_proj.weight.T).reshape(n, nh, hd).transpose(0, 1)
        k = (y @ a.k_proj.weight.T).reshape(n, nkv, hd).transpose(0, 1)
        v = (y @ a.v_proj.weight.T).reshape(n, nkv, hd).transpose(0, 1)
        q, k = rope(q), rope(k)
        k = k.repeat_interleave(nh // nkv, 0)
        v = v.repeat_interleave(nh // nkv, 0)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd), -1) @ v
        h = h + att.transpose(0, 1).reshape(n, D) @ a.o_proj.weight.T
        y = rms(h, layer.post_attention_layernorm.weight)
        m = layer.mlp
        h = h + (F.silu(y @ m.gate_proj.weight.T) * (y @ m.up_proj.weight.T)) @ m.down_proj.weight.T
    return rms(h, llm.model.norm.weight)


@torch.no_grad()
def verify_attention(llm, o: dict, ids: list[int]) -> dict:
    """The 4-D zero mask really gives full bidirectional attention in this transformers version."""
    L = layout(len(ids))
    x = o["x"]
    hs_bi = o["hidden"]
    man = manual_llama(llm, x)
    err_manual = (man - hs_bi).abs().max().item()
    assert err_manual < 1e-4, err_manual
    hs_c, _ = llm_forward(llm, x, causal=True)
    diff_causal = (hs_c - hs_bi).abs().max().item()
    assert diff_causal > 1e-2, diff_causal
    xp = x.clone()
    xp[L["stop"]] += 0.5 * torch.randn(x.shape[1], generator=torch.Generator().manual_seed(1))
    hs_bp, _ = llm_forward(llm, xp)
    hs_cp, _ = llm_forward(llm, xp, causal=True)
    d_bi0 = (hs_bp[0] - hs_bi[0]).abs().max().item()
    d_c0 = (hs_cp[:L["stop"]] - hs_c[:L["stop"]]).abs().max().item()
    assert d_bi0 > 1e-4, d_bi0  # position 0 sees the stop token
    assert d_c0 == 0.0, d_c0  # causal: nothing before the stop token changes
    # the causal run's position 0 attends only to itself
    d_c_first = (hs_c[0] - hs_bi[0]).abs().max().item()
    assert d_c_first > 1e-4
    return dict(manual_max_err=err_manual, causal_vs_bidirectional_max_diff=diff_causal,
                stop_perturb_pos0_diff_bidirectional=d_bi0, stop_perturb_prefix_diff_causal=d_c0)


# ----------------------------------------------------------------------------
# evaluation / search
# ----------------------------------------------------------------------------

def row_margins(logits: torch.Tensor) -> list[float]:
    p = torch.softmax(logits.double(), dim=-1)
    top = torch.topk(p, 2, dim=-1).values
    return (top[:, 0] - top[:, 1]).tolist()


DISTINCT = (0, 1, 2, 4, 5)


def evaluate(outs: list[dict], temp: float = 1.0) -> dict:
    rm = [row_margins(o["action_logits"] * temp) for o in outs]
    tuples = [tuple(o["tokens"]) for o in outs]
    l1 = [o["l1"].numpy() for o in outs]
    l1_diff = min(float(np.abs(l1[i] - l1[j]).max()) for i in DISTINCT for j in DISTINCT if i < j)
    all_t = [t for tp in tuples for t in tp]
    return dict(tuples=tuples, row_margins=rm, frame_margins=[float(np.mean(r)) for r in rm],
                mean_margin=float(np.mean(rm)), min_margin=float(np.min(rm)),
                distinct=len({tuples[i] for i in DISTINCT}), within=[len(set(t)) for t in tuples],
                action_frac=float(np.mean([256 <= t < 512 for t in all_t])), l1_min_frame_diff=l1_diff,
                l1_absmax=float(max(np.abs(a).max() for a in l1)))


def calibrate_temperature(outs: list[dict]) -> float:
    lo, hi = math.log(1e-3), math.log(1e3)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if evaluate(outs, math.exp(mid))["mean_margin"] < TARGET_MEAN_MARGIN:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def acceptable(ev: dict, min_margin: float) -> bool:
    return (ev["distinct"] == 5 and ev["tuples"][2] == ev["tuples"][3] and min(ev["within"]) >= MIN_WITHIN
            and ev["action_frac"] >= MIN_ACTION_FRAC and ev["min_margin"] >= min_margin
            and 0.25 <= ev["mean_margin"] <= 0.75
            and max(ev["frame_margins"]) - min(ev["frame_margins"]) >= 0.05
            and ev["l1_min_frame_diff"] >= MIN_L1_FRAME_DIFF)


def scale_l1_output(ah: L1RegressionActionHead, outs: list[dict], target: float = 0.9) -> float:
    """Scale fc2 (weight and bias) so the largest |normalised L1 action| over the frames is `target`."""
    m = max(float(o["l1"].abs().max()) for o in outs)
    s = target / m
    with torch.no_grad():
        ah.model.fc2.weight.mul_(s)
        ah.model.fc2.bias.mul_(s)
    return s


def run_all(mods, frames, wrists, pnorm, ids, check=False, skip_repeat=False):
    outs = []
    for i in range(N_FRAMES):
        if skip_repeat and i == 3:
            outs.append(outs[2])
            continue
        outs.append(run_oft(*mods, frames[i], wrists[i], pnorm[i], ids, check=check))
    return outs


def search(frames, wrists, pnorm, ids):
    for trial in range(MAX_SEED_TRIES):
        seed = SPEC["seed"] + trial
        sd = mf.random_state(SPEC, seed, mf.KNOBS)
        towers, proj, llm = mf.from_openvla_state(sd, SPEC)
        pp, ah = random_heads(seed, HEAD_KNOBS)
        mods = (towers, proj, llm, pp, ah)
        outs = run_all(mods, frames, wrists, pnorm, ids, skip_repeat=True)
        ev0 = evaluate(outs)
        if ev0["distinct"] < 5 or min(ev0["within"]) < MIN_WITHIN or ev0["action_frac"] < MIN_ACTION_FRAC:
            print(f"  seed {seed}: distinct={ev0['distinct']} within={ev0['within']} "
                  f"frac={ev0['action_frac']:.2f}")
            continue
        temp = calibrate_temperature(outs)
        ev = evaluate(outs, temp)
        if not acceptable(ev, SEARCH_MIN_ROW_MARGIN):
            print(f"  seed {seed}: temp={temp:.3f} min_margin={ev['min_margin']:.4f} "
                  f"spread={max(ev['frame_margins']) - min(ev['frame_margins']):.3f} l1diff={ev['l1_min_frame_diff']:.3f}")
            continue
        key = "language_model.lm_head.weight"
        sd[key] = (sd[key] * temp).contiguous()
        towers, proj, llm = mf.from_openvla_state(sd, SPEC)
        mods = (towers, proj, llm, pp, ah)
        outs = run_all(mods, frames, wrists, pnorm, ids, skip_repeat=True)
        l1_scale = scale_l1_output(ah, outs)
        outs = run_all(mods, frames, wrists, pnorm, ids, skip_repeat=True)
        ev = evaluate(outs)
        if not acceptable(ev, SEARCH_MIN_ROW_MARGIN):
            continue
        print(f"[tiny-oft] seed {seed} accepted after {trial + 1} tries (lm_head temperature {temp:.4f}, "
              f"L1 fc2 scale {l1_scale:.4f})")
        return sd, pp, ah, seed, temp
    raise SystemExit(f"no acceptable weights in {MAX_SEED_TRIES} tries")


# ----------------------------------------------------------------------------
# writing
# ----------------------------------------------------------------------------

def write_heads_via_converter(pp: ProprioProjector, ah: L1RegressionActionHead) -> None:
    """Save the heads as OFT does (DDP state dicts, 'module.' prefix, .pt) and convert with the by-hand
    converter; the fixture's safetensors files are the converter's output."""
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        torch.save({"module." + k: v.detach().clone() for k, v in ah.state_dict().items()},
                   td / "action_head--150000_checkpoint.pt")
        torch.save({"module." + k: v.detach().clone() for k, v in pp.state_dict().items()},
                   td / "proprio_projector--150000_checkpoint.pt")
        subprocess.run([sys.executable, str(ROOT / "tests" / "reference" / "convert_oft_heads.py"),
                        "--action-head", str(td / "action_head--150000_checkpoint.pt"),
                        "--proprio-projector", str(td / "proprio_projector--150000_checkpoint.pt"),
                        "--out", str(OUT)], check=True)
    ah_sd, pp_sd = load_file(str(OUT / "action_head.safetensors")), load_file(str(OUT / "proprio_projector.safetensors"))
    assert set(ah_sd) == set(ah.state_dict()) and all(torch.equal(ah_sd[k], v) for k, v in ah.state_dict().items())
    assert set(pp_sd) == set(pp.state_dict()) and all(torch.equal(pp_sd[k], v) for k, v in pp.state_dict().items())
    expect = {"model.layer_norm1.weight": (448,), "model.fc1.weight": (64, 448), "model.fc2.weight": (7, 64),
              "model.mlp_resnet_blocks.1.ffn.1.weight": (64, 64), "model.mlp_resnet_blocks.0.ffn.0.bias": (64,)}
    assert all(tuple(ah_sd[k].shape) == s for k, s in expect.items()) and len(ah_sd) == 16
    assert tuple(pp_sd["fc1.weight"].shape) == (64, 8) and tuple(pp_sd["fc2.weight"].shape) == (64, 64)


def main() -> None:
    frames = [read_png(FRAMES / f"frame_{i:03d}.png") for i in range(N_FRAMES)]
    wrists = make_wrist_frames()
    tok = mf.make_tokenizer()
    ids, space_id = mf.prompt_ids(tok)
    assert space_id == 289
    L = layout(len(ids))
    print(f"prompt ids ({len(ids)}): {ids}")
    print("layout:", json.dumps(L))
    pnorm = [normalize_proprio(p, PROPRIO_STATS) for p in PROPRIO_RAW]
    assert np.array_equal(pnorm[2], pnorm[3])
    assert pnorm[0][6] == -1.0 and pnorm[5][0] == 1.0  # clipping exercised

    sd, pp, ah, seed, temp = search(frames, wrists, pnorm, ids)

    if OUT.exists():
        shutil.rmtree(OUT)
    (OUT / "reference").mkdir(parents=True)
    sd = {k: sd[k].to(torch.float32).contiguous() for k in sorted(sd)}
    mf.write_weights(OUT, sd, sharded=False)
    cfg = mf.openvla_config(SPEC)
    cfg["norm_stats"] = NORM_STATS
    mf.write_json(OUT / "config.json", cfg)
    mf.write_json(OUT / "preprocessor_config.json", mf.preprocessor_config(SPEC))
    (OUT / "tokenizer.json").write_text(tok.to_str(pretty=True))
    mf.write_json(OUT / "oft_config.json", OFT_CONFIG)
    write_heads_via_converter(pp, ah)

    # ---- reference, from what is on disk ----------------------------------------------------
    sd_disk = mf.read_weights(OUT)
    assert set(sd_disk) == set(sd) and all(torch.equal(sd_disk[k], sd[k]) for k in sd)
    towers, proj, llm = mf.from_openvla_state(sd_disk, SPEC)
    pp2 = ProprioProjector(HIDDEN, PROPRIO_DIM).eval()
    pp2.load_state_dict(load_file(str(OUT / "proprio_projector.safetensors")), strict=True)
    ah2 = L1RegressionActionHead(HIDDEN, HIDDEN, ACTION_DIM).eval()
    ah2.load_state_dict(load_file(str(OUT / "action_head.safetensors")), strict=True)
    cfg_disk = json.loads((OUT / "config.json").read_text())
    st = cfg_disk["norm_stats"][UNNORM_KEY]
    assert prompt_ids_from(OUT) == ids
    pnorm = [normalize_proprio(p, st["proprio"]) for p in PROPRIO_RAW]
    mods = (towers, proj, llm, pp2, ah2)
    outs = run_all(mods, frames, wrists, pnorm, ids, check=True)  # every frame full inference
    ev = evaluate(outs)
    assert acceptable(ev, MIN_ROW_MARGIN), {k: v for k, v in ev.items() if k != "row_margins"}
    for k in ("x", "hidden", "logits", "l1"):
        assert torch.equal(outs[2][k], outs[3][k])
    att = verify_attention(llm, outs[0], ids)
    print("attention checks:", att)

    # sensitivity: the wrist image, the proprio row and the stop token all matter
    o = outs[0]
    alt_w = run_oft(*mods, frames[0], wrists[4], pnorm[0], ids)
    alt_p = run_oft(*mods, frames[0], wrists[0], pnorm[4], ids)
    sens = dict(wrist_l1=float((alt_w["l1"] - o["l1"]).abs().max()),
                wrist_tokens_changed=sum(a != b for a, b in zip(alt_w["tokens"], o["tokens"])),
                proprio_l1=float((alt_p["l1"] - o["l1"]).abs().max()),
                proprio_tokens_changed=sum(a != b for a, b in zip(alt_p["tokens"], o["tokens"])),
                proprio_logits=float((alt_p["action_logits"] - o["action_logits"]).abs().max()))
    print("sensitivity:", sens)
    assert sens["wrist_l1"] > 1e-2 and sens["proprio_l1"] > 1e-3 and sens["proprio_logits"] > 1e-3

    steps = []
    centers = mf.bin_centers()
    for i, o in enumerate(outs):
        t = np.asarray(o["tokens"])
        idx = np.clip(mf.V - t - 1, 0, centers.shape[0] - 1)
        disc = unnormalize(centers[idx].reshape(CHUNK, ACTION_DIM), st["action"])
        l1 = unnormalize(o["l1"].double().numpy(), st["action"])
        steps.append(dict(frame=f"frames/frame_{i:03d}.png", wrist_frame=f"frames/wrist_{i:03d}.png",
                          token_ids=o["tokens"], margin=ev["frame_margins"][i], step_margins=ev["row_margins"][i],
                          discrete_actions=disc.tolist(), l1_actions=l1.tolist(),
                          l1_normalized=o["l1"].double().numpy().tolist()))
    mf.write_json(OUT / "reference" / "reference.json", dict(
        instruction=mf.INSTRUCTION, unnorm_key=UNNORM_KEY, input_ids=ids, space_token_id=space_id,
        placeholder_token_id=PLACEHOLDER_ID, stop_token_id=STOP_ID, layout=L,
        frames=[f"frames/frame_{i:03d}.png" for i in range(N_FRAMES)],
        wrist_frames=[f"frames/wrist_{i:03d}.png" for i in range(N_FRAMES)],
        proprio=PROPRIO_RAW, proprio_normalized=[p.tolist() for p in pnorm], steps=steps))
    o = outs[0]
    inter = dict(patches=o["patches"], proprio_embedding=o["proprio_embedding"], action_hidden=o["action_hidden"],
                 action_logits=o["action_logits"], l1_normalized=o["l1"],
                 placeholder_hidden=o["placeholder_hidden"], l1_normalized_at_placeholders=o["l1_placeholders"])
    inter = {k: v.detach().to(torch.float32).clone().contiguous() for k, v in inter.items()}
    save_file(inter, str(OUT / "reference" / "intermediates.safetensors"), metadata={"format": "pt"})

    print(f"\n[tiny-oft] seed={seed} temp={temp:.4f} mean_margin={ev['mean_margin']:.3f} "
          f"min_row_margin={ev['min_margin']:.4f} action_frac={ev['action_frac']:.2f} within={ev['within']} "
          f"l1_min_frame_diff={ev['l1_min_frame_diff']:.3f}")
    print("frame  first-7-tokens                               margin  min-row  l1_actions[0]")
    for i, s in enumerate(steps):
        print(f"{i:5d}  {str(s['token_ids'][:7]):42s}  {s['margin']:.4f}  {min(s['step_margins']):.4f}  "
              f"{[round(v, 4) for v in s['l1_actions'][0]]}")
    added = [p for p in OUT.rglob("*") if p.is_file()] + sorted(FRAMES.glob("wrist_*.png"))
    for p in added:
        print(f"  {p.relative_to(ROOT)}  {p.stat().st_size}")
    print(f"added size: {sum(p.stat().st_size for p in added) / 1e6:.3f} MB")


def prompt_ids_from(d: Path) -> list[int]:
    return mf.prompt_ids(Tokenizer.from_file(str(d / "tokenizer.json")))[0]


if __name__ == "__main__":
    main()
