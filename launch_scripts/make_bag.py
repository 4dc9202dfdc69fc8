#!/usr/bin/env python3
"""Writes a synthetic rosbag2 bag with the `rosbags` library: a static table-top scene with a
moving block, several episodes with different instructions, raw (sensor_msgs/Image) and
compressed (sensor_msgs/CompressedImage) camera topics, and the instruction topic.

  make_bag.py OUT [--storage mcap|sqlite3] [--episodes 3] [--frames 8] [--frames-dir DIR]
  make_bag.py OUT --oft     (also a wrist camera and proprio, as OpenVLA-OFT takes them)
  make_bag.py OUT --fault truncated|no-image|wrong-type|unknown-compression

--frames-dir also writes every frame as it is in the bag (PNG for raw, the compressed
bytes as they are) and manifest.json, so other tools can be run on exactly the same frames.
--fault writes one of the bad bags replay must refuse clearly: cut off mid-file, without
an image topic, with a String message on the image topic, or with an image whose
compression is not jpeg or png.

Needs: pip install rosbags numpy pillow
"""

import argparse
import io
import json
from pathlib import Path

import numpy as np
from PIL import Image as PILImage
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

T0_NS = 1_700_000_000 * 1_000_000_000
INSTRUCTIONS = [
    "Pick up the red block and place it in the bowl",
    "Push the blue block to the left",
    "Put the green block on the plate",
    "Lift the yellow block",
]
COLORS = [(200, 30, 30), (30, 60, 210), (30, 170, 60), (230, 200, 20)]
RAW_TOPIC = "/camera/image_raw"
COMPRESSED_TOPIC = "/camera/image_raw/compressed"
INSTRUCTION_TOPIC = "/vla/instruction"
WRIST_TOPIC = "/camera/wrist/image_raw"
PROPRIO_TOPIC = "/vla/proprio"


def wrist_view(rgb, step, frames):
    """A close-up of the scene's middle, as a wrist camera above the gripper would see it;
    the gripper's two fingers close over the second half of the episode."""
    h, w = rgb.shape[:2]
    crop = rgb[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]
    img = np.repeat(np.repeat(crop, 2, axis=0), 2, axis=1)[:h, :w].copy()
    gap = int(w * (0.3 - 0.2 * min(1.0, 2 * step / max(frames, 1) - 0.5 if step > frames // 2 else 0.0)))
    img[-h // 5 :, w // 2 - gap - 12 : w // 2 - gap] = 60
    img[-h // 5 :, w // 2 + gap : w // 2 + gap + 12] = 60
    return img


def proprio_state(episode, step, frames):
    """8 values as OpenVLA-OFT's LIBERO proprio: end-effector xyz, axis-angle, two finger
    positions; the arm drifts toward the block, the fingers close late in the episode."""
    t = step / max(frames - 1, 1)
    closed = 0.04 * min(1.0, max(0.0, 2 * t - 1))
    return [-0.2 + 0.3 * t, 0.05 * episode, 0.6 - 0.2 * t, 3.1, 0.1, -0.05, 0.04 - closed, -0.04 + closed]


def background(width, height):
    """A static scene: a wooden-looking table with a few fixed objects, seeded noise."""
    rng = np.random.default_rng(7)
    y, x = np.mgrid[0:height, 0:width]
    img = np.zeros((height, width, 3), np.float32)
    img[..., 0] = 150 + 40 * np.sin(x / 17.0) + 10 * np.sin(y / 5.0)
    img[..., 1] = 110 + 25 * np.sin(x / 17.0 + 1.0)
    img[..., 2] = 70 + 15 * np.cos(y / 23.0)
    img += rng.normal(0, 6, img.shape)
    # A bowl and a plate that never move.
    for cx, cy, r, col in [(0.75, 0.3, 0.12, (240, 240, 235)), (0.25, 0.75, 0.1, (90, 90, 100))]:
        mask = (x - cx * width) ** 2 + (y - cy * height) ** 2 < (r * min(width, height)) ** 2
        img[mask] = col
    return np.clip(img, 0, 255).astype(np.uint8)


def frame(bg, episode, step, frames):
    """The block of this episode on its way across the table; it pauses at the middle step,
    so consecutive frames repeat there (what VLA-Cache reuses)."""
    height, width = bg.shape[:2]
    img = bg.copy()
    t = min(step, frames // 2) if step <= frames // 2 + 1 else step - 1
    t = t / max(frames - 1, 1)
    size = max(8, min(width, height) // 7)
    x0 = int((0.1 + 0.6 * t) * (width - size))
    y0 = int((0.6 - 0.35 * t + 0.1 * episode) % 0.8 * (height - size))
    img[y0 : y0 + size, x0 : x0 + size] = COLORS[episode % len(COLORS)]
    img[y0 : y0 + 2, x0 : x0 + size] = 255
    return img


def stamp(typestore, ns):
    Time = typestore.types["builtin_interfaces/msg/Time"]
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, help="bag directory to create")
    ap.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=8, help="frames per episode")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--rate", type=float, default=10.0, help="camera rate in Hz")
    ap.add_argument("--compression", choices=["jpeg", "png"], default="jpeg")
    ap.add_argument("--topics", default="raw,compressed", help="raw, compressed or both")
    ap.add_argument("--frames-dir", type=Path, help="also write the frames and manifest.json here")
    ap.add_argument("--fault", choices=["truncated", "no-image", "wrong-type", "unknown-compression"])
    ap.add_argument("--fault-after", type=int, default=5, help="good frames before the fault")
    ap.add_argument("--late-every", type=int, default=0,
                    help="stamp every Nth camera frame 1 s before it is logged (a camera that lags)")
    ap.add_argument("--oft", action="store_true", help="also write a wrist camera and JointState proprio")
    args = ap.parse_args()

    topics = set(args.topics.split(","))
    if args.fault in ("truncated", "wrong-type"):
        topics = {"raw"}
    elif args.fault == "unknown-compression":
        topics = {"compressed"}
    elif args.fault == "no-image":
        topics = set()

    ts = get_typestore(Stores.ROS2_JAZZY)
    Image = ts.types["sensor_msgs/msg/Image"]
    CompressedImage = ts.types["sensor_msgs/msg/CompressedImage"]
    String = ts.types["std_msgs/msg/String"]
    Header = ts.types["std_msgs/msg/Header"]
    JointState = ts.types["sensor_msgs/msg/JointState"]
    bg = background(args.width, args.height)
    period = int(1e9 / args.rate)
    manifest = {"episodes": []}
    if args.frames_dir:
        args.frames_dir.mkdir(parents=True, exist_ok=True)

    storage = StoragePlugin.MCAP if args.storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(args.out, version=9, storage_plugin=storage) as writer:
        text_conn = writer.add_connection(INSTRUCTION_TOPIC, String.__msgtype__, typestore=ts)
        raw_conn = writer.add_connection(RAW_TOPIC, Image.__msgtype__, typestore=ts) if "raw" in topics else None
        comp_conn = (
            writer.add_connection(COMPRESSED_TOPIC, CompressedImage.__msgtype__, typestore=ts)
            if "compressed" in topics
            else None
        )
        if args.fault == "no-image":
            info_conn = writer.add_connection("/camera/status", String.__msgtype__, typestore=ts)
        if args.oft:
            wrist_conn = writer.add_connection(WRIST_TOPIC, Image.__msgtype__, typestore=ts)
            proprio_conn = writer.add_connection(PROPRIO_TOPIC, JointState.__msgtype__, typestore=ts)
        index = 0
        for ep in range(args.episodes):
            instruction = INSTRUCTIONS[ep % len(INSTRUCTIONS)]
            t_ep = T0_NS + index * period
            writer.write(text_conn, t_ep, ts.serialize_cdr(String(data=instruction), String.__msgtype__))
            entry = {"instruction": instruction, "raw": [], "compressed": [], "wrist": [], "proprio": []}
            for step in range(args.frames):
                # Frames sit half a period after their slot; an episode's instruction comes at
                # the start of its first slot, well ahead of its first frame.
                t = T0_NS + index * period + period // 2
                rgb = frame(bg, ep, step, args.frames)
                late = args.late_every > 0 and (step + 1) % args.late_every == 0
                header = Header(stamp=stamp(ts, t - (1_000_000_000 if late else 0)), frame_id="camera")
                if args.fault == "no-image":
                    writer.write(info_conn, t, ts.serialize_cdr(String(data="ok"), String.__msgtype__))
                if args.oft:
                    # Wrist image and proprio come just before the camera frame they go with.
                    wrist = wrist_view(rgb, step, args.frames)
                    msg = Image(header=Header(stamp=stamp(ts, t), frame_id="wrist"), height=args.height,
                                width=args.width, encoding="rgb8", is_bigendian=0, step=args.width * 3,
                                data=np.frombuffer(wrist.tobytes(), np.uint8))
                    writer.write(wrist_conn, t - 2, ts.serialize_cdr(msg, Image.__msgtype__))
                    state = proprio_state(ep, step, args.frames)
                    msg = JointState(header=Header(stamp=stamp(ts, t), frame_id="base"), name=[],
                                     position=np.array(state, np.float64), velocity=np.array([], np.float64),
                                     effort=np.array([], np.float64))
                    writer.write(proprio_conn, t - 1, ts.serialize_cdr(msg, JointState.__msgtype__))
                    if args.frames_dir:
                        name = f"wrist_{index:04d}.png"
                        PILImage.fromarray(wrist).save(args.frames_dir / name)
                        entry["wrist"].append(name)
                        entry["proprio"].append(state)
                if raw_conn is not None:
                    if args.fault == "wrong-type" and index == args.fault_after:
                        bad = writer.add_connection(RAW_TOPIC, String.__msgtype__, typestore=ts)
                        writer.write(bad, t, ts.serialize_cdr(String(data="not an image"), String.__msgtype__))
                    msg = Image(
                        header=header,
                        height=args.height,
                        width=args.width,
                        encoding="rgb8",
                        is_bigendian=0,
                        step=args.width * 3,
                        data=np.frombuffer(rgb.tobytes(), np.uint8),
                    )
                    writer.write(raw_conn, t, ts.serialize_cdr(msg, Image.__msgtype__))
                    if args.frames_dir:
                        name = f"raw_{index:04d}.png"
                        PILImage.fromarray(rgb).save(args.frames_dir / name)
                        entry["raw"].append(name)
                if comp_conn is not None:
                    buf = io.BytesIO()
                    fmt = "JPEG" if args.compression == "jpeg" else "PNG"
                    PILImage.fromarray(rgb).save(buf, format=fmt, **({"quality": 90} if fmt == "JPEG" else {}))
                    fmt_field = args.compression
                    if args.fault == "unknown-compression" and index == args.fault_after:
                        fmt_field = "webp"
                    msg = CompressedImage(header=header, format=fmt_field, data=np.frombuffer(buf.getvalue(), np.uint8))
                    writer.write(comp_conn, t, ts.serialize_cdr(msg, CompressedImage.__msgtype__))
                    if args.frames_dir:
                        name = f"compressed_{index:04d}.{'jpg' if fmt == 'JPEG' else 'png'}"
                        (args.frames_dir / name).write_bytes(buf.getvalue())
                        entry["compressed"].append(name)
                index += 1
            manifest["episodes"].append(entry)

    if args.fault == "truncated":
        mcap = next(args.out.glob("*.mcap"))
        data = mcap.read_bytes()
        mcap.write_bytes(data[: int(len(data) * 0.6)])
    if args.frames_dir:
        (args.frames_dir / "manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"wrote {args.out} ({index} frames, {args.episodes} episodes)")


if __name__ == "__main__":
    main()
