"""What a fixture checkpoint holds besides its weights' values: config.json, preprocessor_config.json,
norm stats, and the safetensors files (sharded or not) written and read back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from fixture_spec import IMG, LLM, N_BINS, PAD_ID, PAD_TO, PATCH, TEXT_VOCAB, TOWERS

def stats_entry(q01, q99, n_transitions, n_trajectories, proprio_scale):
    q01, q99 = np.asarray(q01, dtype=np.float64), np.asarray(q99, dtype=np.float64)
    mid, half = (q01 + q99) / 2, (q99 - q01) / 2

    def r(a):
        return [round(float(v), 6) for v in a]

    mask = [True] * 6 + [False]
    action = dict(mean=r(mid + 0.05 * half), std=r(0.4 * half), max=r(q99 + 0.3 * half), min=r(q01 - 0.3 * half),
                  q01=r(q01), q99=r(q99), mask=mask)
    p = np.arange(1, 8, dtype=np.float64) * proprio_scale
    proprio = dict(mean=r(0.1 * p), std=r(0.5 * p), max=r(2 * p), min=r(-2 * p), q01=r(-1.5 * p), q99=r(1.5 * p),
                   mask=mask)
    return dict(action=action, proprio=proprio, num_transitions=n_transitions, num_trajectories=n_trajectories)


BRIDGE_LIKE = stats_entry([-0.0289, -0.0417, -0.0260, -0.0807, -0.0924, -0.2070, 0.0],
                          [0.0283, 0.0409, 0.0402, 0.0812, 0.0783, 0.2073, 1.0], 2135463, 60064, 0.0)
FIXTURE_CFG = stats_entry([-0.05, -0.07, -0.03, -0.25, -0.15, -0.5, 0.0],
                          [0.06, 0.05, 0.09, 0.2, 0.3, 0.45, 1.0], 12345, 67, 0.01)
FIXTURE_DS = stats_entry([-0.11, -0.02, -0.08, -0.4, -0.05, -0.9, 0.0],
                         [0.03, 0.12, 0.01, 0.1, 0.35, 0.2, 1.0], 23456, 89, 0.02)
UNNORM_KEY = "fixture_dataset"


def openvla_config(spec: dict) -> dict:
    fused = len(spec["towers"]) == 2
    text = dict(model_type="llama", vocab_size=TEXT_VOCAB, hidden_size=LLM["hidden_size"],
                intermediate_size=LLM["intermediate_size"], num_hidden_layers=LLM["num_hidden_layers"],
                num_attention_heads=LLM["num_attention_heads"], num_key_value_heads=spec["kv_heads"],
                rms_norm_eps=LLM["rms_norm_eps"], rope_theta=LLM["rope_theta"],
                max_position_embeddings=LLM["max_position_embeddings"], pad_token_id=PAD_ID,
                torch_dtype=spec["dtype"])
    if spec["omit_rms_eps"]:
        del text["rms_norm_eps"]
    vcfgs = []
    for tid, act in zip(spec["towers"], spec["acts"]):
        t = TOWERS[tid]
        vcfgs.append(dict(embed_dim=t["embed_dim"], depth=t["depth"], num_heads=t["num_heads"],
                          mlp_hidden_dim=t["mlp_hidden_dim"], patch_size=PATCH, image_size=IMG,
                          num_reg_tokens=t["num_reg_tokens"], class_token=t["class_token"],
                          layer_scale=t["layer_scale"], act_layer=act))
    norm_stats = {"bridge_orig": BRIDGE_LIKE, UNNORM_KEY: FIXTURE_CFG} if spec["dataset_statistics"] \
        else {UNNORM_KEY: FIXTURE_CFG}
    return {
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                     "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
        "model_type": "openvla",
        "arch_specifier": "no-align+fused-gelu-mlp" if fused else "no-align+gelu-mlp",
        "vision_backbone_id": "tiny-dinosiglip-224px" if fused else "tiny-siglip-224px",
        "timm_model_ids": list(spec["towers"]),
        "timm_override_act_layers": [None] * len(spec["towers"]),
        "image_sizes": [IMG] * len(spec["towers"]),
        "image_resize_strategy": "resize-naive",
        "use_fused_vision_backbone": fused,
        "llm_backbone_id": "llama2-7b-pure",
        "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "llm_max_length": 2048,
        "n_action_bins": N_BINS,
        "pad_to_multiple_of": PAD_TO,
        "pad_token_id": PAD_ID,
        "output_projector_states": False,
        "norm_stats": norm_stats,
        "text_config": text,
        "torch_dtype": spec["dtype"],
        "vision_configs": vcfgs,
    }


def preprocessor_config(spec: dict) -> dict:
    n = len(spec["towers"])
    means = [list(TOWERS[t]["mean"]) for t in spec["towers"]]
    stds = [list(TOWERS[t]["std"]) for t in spec["towers"]]
    return {
        "auto_map": {"AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
                     "AutoProcessor": "processing_prismatic.PrismaticProcessor"},
        "image_processor_type": "PrismaticImageProcessor",
        "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, IMG, IMG]] * n,
        "interpolations": ["bicubic"] * n,
        "means": means,
        "processor_class": "PrismaticProcessor",
        "stds": stds,
        "tvf_crop_params": [{"output_size": [IMG, IMG]}] * n,
        "tvf_do_letterbox": False,
        "tvf_letterbox_fill": None,
        # NB: the published openvla-7b file has bf16-rounded values here; the fixture keeps them equal to
        # means/stds so that either reading gives the same pixel values.
        "tvf_normalize_params": [{"inplace": False, "mean": m, "std": s} for m, s in zip(means, stds)],
        "tvf_resize_params": [{"antialias": True, "interpolation": 3, "max_size": None, "size": [IMG, IMG]}] * n,
        "use_fused_vision_backbone": n == 2,
    }


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n")


def tensor_bytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


def write_weights(d: Path, sd: dict[str, torch.Tensor], sharded: bool) -> None:
    sd = {k: sd[k].contiguous() for k in sorted(sd)}
    meta = {"format": "pt"}
    if not sharded:
        save_file(sd, str(d / "model.safetensors"), metadata=meta)
        return
    # shard 1: vision backbone, projector, embed_tokens and the first half of the LLM layers; shard 2: the rest
    half = LLM["num_hidden_layers"] // 2

    def in_first(k: str) -> bool:
        if k.startswith(("vision_backbone.", "projector.", "language_model.model.embed_tokens.")):
            return True
        if k.startswith("language_model.model.layers."):
            return int(k.split(".")[3]) < half
        return False

    names = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    shards = [{k: v for k, v in sd.items() if in_first(k)}, {k: v for k, v in sd.items() if not in_first(k)}]
    weight_map = {}
    for fname, shard in zip(names, shards):
        assert shard
        save_file(shard, str(d / fname), metadata=meta)
        weight_map.update({k: fname for k in shard})
    write_json(d / "model.safetensors.index.json",
               {"metadata": {"total_size": sum(tensor_bytes(v) for v in sd.values())},
                "weight_map": dict(sorted(weight_map.items()))})


def read_weights(d: Path) -> dict[str, torch.Tensor]:
    idx = d / "model.safetensors.index.json"
    if not idx.exists():
        return load_file(str(d / "model.safetensors"))
    index = json.loads(idx.read_text())
    sd = {}
    for fname in sorted(set(index["weight_map"].values())):
        part = load_file(str(d / fname))
        for k, v in part.items():
            assert index["weight_map"][k] == fname and k not in sd
            sd[k] = v
    assert set(sd) == set(index["weight_map"]), "index does not cover exactly the stored tensors"
    assert index["metadata"]["total_size"] == sum(tensor_bytes(v) for v in sd.values())
    return sd
