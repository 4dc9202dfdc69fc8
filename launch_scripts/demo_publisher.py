#!/usr/bin/env python3
"""Test publisher for the demo: streams the demo episode (tests/fixtures/frames) to
/camera/image_raw with an instruction, and prints each Action and CacheDiagnostics as they
come back, then the /diagnostics key/values."""

import argparse
import array
import time
from pathlib import Path

import numpy as np
import rclpy
from PIL import Image as PILImage
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from diagnostic_msgs.msg import DiagnosticArray
from gated_vla_msgs.msg import Action, CacheDiagnostics
from sensor_msgs.msg import Image
from std_msgs.msg import String

FRAMES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "frames"


def image_msg(rgb, frame_id):
    msg = Image()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
    msg.header.frame_id = frame_id
    msg.height, msg.width = rgb.shape[:2]
    msg.encoding, msg.step = "rgb8", rgb.shape[1] * 3
    msg.data = array.array("B", rgb.tobytes())
    return msg


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--instruction", default="Pick up the Red block and place it in the bowl")
    ap.add_argument("--rate", type=float, default=4.0, help="frames per second")
    ap.add_argument("--passes", type=int, default=2, help="times through the episode")
    args = ap.parse_args()
    frames = [np.asarray(PILImage.open(p).convert("RGB")) for p in sorted(FRAMES.glob("frame_*.png"))]

    rclpy.init()
    node = rclpy.create_node("gated_vla_demo_publisher")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    images = node.create_publisher(Image, "/camera/image_raw", qos_profile_sensor_data)
    instruction = node.create_publisher(String, "/vla/instruction", reliable)
    diagnostics = []

    def on_action(a):
        xyz = " ".join(f"{v:+.4f}" for v in a.action)
        print(f"action  episode {a.episode} step {a.step:2d} [{xyz}] tokens {[int(t) for t in a.token_ids]} margin {a.margin:.3f}")

    def on_cache(d):
        print(
            f"  cache {d.mode:9s} {d.cache_state:11s} gate_fired={d.gate_fired!s:5s} reused {d.reused_patches:3d} "
            f"static {d.static_patches:3d} tflops {d.tflops:.6f}/{d.tflops_full:.6f} {d.latency_ms:.1f} ms "
            f"dropped {d.dropped_frames} rejected {d.rejected_frames}"
        )

    node.create_subscription(Action, "/vla/action", on_action, reliable)
    node.create_subscription(CacheDiagnostics, "/vla/cache_diagnostics", on_cache, reliable)
    node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, reliable)

    print("waiting for gated_vla_node ...")
    while images.get_subscription_count() == 0 or instruction.get_subscription_count() == 0:
        rclpy.spin_once(node, timeout_sec=0.1)
    instruction.publish(String(data=args.instruction))
    print(f"instruction: {args.instruction!r}")
    for _ in range(5):
        rclpy.spin_once(node, timeout_sec=0.05)
    for p in range(args.passes):
        for i, rgb in enumerate(frames):
            images.publish(image_msg(rgb, f"demo_pass{p}_frame{i}"))
            deadline = time.monotonic() + 1.0 / args.rate
            while time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.01)
    n = len(diagnostics)
    deadline = time.monotonic() + 3.0
    while len(diagnostics) <= n and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    if diagnostics:
        status = diagnostics[-1].status[0]
        print(f"/diagnostics [{status.name}] {status.message}")
        for kv in status.values:
            print(f"  {kv.key}: {kv.value}")
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
