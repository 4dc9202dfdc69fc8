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

The pieces live beside this script: oft_spec.py (shapes, OFT config, thresholds, norm stats, proprio),
oft_wrist.py (wrist frames), oft_heads.py, oft_reference.py (the reference computation and its attention
checks) and oft_search.py (evaluation and the seed search), on make_fixtures.py's fixture_*.py.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fixture_files import openvla_config, preprocessor_config, read_weights, write_json, write_weights  # noqa: E402
from fixture_models import from_openvla_state  # noqa: E402
from fixture_reference import bin_centers  # noqa: E402
from fixture_spec import INSTRUCTION, N_FRAMES, ROOT, V  # noqa: E402
from fixture_tokenizer import make_tokenizer, prompt_ids  # noqa: E402
from oft_heads import L1RegressionActionHead, ProprioProjector  # noqa: E402
from oft_reference import layout, run_oft, verify_attention  # noqa: E402
from oft_search import acceptable, evaluate, run_all, search  # noqa: E402
from oft_spec import (ACTION_DIM, CHUNK, FRAMES, HIDDEN, MIN_ROW_MARGIN, NORM_STATS, OFT_CONFIG, OUT,  # noqa: E402
                      PLACEHOLDER_ID, PROPRIO_DIM, PROPRIO_RAW, PROPRIO_STATS, SPEC, STOP_ID, UNNORM_KEY,
                      normalize_proprio, unnormalize)
from oft_wrist import make_wrist_frames, read_png  # noqa: E402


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
    tok = make_tokenizer()
    ids, space_id = prompt_ids(tok)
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
    write_weights(OUT, sd, sharded=False)
    cfg = openvla_config(SPEC)
    cfg["norm_stats"] = NORM_STATS
    write_json(OUT / "config.json", cfg)
    write_json(OUT / "preprocessor_config.json", preprocessor_config(SPEC))
    (OUT / "tokenizer.json").write_text(tok.to_str(pretty=True))
    write_json(OUT / "oft_config.json", OFT_CONFIG)
    write_heads_via_converter(pp, ah)

    # ---- reference, from what is on disk ----------------------------------------------------
    sd_disk = read_weights(OUT)
    assert set(sd_disk) == set(sd) and all(torch.equal(sd_disk[k], sd[k]) for k in sd)
    towers, proj, llm = from_openvla_state(sd_disk, SPEC)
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
    centers = bin_centers()
    for i, o in enumerate(outs):
        t = np.asarray(o["tokens"])
        idx = np.clip(V - t - 1, 0, centers.shape[0] - 1)
        disc = unnormalize(centers[idx].reshape(CHUNK, ACTION_DIM), st["action"])
        l1 = unnormalize(o["l1"].double().numpy(), st["action"])
        steps.append(dict(frame=f"frames/frame_{i:03d}.png", wrist_frame=f"frames/wrist_{i:03d}.png",
                          token_ids=o["tokens"], margin=ev["frame_margins"][i], step_margins=ev["row_margins"][i],
                          discrete_actions=disc.tolist(), l1_actions=l1.tolist(),
                          l1_normalized=o["l1"].double().numpy().tolist()))
    write_json(OUT / "reference" / "reference.json", dict(
        instruction=INSTRUCTION, unnorm_key=UNNORM_KEY, input_ids=ids, space_token_id=space_id,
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
    return prompt_ids(Tokenizer.from_file(str(d / "tokenizer.json")))[0]


if __name__ == "__main__":
    main()
