"""The wrist-camera frames: a gripper's fingers closing in on the red block.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from fixture_images import save_png
from fixture_spec import IMG, N_FRAMES
from oft_spec import FRAMES

# (finger-pair centre x, finger gap, block y) per frame; frame 3 repeats frame 2
WRIST_POSE = [(100, 70, 28), (106, 64, 40), (112, 58, 52), (112, 58, 52), (118, 52, 64), (124, 46, 76)]


def wrist_background() -> np.ndarray:
    y, x = np.mgrid[0:IMG, 0:IMG].astype(np.float64)
    r = 70 + 60 * (1 - y / IMG) + 12 * np.sin(x / 5.0 + y / 13.0)
    g = 80 + 45 * x / IMG + 10 * np.cos(y / 9.0)
    b = 105 + 35 * np.sin((x - y) / 23.0) + 15 * y / IMG
    img = np.stack([r, g, b], axis=-1)
    checker = ((x.astype(int) // 28 + y.astype(int) // 28) % 2 == 0)
    img[checker] *= 0.82
    diag = ((x + y).astype(int) % 37) < 3
    img[diag] = img[diag] * 0.6 + np.array([60.0, 50.0, 20.0])
    ring = np.abs(np.hypot(x - 60, y - 170) - 30) < 4
    img[ring] = [210.0, 205.0, 190.0]
    rng = np.random.default_rng(20250214)
    img = np.floor(img) + rng.integers(-2, 3, size=(IMG, IMG, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def paint_wrist(bg: np.ndarray, cx: int, gap: int, by: int) -> np.ndarray:
    out = bg.astype(np.float64).copy()
    y, x = np.mgrid[0:IMG, 0:IMG].astype(np.float64)
    # target block (red, seen from above, growing as it approaches)
    s = 30 + (by - 28) // 4
    bx0, by0 = cx - s // 2, by
    blk = (x >= bx0) & (x < bx0 + s) & (y >= by0) & (y < by0 + s)
    out[blk] = np.stack([215 - 0.6 * (y[blk] - by0), 40 + 0.8 * (x[blk] - bx0), 45 + 0 * x[blk]], axis=-1)
    sticker = (x - (bx0 + s * 0.65)) ** 2 + (y - (by0 + s * 0.3)) ** 2 < (s * 0.15) ** 2
    out[sticker] = [240, 220, 40]
    # gripper palm: a dark bar at the bottom
    palm = (y >= 192) & (np.abs(x - cx) < gap // 2 + 26)
    out[palm] = np.stack([55 + 20 * np.sin(x[palm] / 3.0), 58 + 0 * x[palm], 64 + 0 * x[palm]], axis=-1)
    # two fingers rising from the palm, with a metallic highlight and rubber tips
    for side in (-1, 1):
        fx = cx + side * (gap // 2 + 8)
        fin = (np.abs(x - fx) < 9) & (y >= 120) & (y < 192)
        shade = 120 + 70 * np.cos((x - fx) / 9.0 * 1.5)
        out[fin] = np.stack([shade[fin], shade[fin] + 5, shade[fin] + 12], axis=-1)
        tip = (np.abs(x - fx) < 9) & (y >= 120) & (y < 132)
        out[tip] = [35, 35, 38]
    return np.clip(np.floor(out), 0, 255).astype(np.uint8)


def make_wrist_frames() -> list[np.ndarray]:
    bg = wrist_background()
    for i, (cx, gap, by) in enumerate(WRIST_POSE):
        path = FRAMES / f"wrist_{i:03d}.png"
        if i == 3:
            shutil.copyfile(FRAMES / "wrist_002.png", path)
        else:
            save_png(paint_wrist(bg, cx, gap, by), path)
    assert (FRAMES / "wrist_002.png").read_bytes() == (FRAMES / "wrist_003.png").read_bytes()
    return [read_png(FRAMES / f"wrist_{i:03d}.png") for i in range(N_FRAMES)]


def read_png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        assert im.mode == "RGB" and im.size == (IMG, IMG), path
        return np.asarray(im, dtype=np.uint8).copy()
