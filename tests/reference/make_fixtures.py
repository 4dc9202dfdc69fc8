#!/usr/bin/env python3
"""Golden-fixture generator for the candle port of OpenVLA.

Run by hand from the repository root:

    /work/venvs/ref/bin/python tests/reference/make_fixtures.py

Everything is written under tests/fixtures/.  The script is deterministic
(fixed seeds, single-threaded torch).  The reference is the real stack:

* vision towers: timm ``VisionTransformer`` (features = output of block
  ``depth-2`` via ``get_intermediate_layers(n={depth-2})``, prefix tokens
  dropped, no final norm), cross-checked against a hand-written forward;
* projector: OpenVLA's ``fused-gelu-mlp`` / ``gelu-mlp``;
* LLM: ``transformers.LlamaForCausalLM`` (eager attention, float32), greedy
  decoding of 7 tokens with the KV cache, cross-checked against a no-cache
  recomputation;
* de-tokenisation and un-normalisation exactly as OpenVLA's
  ``predict_action``.

The reference is always computed from the tensors *as read back from the
written safetensors files* (so for the bf16 variant it is the float32
computation on the bf16-rounded weights).

Random weights are tuned (scales, lm_head row norms, a seed search and a
softmax-temperature calibration of lm_head) so that the golden outputs
actually depend on the image, on the decode step and on every component;
the script asserts this.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
import shutil
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import load_file, save_file
from timm.models.vision_transformer import VisionTransformer
from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
from transformers import LlamaConfig, LlamaForCausalLM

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


# ----------------------------------------------------------------------------
# images
# ----------------------------------------------------------------------------

# top-left corner (x, y) of the moving object in each frame; frame 3 repeats frame 2
OBJECT_POS = [(64, 98), (70, 101), (77, 105), (77, 105), (83, 108), (90, 112)]
OBJECT_SIZE = 46


def make_background() -> np.ndarray:
    """Static table-like texture: gradients, tile grooves, wood-grain stripes, a few
    fixed shapes and integer noise.  Deterministic, identical in every frame."""
    y, x = np.mgrid[0:IMG, 0:IMG].astype(np.float64)
    r = 118 + 50 * x / IMG + 18 * np.sin(y / 7.0 + 2.0 * np.sin(x / 31.0))
    g = 96 + 40 * y / IMG + 14 * np.sin(x / 11.0 + y / 29.0)
    b = 78 + 30 * np.cos((x + 2 * y) / 19.0) + 20 * (x * y) / (IMG * IMG)
    img = np.stack([r, g, b], axis=-1)
    # tile grooves every 56 px
    groove = ((x.astype(int) % 56) < 2) | ((y.astype(int) % 56) < 2)
    img[groove] *= 0.55
    # a fixed dark mat and a fixed light-blue plate (static scene objects)
    img[150:200, 20:80] = img[150:200, 20:80] * 0.5 + np.array([20.0, 30.0, 35.0])
    plate = (x - 170) ** 2 + (y - 60) ** 2 < 26 ** 2
    img[plate] = img[plate] * 0.3 + np.array([150.0, 170.0, 190.0])
    rng = np.random.default_rng(20240607)
    noise = rng.integers(-4, 5, size=(IMG, IMG, 3))
    img = np.floor(img) + noise
    return np.clip(img, 0, 255).astype(np.uint8)


def paint_object(img: np.ndarray, x0: int, y0: int) -> np.ndarray:
    """A red block with a dark rim, a highlight gradient and a yellow sticker."""
    out = img.copy()
    s = OBJECT_SIZE
    yy, xx = np.mgrid[0:s, 0:s]
    block = np.zeros((s, s, 3), dtype=np.float64)
    block[..., 0] = 200 + 50 * (1 - yy / s)
    block[..., 1] = 30 + 40 * (xx / s)
    block[..., 2] = 40 + 20 * ((xx + yy) % 9 == 0)
    rim = (xx < 3) | (yy < 3) | (xx >= s - 3) | (yy >= s - 3)
    block[rim] = [90, 10, 15]
    sticker = (xx - 30) ** 2 + (yy - 14) ** 2 < 7 ** 2
    block[sticker] = [240, 220, 40]
    out[y0:y0 + s, x0:x0 + s] = np.clip(block, 0, 255).astype(np.uint8)
    return out


def save_png(arr: np.ndarray, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr, mode="RGB").save(path, format="PNG", optimize=False, compress_level=9)


def make_frames() -> list[np.ndarray]:
    bg = make_background()
    frames_dir = FIX / "frames"
    frames = []
    for i, (x0, y0) in enumerate(OBJECT_POS):
        path = frames_dir / f"frame_{i:03d}.png"
        if i == 3:
            shutil.copyfile(frames_dir / "frame_002.png", path)  # byte-identical repeat
        else:
            save_png(paint_object(bg, x0, y0), path)
    # read back exactly what the Rust side will read
    for i in range(N_FRAMES):
        with Image.open(frames_dir / f"frame_{i:03d}.png") as im:
            assert im.mode == "RGB" and im.size == (IMG, IMG)
            frames.append(np.asarray(im, dtype=np.uint8).copy())
    assert (frames_dir / "frame_002.png").read_bytes() == (frames_dir / "frame_003.png").read_bytes()
    # static-background sanity: patches untouched by the object in two frames are bit-identical
    for a, b in [(0, 1), (1, 2), (2, 4), (4, 5)]:
        diff = (frames[a] != frames[b]).any(-1)
        changed = diff.reshape(16, PATCH, 16, PATCH).any(axis=(1, 3)).sum()
        assert 10 <= changed <= 40, (a, b, changed)
    return frames


def make_resize_fixture() -> None:
    w, h = 320, 240
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 255 * x / (w - 1)
    g = 255 * y / (h - 1)
    b = 128 + 100 * np.sin(x / 17.0) * np.cos(y / 23.0)
    img = np.stack([r, g, b], axis=-1)
    # hard edges: a dark rectangle, a white disc, a diagonal step
    img[40:110, 30:120] = [20, 20, 30]
    disc = (x - 230) ** 2 + (y - 70) ** 2 < 40 ** 2
    img[disc] = [250, 250, 245]
    img[(x + y > 380) & (x + y < 392)] = [255, 0, 0]
    # fine detail: 1-px checkerboard, 2-px stripes, a zone-plate patch
    cb = ((x.astype(int) + y.astype(int)) % 2 == 0)
    reg = (y >= 150) & (y < 200) & (x >= 20) & (x < 90)
    img[reg & cb] = [0, 0, 0]
    img[reg & ~cb] = [255, 255, 255]
    st = (y >= 150) & (y < 200) & (x >= 100) & (x < 170)
    img[st] = np.where(((x[st] // 2) % 2 == 0)[:, None], [240, 200, 0], [0, 60, 200])
    zp = (y >= 140) & (y < 230) & (x >= 190) & (x < 300)
    zz = 127.5 + 127.5 * np.cos(((x - 245) ** 2 + (y - 185) ** 2) / 40.0)
    img[zp] = np.stack([zz[zp]] * 3, axis=-1)
    rng = np.random.default_rng(7)
    img = np.floor(img) + rng.integers(-3, 4, size=img.shape)
    src = np.clip(img, 0, 255).astype(np.uint8)
    save_png(src, FIX / "resize" / "source.png")
    with Image.open(FIX / "resize" / "source.png") as im:
        im = im.convert("RGB")
        assert im.size == (w, h)
        out = im.resize((IMG, IMG), Image.BICUBIC)
    out.save(FIX / "resize" / "pil_bicubic_224.png", format="PNG", compress_level=9)


# ----------------------------------------------------------------------------
# tokenizer
# ----------------------------------------------------------------------------

def tokenizer_corpus() -> list[str]:
    verbs = ["pick up", "place", "put", "move", "push", "pull", "open", "close", "lift", "grab", "stack",
             "wipe", "turn", "slide", "rotate", "drop", "fold", "pour", "flip", "knock over", "sweep",
             "insert", "remove", "take"]
    colors = ["red", "blue", "green", "yellow", "orange", "purple", "white", "black", "pink", "brown", "silver"]
    nouns = ["block", "cup", "sponge", "bowl", "drawer", "towel", "spoon", "pot", "carrot", "lid", "cloth",
             "bottle", "can", "banana", "marker", "knife", "fork", "plate", "box", "eggplant", "mushroom", "pan",
             "kettle", "cube"]
    places = ["in the bowl", "on the plate", "in the sink", "on the table", "to the left", "to the right",
              "into the drawer", "on top of the block", "next to the pot", "behind the box",
              "in front of the robot", "under the shelf", "near the stove", "onto the tray", "inside the basket",
              "beside the microwave"]
    corpus = []
    for vi, v in enumerate(verbs):
        for ni, n in enumerate(nouns):
            c = colors[(vi * 7 + ni * 3) % len(colors)]
            p = places[(vi * 5 + ni) % len(places)]
            corpus.append(f"In: What action should the robot take to {v} the {c} {n} and place it {p}?")
    corpus += ["Out: the robot moves the gripper slowly", "What should the robot do next?", INSTRUCTION]
    return corpus


def make_tokenizer() -> Tokenizer:
    """Llama-2-style BPE: <unk>=0 <s>=1 </s>=2, byte tokens <0x00>..<0xFF> = 3..258, learned pieces
    259..511, <PAD>=512 (added special token).  Normalizer Prepend("▁") + Replace(" ", "▁"), no
    pre-tokenizer, byte_fallback, fuse_unk, TemplateProcessing "<s> $A"."""
    # 1) learn merges on words (Metaspace split, so no merge ever crosses a word boundary)
    tr = Tokenizer(models.BPE(unk_token="<unk>"))
    tr.pre_tokenizer = pre_tokenizers.Metaspace(replacement=SPACE, prepend_scheme="always", split=True)
    trainer = trainers.BpeTrainer(vocab_size=512 - 256, special_tokens=["<unk>", "<s>", "</s>"],
                                  show_progress=False)
    tr.train_from_iterator(tokenizer_corpus(), trainer=trainer)
    trained = json.loads(tr.to_str())["model"]
    pieces = sorted(trained["vocab"].items(), key=lambda kv: kv[1])
    assert [p for p, _ in pieces[:3]] == ["<unk>", "<s>", "</s>"]
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for byte in range(256):
        vocab[f"<0x{byte:02X}>"] = 3 + byte
    for piece, _ in pieces[3:]:
        assert piece not in vocab
        vocab[piece] = len(vocab)
    assert len(vocab) == 512, len(vocab)
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in trained["merges"]]
    # 2) the final Llama-2-layout tokenizer
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token="<unk>", fuse_unk=True, byte_fallback=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend(SPACE), normalizers.Replace(" ", SPACE)])
    tok.pre_tokenizer = None
    tok.decoder = decoders.Sequence([decoders.Replace(SPACE, " "), decoders.ByteFallback(), decoders.Fuse(),
                                     decoders.Strip(" ", 1, 0)])
    tok.add_special_tokens([AddedToken(t, normalized=False, special=True) for t in ["<unk>", "<s>", "</s>"]])
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", pair="<s> $A <s>:1 $B:1",
                                                       special_tokens=[("<s>", 1)])
    tok.add_special_tokens([AddedToken("<PAD>", normalized=False, special=True)])
    assert tok.token_to_id("<PAD>") == PAD_ID and tok.get_vocab_size() == 513
    assert tok.token_to_id(SPACE) is not None
    return tok


def prompt_ids(tok: Tokenizer) -> tuple[list[int], int]:
    prompt = f"In: What action should the robot take to {INSTRUCTION.lower()}?\nOut:"
    ids = tok.encode(prompt).ids
    assert ids[0] == 1 and ids.count(1) == 1
    space_id = tok.token_to_id(SPACE)
    if ids[-1] != space_id:
        ids = ids + [space_id]
    assert tok.decode(ids[:-1]) == prompt
    return ids, space_id


# ----------------------------------------------------------------------------
# models
# ----------------------------------------------------------------------------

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


# ----------------------------------------------------------------------------
# reference computation
# ----------------------------------------------------------------------------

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


# ----------------------------------------------------------------------------
# configs, norm stats, writing
# ----------------------------------------------------------------------------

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


def main() -> None:
    FIX.mkdir(parents=True, exist_ok=True)
    frames = make_frames()
    make_resize_fixture()
    tok = make_tokenizer()
    ids, space_id = prompt_ids(tok)
    tok_json = tok.to_str(pretty=True)
    print(f"prompt ids ({len(ids)}): {ids}")
    print(f"'\u2581' id: {space_id}")
    frame_rel = [f"frames/frame_{i:03d}.png" for i in range(N_FRAMES)]

    summary = []
    for name, spec in VARIANTS.items():
        d = FIX / name
        if d.exists():
            shutil.rmtree(d)
        (d / "reference").mkdir(parents=True)
        sd, seed, temp = search_weights(name, spec, frames, ids)
        store_dtype = torch.bfloat16 if spec["dtype"] == "bfloat16" else torch.float32
        assert all(v.dtype == store_dtype for v in sd.values())
        write_weights(d, sd, spec["sharded"])
        cfg = openvla_config(spec)
        write_json(d / "config.json", cfg)
        write_json(d / "preprocessor_config.json", preprocessor_config(spec))
        (d / "tokenizer.json").write_text(tok_json)
        if spec["dataset_statistics"]:
            write_json(d / "dataset_statistics.json", {"bridge_orig": BRIDGE_LIKE, UNNORM_KEY: FIXTURE_DS})

        # ---- reference, from what is on disk ------------------------------------------------
        sd_disk = read_weights(d)
        assert set(sd_disk) == set(sd) and all(torch.equal(sd_disk[k], sd[k]) for k in sd)
        assert all(v.is_contiguous() and v.dtype == store_dtype for v in sd_disk.values())
        cfg_disk = json.loads((d / "config.json").read_text())
        stats_src = json.loads((d / "dataset_statistics.json").read_text()) if spec["dataset_statistics"] \
            else cfg_disk["norm_stats"]
        stats = stats_src[UNNORM_KEY]["action"]
        if spec["dataset_statistics"]:
            assert stats != cfg_disk["norm_stats"][UNNORM_KEY]["action"]
        towers, proj, llm = from_openvla_state(sd_disk, spec)
        reloaded_tok = Tokenizer.from_file(str(d / "tokenizer.json"))
        assert prompt_ids(reloaded_tok)[0] == ids
        outs = [run_model(towers, proj, llm, f, ids, spec, check=True) for f in frames]
        ev = evaluate(outs)
        assert acceptable(ev, MIN_STEP_MARGIN), ev
        for a, b in zip(outs[2].values(), outs[3].values()):  # repeated frame: identical everything
            if isinstance(a, torch.Tensor):
                assert torch.equal(a, b)
        steps = []
        for i, o in enumerate(outs):
            steps.append(dict(frame=frame_rel[i], token_ids=o["tokens"], margin=ev["frame_margins"][i],
                              step_margins=ev["step_margins"][i], action=detokenize(o["tokens"], stats)))
            summary.append((name, i, o["tokens"], ev["frame_margins"][i], min(ev["step_margins"][i])))
        write_json(d / "reference" / "reference.json", dict(
            instruction=INSTRUCTION, unnorm_key=UNNORM_KEY, input_ids=ids, space_token_id=space_id,
            frames=frame_rel, steps=steps))
        o = outs[0]
        # The fused variant's pixels cover both normalizations; one copy is enough.
        inter = {"pixel_values": o["pixel_values"]} if name == "tiny-sharded" else {}
        for i, f in enumerate(o["features"]):
            inter[f"features.{i}"] = f
        inter.update(vision_features=o["vision_features"], projector=o["projector"],
                     prefill_logits=o["step_logits"][0], step_logits=o["step_logits"])
        inter = {k: v.detach().to(torch.float32).clone().contiguous() for k, v in inter.items()}
        save_file(inter, str(d / "reference" / "intermediates.safetensors"), metadata={"format": "pt"})
        print(f"[{name}] seed={seed} temp={temp:.4f} action_frac={ev['action_frac']:.2f} "
              f"mean_margin={ev['mean_margin']:.3f} min_step_margin={ev['min_margin']:.4f}")

    print("\nvariant            frame  tokens                                      margin  min-step")
    for name, i, toks, m, mn in summary:
        print(f"{name:18s} {i:5d}  {str(toks):42s}  {m:.4f}  {mn:.4f}")
    total = sum(p.stat().st_size for p in FIX.rglob("*") if p.is_file())
    print(f"\ntotal size of tests/fixtures: {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
