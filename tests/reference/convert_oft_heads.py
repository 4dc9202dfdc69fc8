#!/usr/bin/env python3
"""Convert OpenVLA-OFT's published head checkpoints to safetensors, by hand.

OFT publishes the action head and the proprio projector next to the VLA as plain torch state dicts
saved from DDP-wrapped modules, e.g.

    action_head--150000_checkpoint.pt        (L1RegressionActionHead: model.layer_norm1.*, model.fc1.*, ...)
    proprio_projector--150000_checkpoint.pt  (ProprioProjector: fc1.*, fc2.*)

Their keys carry DDP's ``module.`` prefix.  This script strips it (as OFT's ``load_component_state_dict``
does), checks the key set, and writes

    <out>/action_head.safetensors
    <out>/proprio_projector.safetensors

Usage (from the repository root):

    /work/venvs/ref/bin/python tests/reference/convert_oft_heads.py \
        --action-head action_head--150000_checkpoint.pt \
        --proprio-projector proprio_projector--150000_checkpoint.pt \
        --out /path/to/checkpoint-dir [--dtype keep|float32|bfloat16]

Either input may be omitted.  The dtype is kept by default (the published files are bf16).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import torch
from safetensors.torch import save_file

ACTION_HEAD_KEY = re.compile(
    r"^model\.(layer_norm1|fc1|layer_norm2|fc2|mlp_resnet_blocks\.\d+\.ffn\.[01])\.(weight|bias)$")
PROPRIO_KEYS = {"fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"}
DTYPES = {"keep": None, "float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def load_component_state_dict(path: Path) -> dict[str, torch.Tensor]:
    sd = torch.load(str(path), map_location="cpu", weights_only=True)
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    out = {}
    for k, v in sd.items():
        if k.startswith("module."):
            k = k[len("module."):]
        if k in out:
            raise SystemExit(f"{path}: duplicate key after stripping 'module.': {k}")
        out[k] = v
    return out


def check_action_head(sd: dict[str, torch.Tensor]) -> None:
    bad = [k for k in sd if not ACTION_HEAD_KEY.match(k)]
    if bad:
        raise SystemExit(f"unexpected action-head keys: {bad}")
    for k in ("model.layer_norm1.weight", "model.fc1.weight", "model.layer_norm2.weight", "model.fc2.weight"):
        if k not in sd:
            raise SystemExit(f"missing action-head key {k}")
    blocks = sorted({int(k.split(".")[2]) for k in sd if k.startswith("model.mlp_resnet_blocks.")})
    if blocks != list(range(len(blocks))):
        raise SystemExit(f"non-contiguous mlp_resnet_blocks: {blocks}")
    d_in = sd["model.fc1.weight"].shape[1]
    assert sd["model.layer_norm1.weight"].shape == (d_in,)
    hid = sd["model.fc1.weight"].shape[0]
    for b in blocks:
        assert sd[f"model.mlp_resnet_blocks.{b}.ffn.1.weight"].shape == (hid, hid)
    assert sd["model.fc2.weight"].shape[1] == hid


def check_proprio(sd: dict[str, torch.Tensor]) -> None:
    if set(sd) != PROPRIO_KEYS:
        raise SystemExit(f"unexpected proprio-projector keys: {sorted(sd)}")
    assert sd["fc2.weight"].shape[1] == sd["fc1.weight"].shape[0]


def convert(src: Path, dst: Path, kind: str, dtype: str = "keep") -> dict[str, torch.Tensor]:
    sd = load_component_state_dict(src)
    (check_action_head if kind == "action_head" else check_proprio)(sd)
    dt = DTYPES[dtype]
    sd = {k: (v if dt is None else v.to(dt)).detach().contiguous() for k, v in sorted(sd.items())}
    dst.parent.mkdir(parents=True, exist_ok=True)
    save_file(sd, str(dst), metadata={"format": "pt"})
    return sd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--action-head", type=Path)
    ap.add_argument("--proprio-projector", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--dtype", choices=sorted(DTYPES), default="keep")
    a = ap.parse_args()
    if a.action_head is None and a.proprio_projector is None:
        ap.error("nothing to convert")
    if a.action_head is not None:
        sd = convert(a.action_head, a.out / "action_head.safetensors", "action_head", a.dtype)
        print(f"action_head.safetensors: {len(sd)} tensors")
    if a.proprio_projector is not None:
        sd = convert(a.proprio_projector, a.out / "proprio_projector.safetensors", "proprio", a.dtype)
        print(f"proprio_projector.safetensors: {len(sd)} tensors")


if __name__ == "__main__":
    main()
