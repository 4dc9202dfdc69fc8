"""The reference modules (timm towers, OpenVLA's projector, transformers' Llama), their controlled
random init and OpenVLA's state-dict naming.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from timm.models.vision_transformer import VisionTransformer
from transformers import LlamaConfig, LlamaForCausalLM

from fixture_spec import IMG, LLM, PAD_ID, PATCH, TEXT_VOCAB, TOWERS

def act_layer(name: str):
    if name == "gelu":
        return nn.GELU
    if name == "gelu_tanh":
        return functools.partial(nn.GELU, approximate="tanh")
    raise ValueError(name)


def make_tower(tid: str, act: str) -> VisionTransformer:
    t = TOWERS[tid]
    kw = dict(img_size=IMG, patch_size=PATCH, embed_dim=t["embed_dim"], depth=t["depth"], num_heads=t["num_heads"],
              mlp_ratio=t["mlp_hidden_dim"] / t["embed_dim"], qkv_bias=True, num_classes=0,
              act_layer=act_layer(act))
    if tid == "tiny_vit_dinov2_reg4":
        kw.update(class_token=True, reg_tokens=4, no_embed_class=True, init_values=1e-5)
    else:
        kw.update(class_token=False, reg_tokens=0, global_pool="map")
    m = VisionTransformer(**kw).eval()
    assert m.blocks[0].mlp.fc1.out_features == t["mlp_hidden_dim"]
    assert m.norm.eps == 1e-6 and m.blocks[0].norm1.eps == 1e-6
    return m


class Projector(nn.Module):
    """OpenVLA PrismaticProjector."""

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


def llama_config(kv_heads: int) -> LlamaConfig:
    cfg = LlamaConfig(vocab_size=TEXT_VOCAB, num_key_value_heads=kv_heads, tie_word_embeddings=False,
                      pad_token_id=PAD_ID, bos_token_id=1, eos_token_id=2, **LLM)
    cfg._attn_implementation = "eager"
    return cfg


def make_llm(kv_heads: int) -> LlamaForCausalLM:
    m = LlamaForCausalLM(llama_config(kv_heads)).eval()
    assert m.config._attn_implementation == "eager"
    return m


# Weight-scale knobs (found by hand so that the outputs depend on the image; see module doc).
# The final lm_head scale is set per variant by calibrate_temperature().
KNOBS = dict(
    vit_patch=2.0,      # patch-embed gain
    vit_pos=0.5,        # pos-embed std
    vit_qk=2.0,         # q/k gain in the towers
    proj=1.5,           # projector gain
    emb=1.0,            # text token-embedding std
    llm_qk=2.5,         # q/k gain in the LLM (peaked attention)
    llm_vo=1.0,
    lm_norm=1.0,        # lm_head row norm (before temperature calibration)
    lm_action=1.3,      # action rows (256..511) are this much longer
)


def init_params(named: dict[str, torch.Tensor], g: torch.Generator, kn: dict, kind: str) -> None:
    """Overwrite every parameter in-place with a controlled random init."""

    def randn(shape):
        return torch.randn(shape, generator=g, dtype=torch.float32)

    def unif(shape, lo, hi):
        return lo + (hi - lo) * torch.rand(shape, generator=g, dtype=torch.float32)

    for name in sorted(named):
        p = named[name]
        shape = p.shape
        leaf = name.split(".")[-1]
        if kind == "vit":
            if name == "patch_embed.proj.weight":
                v = randn(shape) * kn["vit_patch"] / math.sqrt(shape[1] * shape[2] * shape[3])
            elif name == "pos_embed":
                v = randn(shape) * kn["vit_pos"]
            elif name in ("cls_token", "reg_token") or name.endswith("latent"):
                v = randn(shape)
            elif leaf == "gamma":
                v = unif(shape, 0.3, 1.0)
            elif "norm" in name and leaf == "weight":
                v = 1.0 + 0.15 * randn(shape)
            elif leaf == "bias":
                v = 0.05 * randn(shape)
            elif name.endswith("attn.qkv.weight"):
                d = shape[1]
                v = randn(shape) / math.sqrt(d)
                v[: 2 * d] *= kn["vit_qk"]
            elif len(shape) == 2:
                v = randn(shape) / math.sqrt(shape[1])
            else:
                raise KeyError(name)
        elif kind == "proj":
            v = randn(shape) * kn["proj"] / math.sqrt(shape[1]) if leaf == "weight" else 0.05 * randn(shape)
        elif kind == "llm":
            if name == "model.embed_tokens.weight":
                v = randn(shape) * kn["emb"]
            elif name == "lm_head.weight":
                v = randn(shape)
                v = v / v.norm(dim=1, keepdim=True) * kn["lm_norm"]
                v[256:512] *= kn["lm_action"]
            elif "norm" in name:
                v = 1.0 + 0.15 * randn(shape)
            elif name.endswith(("q_proj.weight", "k_proj.weight")):
                v = randn(shape) * kn["llm_qk"] / math.sqrt(shape[1])
            elif name.endswith(("v_proj.weight", "o_proj.weight")):
                v = randn(shape) * kn["llm_vo"] / math.sqrt(shape[1])
            elif len(shape) == 2:
                v = randn(shape) / math.sqrt(shape[1])
            else:
                raise KeyError(name)
        else:
            raise ValueError(kind)
        with torch.no_grad():
            p.copy_(v)


# ---- OpenVLA naming --------------------------------------------------------------

def tower_prefix(i: int) -> str:
    return "vision_backbone.featurizer." if i == 0 else "vision_backbone.fused_featurizer."


def to_openvla_state(towers, projector, llm) -> dict[str, torch.Tensor]:
    sd = {}
    for i, t in enumerate(towers):
        for k, v in t.state_dict().items():
            k = k.replace(".gamma", ".scale_factor")  # OpenVLA's LayerScale patch
            sd[tower_prefix(i) + k] = v
    for k, v in projector.state_dict().items():
        sd["projector." + k] = v
    for k, v in llm.state_dict().items():
        sd["language_model." + k] = v
    return {k: v.detach().clone().contiguous() for k, v in sd.items()}


def from_openvla_state(sd: dict[str, torch.Tensor], spec: dict):
    """Build fresh float32 modules from an OpenVLA-named state dict (strict)."""
    sd = {k: v.to(torch.float32) for k, v in sd.items()}
    towers = []
    for i, (tid, act) in enumerate(zip(spec["towers"], spec["acts"])):
        m = make_tower(tid, act)
        pre = tower_prefix(i)
        sub = {k[len(pre):].replace(".scale_factor", ".gamma"): v for k, v in sd.items() if k.startswith(pre)}
        m.load_state_dict(sub, strict=True)
        towers.append(m)
    vdim = sum(TOWERS[t]["embed_dim"] for t in spec["towers"])
    proj = Projector(len(spec["towers"]) == 2, vdim, LLM["hidden_size"]).eval()
    proj.load_state_dict({k[len("projector."):]: v for k, v in sd.items() if k.startswith("projector.")}, strict=True)
    llm = make_llm(spec["kv_heads"])
    llm.load_state_dict({k[len("language_model."):]: v for k, v in sd.items() if k.startswith("language_model.")},
                        strict=True)
    n_used = sum(len(m.state_dict()) for m in towers) + len(proj.state_dict()) + len(llm.state_dict())
    assert n_used == len(sd), (n_used, len(sd))
    return towers, proj, llm


def random_state(spec: dict, seed: int, kn: dict) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)  # timm / HF constructors draw from the global RNG; overwritten below anyway
    towers = [make_tower(t, a) for t, a in zip(spec["towers"], spec["acts"])]
    for m in towers:
        init_params(dict(m.named_parameters()), g, kn, "vit")
    vdim = sum(TOWERS[t]["embed_dim"] for t in spec["towers"])
    proj = Projector(len(spec["towers"]) == 2, vdim, LLM["hidden_size"])
    init_params(dict(proj.named_parameters()), g, kn, "proj")
    llm = make_llm(spec["kv_heads"])
    init_params(dict(llm.named_parameters()), g, kn, "llm")
    sd = to_openvla_state(towers, proj, llm)
    if spec["dtype"] == "bfloat16":
        sd = {k: v.to(torch.bfloat16) for k, v in sd.items()}
    return sd
