"""make_fixtures.py's shapes, variants and acceptance thresholds; importing it makes torch
single-threaded and deterministic, as every fixture generator needs.
"""

from __future__ import annotations

from pathlib import Path

import torch

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)

ROOT = Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures"

N_FRAMES = 6
IMG = 224
PATCH = 14
N_PATCHES = (IMG // PATCH) ** 2  # 256
ACTION_DIM = 7
N_BINS = 256
TEXT_VOCAB = 576  # 512 tokenizer tokens + <PAD>, padded to a multiple of 64
PAD_TO = 64
PAD_ID = 512
V = TEXT_VOCAB - PAD_TO  # 512: OpenVLA's "vocab_size" used for de-tokenisation
INSTRUCTION = "Pick up the Red block and place it in the bowl"
SPACE = "\u2581"

DINO_MEAN, DINO_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)

TOWERS = {
    # dinov2-with-registers-like
    "tiny_vit_dinov2_reg4": dict(
        embed_dim=32, depth=3, num_heads=2, mlp_hidden_dim=64, num_reg_tokens=4, class_token=True,
        layer_scale=True, mean=DINO_MEAN, std=DINO_STD,
    ),
    # siglip-like
    "tiny_vit_siglip": dict(
        embed_dim=48, depth=3, num_heads=3, mlp_hidden_dim=96, num_reg_tokens=0, class_token=False,
        layer_scale=False, mean=SIGLIP_MEAN, std=SIGLIP_STD,
    ),
}

LLM = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4,
           rope_theta=10000.0, max_position_embeddings=512, rms_norm_eps=1e-6)

VARIANTS = {
    "tiny-sharded": dict(
        towers=["tiny_vit_dinov2_reg4", "tiny_vit_siglip"], acts=["gelu", "gelu"], kv_heads=4,
        dtype="float32", sharded=True, omit_rms_eps=False, dataset_statistics=False, seed=1000,
    ),
    "tiny-gqa": dict(
        towers=["tiny_vit_dinov2_reg4", "tiny_vit_siglip"], acts=["gelu", "gelu"], kv_heads=2,
        dtype="float32", sharded=False, omit_rms_eps=True, dataset_statistics=True, seed=2000,
    ),
    "tiny-bf16-single": dict(
        towers=["tiny_vit_siglip"], acts=["gelu_tanh"], kv_heads=4,
        dtype="bfloat16", sharded=False, omit_rms_eps=False, dataset_statistics=False, seed=3000,
    ),
}

# Acceptance thresholds for the tuned weights.
MIN_STEP_MARGIN = 1e-3  # asserted
SEARCH_MIN_STEP_MARGIN = 5e-3  # what the seed search asks for (head-room)
MIN_ACTION_FRAC = 0.8  # fraction of decoded tokens that must be action tokens (256..511)
TARGET_MEAN_MARGIN = 0.45  # temperature calibration target
MAX_SEED_TRIES = 400
