"""The OFT reference computation: the multimodal sequence, one bidirectional Llama forward and both
heads, checked against a hand-written unmasked forward and a causal run.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from fixture_reference import pixel_values, tower_features
from fixture_spec import LLM, N_PATCHES
from oft_heads import manual_head
from oft_spec import N_ACT, N_IMAGES, PLACEHOLDER_ID, SPEC, STOP_ID

def layout(P: int) -> dict:
    """Indices in the multimodal sequence (P = prompt length incl. BOS and the trailing '▁')."""
    n_patches = N_PATCHES * N_IMAGES  # 512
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
    px = [pixel_values(img, SPEC["towers"]) for img in (frame, wrist)]  # 2 x (6, 224, 224)
    per_image = []
    for p in px:
        per_image.append(torch.cat([tower_features(m, p[3 * i:3 * i + 3], check) for i, m in enumerate(towers)],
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
    inv = 1.0 / (LLM["rope_theta"] ** (torch.arange(0, hd, 2, dtype=torch.float32) / hd))
    ang = torch.arange(n, dtype=torch.float32)[:, None] * inv[None]
    cos, sin = torch.cat([ang.cos(), ang.cos()], -1), torch.cat([ang.sin(), ang.sin()], -1)

    def rope(t):  # (h, n, hd)
        t1, t2 = t[..., : hd // 2], t[..., hd // 2:]
        return t * cos + torch.cat([-t2, t1], -1) * sin

    def rms(t, w):
        return w * (t * torch.rsqrt(t.pow(2).mean(-1, keepdim=True) + LLM["rms_norm_eps"]))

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
