#!/usr/bin/env python3
"""Goldens for the image pipelines and the camera encodings, made by the real libraries.

Run by hand from the repository root, in a venv of its own:

    python3 -m venv /tmp/tfref
    /tmp/tfref/bin/pip install tensorflow-cpu pillow opencv-python-headless numpy
    /tmp/tfref/bin/python tests/reference/make_pipeline_goldens.py

It writes tests/fixtures/pipelines/ (inputs, each pipeline's 224x224 output, the JPEG round
trip's pixels and bytes) and tests/fixtures/encodings/ (camera encodings converted by OpenCV
exactly as cv_bridge converts them). Deterministic: fixed seeds, no threads that matter.

The two pipelines, as the published sources run them:

* hf_processor: OpenVLA's `get_vla_action` / `predict_action` with PrismaticProcessor
  (`image_resize_strategy = resize-naive`, bicubic): with `center_crop`, TF's crop_and_resize
  of the frame straight to 224x224 first; then PIL's `Image.resize((224, 224), BICUBIC)`
  (a copy when the frame is already 224x224).
* tf_eval: the LIBERO evaluation scripts (OpenVLA's `resize_image`, OFT's
  `resize_image_for_policy` + `prepare_images_for_vla`): a frame that is not 224x224 goes
  through the RLDS builder's JPEG round trip (`tf.image.encode_jpeg` defaults,
  `tf.io.decode_image`) and `tf.image.resize(lanczos3, antialias=True)`, round, clip, uint8;
  then, with `center_crop`, TF's crop_and_resize on that 224x224 frame.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
from PIL import Image  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PIPELINES = ROOT / "tests/fixtures/pipelines"
ENCODINGS = ROOT / "tests/fixtures/encodings"
SIZE = 224
CROP_SCALE = 0.9


# --- The published pipelines' steps, written as the sources call TensorFlow and PIL. ---


def crop_and_resize(image: tf.Tensor, crop_scale: float, batch_size: int) -> tf.Tensor:
    """OpenVLA's / OFT's `crop_and_resize` (experiments/robot/openvla_utils.py)."""
    image = tf.expand_dims(image, axis=0)
    new_heights = tf.reshape(tf.clip_by_value(tf.sqrt(crop_scale), 0, 1), shape=(batch_size,))
    new_widths = tf.reshape(tf.clip_by_value(tf.sqrt(crop_scale), 0, 1), shape=(batch_size,))
    height_offsets = (1 - new_heights) / 2
    width_offsets = (1 - new_widths) / 2
    bounding_boxes = tf.stack(
        [height_offsets, width_offsets, height_offsets + new_heights, width_offsets + new_widths],
        axis=1,
    )
    image = tf.image.crop_and_resize(image, bounding_boxes, tf.range(batch_size), (SIZE, SIZE))
    return image[0]


def center_crop(img: np.ndarray) -> np.ndarray:
    """`center_crop_image` (OFT) / the `center_crop` branch of `get_vla_action` (OpenVLA)."""
    image = tf.convert_to_tensor(img)
    orig_dtype = image.dtype
    image = tf.image.convert_image_dtype(image, tf.float32)
    image = crop_and_resize(image, CROP_SCALE, 1)
    image = tf.clip_by_value(image, 0, 1)
    image = tf.image.convert_image_dtype(image, orig_dtype, saturate=True)
    return np.asarray(Image.fromarray(image.numpy()).convert("RGB"))


def jpeg_round_trip(img: np.ndarray) -> tuple[np.ndarray, bytes]:
    encoded = tf.image.encode_jpeg(img)
    decoded = tf.io.decode_image(encoded, expand_animations=False, dtype=tf.uint8)
    return decoded.numpy(), encoded.numpy()


def resize_image_for_policy(img: np.ndarray) -> np.ndarray:
    """OFT's `resize_image_for_policy` (OpenVLA's LIBERO `resize_image` is the same)."""
    img = tf.image.encode_jpeg(img)
    img = tf.io.decode_image(img, expand_animations=False, dtype=tf.uint8)
    img = tf.image.resize(img, (SIZE, SIZE), method="lanczos3", antialias=True)
    img = tf.cast(tf.clip_by_value(tf.round(img), 0, 255), tf.uint8)
    return img.numpy()


def processor_resize(img: np.ndarray) -> np.ndarray:
    """PrismaticImageProcessor, resize-naive: TVF.resize on a PIL image = PIL's resize."""
    return np.asarray(Image.fromarray(img).convert("RGB").resize((SIZE, SIZE), Image.BICUBIC))


def hf_processor(img: np.ndarray, crop: bool) -> np.ndarray:
    if crop:
        img = center_crop(img)
    return processor_resize(img)


def tf_eval(img: np.ndarray, crop: bool) -> np.ndarray:
    if img.shape != (SIZE, SIZE, 3):
        img = resize_image_for_policy(img)
    if crop:
        img = center_crop(img)
    return processor_resize(img)


# --- Inputs: the sizes robots and simulators publish, and a pattern that aliases. ---


def scene_224() -> np.ndarray:
    return np.asarray(Image.open(ROOT / "tests/fixtures/frames/frame_000.png").convert("RGB"))


def scene_256() -> np.ndarray:
    """A simulator frame at LIBERO's render size."""
    return np.asarray(Image.fromarray(scene_224()).resize((256, 256), Image.BICUBIC))


def photo_480x640() -> np.ndarray:
    """A VGA camera frame: the committed 320x240 photo-like picture, doubled, plus sensor noise."""
    src = Image.open(ROOT / "tests/fixtures/resize/source.png").convert("RGB")
    img = np.asarray(src.resize((640, 480), Image.BICUBIC)).astype(np.int16)
    rng = np.random.default_rng(7)
    img = img + rng.integers(-3, 4, size=img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def pattern_256() -> np.ndarray:
    """High frequencies everywhere: a zone plate, a fine checkerboard, sharp colour edges."""
    y, x = np.mgrid[0:256, 0:256].astype(np.float64)
    r2 = (x - 128.0) ** 2 + (y - 128.0) ** 2
    zone = 127.5 + 127.5 * np.cos(np.pi * r2 / 256.0)
    checker = np.where(((x // 2) + (y // 2)) % 2 == 0, 255.0, 0.0)
    img = np.stack([zone, checker, np.where(x > y, zone, 255.0 - checker)], axis=-1)
    img[96:160, 96:160] = [255.0, 0.0, 40.0]
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


INPUTS = {
    "scene_224": scene_224,
    "scene_256": scene_256,
    "photo_480x640": photo_480x640,
    "pattern_256": pattern_256,
}


def save(path: Path, img: np.ndarray) -> None:
    Image.fromarray(img).save(path, optimize=True)


def write_pipelines() -> None:
    PIPELINES.mkdir(parents=True, exist_ok=True)
    for name, make in INPUTS.items():
        img = make()
        save(PIPELINES / f"{name}.png", img)
        if img.shape != (SIZE, SIZE, 3):
            decoded, encoded = jpeg_round_trip(img)
            save(PIPELINES / f"{name}.jpeg_round_trip.png", decoded)
            (PIPELINES / f"{name}.tf.jpg").write_bytes(encoded)
        for crop in (False, True):
            suffix = "crop" if crop else "full"
            save(PIPELINES / f"{name}.hf_processor.{suffix}.png", hf_processor(img, crop))
            save(PIPELINES / f"{name}.tf_eval.{suffix}.png", tf_eval(img, crop))
    print(f"wrote {PIPELINES.relative_to(ROOT)}")


# --- Camera encodings, as cv_bridge's cvtColor codes convert them to rgb8. ---

BAYER_CODES = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
YUV_CODES = {
    "uyvy": cv2.COLOR_YUV2RGB_UYVY,
    "yuv422_yuy2": cv2.COLOR_YUV2RGB_YUYV,
}


def write_encodings() -> None:
    ENCODINGS.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(11)
    width, height = 38, 22
    raw = rng.integers(0, 256, size=(height, width), dtype=np.uint8)
    save(ENCODINGS / "bayer_input.png", raw)
    for encoding, code in BAYER_CODES.items():
        save(ENCODINGS / f"{encoding}.png", cv2.cvtColor(raw, code))
    # Two bytes a pixel; every value 0..255 appears, the extremes of Y, U and V included.
    packed = rng.integers(0, 256, size=(height, width, 2), dtype=np.uint8)
    packed.reshape(-1)[:256] = np.arange(256, dtype=np.uint8)
    save(ENCODINGS / "yuv422_input.png", packed.reshape(height, 2 * width))
    for encoding, code in YUV_CODES.items():
        save(ENCODINGS / f"{encoding}.png", cv2.cvtColor(packed, code))
    (ENCODINGS / "versions.json").write_text(
        json.dumps({"opencv": cv2.__version__}, indent=1) + "\n"
    )
    print(f"wrote {ENCODINGS.relative_to(ROOT)}")


def main() -> None:
    tf.config.threading.set_inter_op_parallelism_threads(1)
    tf.config.threading.set_intra_op_parallelism_threads(1)
    write_pipelines()
    write_encodings()
    versions = {"tensorflow": tf.__version__, "pillow": Image.__version__, "numpy": np.__version__}
    (PIPELINES / "versions.json").write_text(json.dumps(versions, indent=1) + "\n")


if __name__ == "__main__":
    main()
