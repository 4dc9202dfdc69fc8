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

The pieces live beside this script: fixture_spec.py (shapes, variants, thresholds),
fixture_images.py, fixture_tokenizer.py, fixture_models.py (modules, init, OpenVLA naming),
fixture_reference.py (the reference computation and the seed search) and fixture_files.py
(configs, norm stats, safetensors).
"""

from __future__ import annotations

import json
import shutil

import torch
from safetensors.torch import save_file
from tokenizers import Tokenizer

from fixture_files import (BRIDGE_LIKE, FIXTURE_DS, UNNORM_KEY, openvla_config, preprocessor_config, read_weights,
                           write_json, write_weights)
from fixture_images import make_frames, make_resize_fixture
from fixture_models import from_openvla_state
from fixture_reference import acceptable, detokenize, evaluate, run_model, search_weights
from fixture_spec import FIX, INSTRUCTION, MIN_STEP_MARGIN, N_FRAMES, VARIANTS
from fixture_tokenizer import make_tokenizer, prompt_ids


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
