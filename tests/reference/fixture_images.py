"""The fixture frames (a moving red block on a static table) and the resize fixture.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from fixture_spec import FIX, IMG, N_FRAMES, PATCH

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
