"""Evaluation of the OFT outputs over the frames and the seed search that tunes the random weights.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from fixture_models import KNOBS, from_openvla_state, random_state
from oft_heads import L1RegressionActionHead, random_heads
from fixture_spec import N_FRAMES
from oft_reference import run_oft
from oft_spec import (HEAD_KNOBS, MAX_SEED_TRIES, MIN_ACTION_FRAC, MIN_L1_FRAME_DIFF, MIN_WITHIN, SEARCH_MIN_ROW_MARGIN,
                      SPEC, TARGET_MEAN_MARGIN)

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
        sd = random_state(SPEC, seed, KNOBS)
        towers, proj, llm = from_openvla_state(sd, SPEC)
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
        towers, proj, llm = from_openvla_state(sd, SPEC)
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
