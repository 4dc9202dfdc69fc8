"""make_oft_fixtures.py's shapes, OFT config, acceptance thresholds, norm stats and proprio: the
normalisation and un-normalisation OFT applies.
"""

from __future__ import annotations

import numpy as np

from fixture_spec import FIX, LLM, VARIANTS  # importing it sets torch threads / determinism

OUT = FIX / "tiny-oft"
FRAMES = FIX / "frames"

ACTION_DIM = 7
CHUNK = 8
N_ACT = ACTION_DIM * CHUNK  # 56
PROPRIO_DIM = 8
N_IMAGES = 2
PLACEHOLDER_ID = 1
STOP_ID = 2
HIDDEN = LLM["hidden_size"]
UNNORM_KEY = "libero_spatial_no_noops"

SPEC = dict(VARIANTS["tiny-sharded"], sharded=False, seed=7000)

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
