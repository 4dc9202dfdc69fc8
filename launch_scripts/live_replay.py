#!/usr/bin/env python3
"""Plays a recorded bag into the running gated_vla_node over DDS and records what the node
publishes into a new bag.

  . launch_scripts/env.sh      # rclpy + the built gated_vla_msgs (launch_scripts/build_msgs.sh)
  live_replay.py BAG OUT_BAG [--rate 1.0] [--image-topic T] [--instruction-topic T] [--restamp]

Messages of the image topic (sensor_msgs Image or CompressedImage) and the instruction topic
(std_msgs String) are published as recorded, raw CDR, at the recorded pace divided by --rate
(2.0 plays twice as fast). --restamp rewrites each image's header stamp to the current time
(for a node with stale_image_timeout set; its actions then carry the new stamps). Images go to --publish-image-topic (default: the node's
/camera/image_raw, or its /compressed sibling for CompressedImage), instructions to
/vla/instruction. Everything the node publishes on /vla/action and /vla/cache_diagnostics is
written to OUT_BAG (rosbag2, MCAP), stamped with the time it arrived. The script waits for
the node before it plays and, after the last frame, until an action came for every frame
or --drain seconds passed without one.

Needs: rclpy (ROS 2 Jazzy), gated_vla_msgs, and pip install rosbags.
"""

import argparse
import importlib
import time
from pathlib import Path

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

ROOT = Path(__file__).resolve().parents[1]
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
OUTPUTS = {
    "/vla/action": "gated_vla_msgs/msg/Action",
    "/vla/cache_diagnostics": "gated_vla_msgs/msg/CacheDiagnostics",
}
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
INBOX = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def ros_type(name):
    """The rclpy class of "pkg/msg/Type"."""
    pkg, _, cls = name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), cls)


def typestore_with_ours():
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name in OUTPUTS.values():
        text = (ROOT / "msg" / (name.rsplit("/", 1)[1] + ".msg")).read_text()
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def read_bag(path, image_topic, instruction_topic):
    """(log_time, topic, msgtype, raw CDR) of the played topics, in time order."""
    with AnyReader([Path(path)]) as reader:
        images = [c for c in reader.connections if c.msgtype in IMAGE_TYPES]
        if image_topic:
            images = [c for c in images if c.topic == image_topic]
        topics = {c.topic for c in images}
        if len(topics) != 1:
            raise SystemExit(f"need exactly one image topic, found {sorted(topics)}: use --image-topic")
        texts = [c for c in reader.connections if c.topic == instruction_topic and c.msgtype == "std_msgs/msg/String"]
        conns = images + texts
        return [(t, c.topic, c.msgtype, bytes(raw)) for c, t, raw in reader.messages(connections=conns)]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag")
    ap.add_argument("out_bag", type=Path)
    ap.add_argument("--rate", type=float, default=1.0, help="playback speed factor (1.0: as recorded)")
    ap.add_argument("--image-topic", help="the bag's image topic (default: its only one)")
    ap.add_argument("--instruction-topic", default="/vla/instruction")
    ap.add_argument("--publish-image-topic", help="where to publish frames (default: the node's topic)")
    ap.add_argument("--restamp", action="store_true", help="stamp images with the current time")
    ap.add_argument("--node-timeout", type=float, default=30.0, help="seconds to wait for the node")
    ap.add_argument("--drain", type=float, default=10.0, help="seconds to wait for late actions")
    args = ap.parse_args()
    if args.rate <= 0:
        raise SystemExit("--rate must be > 0")

    messages = read_bag(args.bag, args.image_topic, args.instruction_topic)
    image_type = next((m[2] for m in messages if m[2] in IMAGE_TYPES), None)
    if image_type is None:
        raise SystemExit("the bag has no frames on its image topic")
    image_out = args.publish_image_topic or (
        "/camera/image_raw" if image_type == IMAGE_TYPES[0] else "/camera/image_raw/compressed"
    )
    frames = sum(1 for m in messages if m[2] in IMAGE_TYPES)

    rclpy.init()
    node = rclpy.create_node("gated_vla_live_replay")
    image_pub = node.create_publisher(ros_type(image_type), image_out, qos_profile_sensor_data)
    text_pub = node.create_publisher(ros_type("std_msgs/msg/String"), "/vla/instruction", RELIABLE)
    received = {topic: [] for topic in OUTPUTS}
    for topic, msgtype in OUTPUTS.items():
        node.create_subscription(
            ros_type(msgtype), topic, lambda raw, topic=topic: received[topic].append((time.time_ns(), raw)), INBOX, raw=True
        )

    def spin_until(cond, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not cond():
            rclpy.spin_once(node, timeout_sec=0.01)
        return cond()

    ready = spin_until(
        lambda: image_pub.get_subscription_count() > 0
        and text_pub.get_subscription_count() > 0
        and all(node.count_publishers(t) > 0 for t in OUTPUTS),
        args.node_timeout,
    )
    if not ready:
        raise SystemExit(f"gated_vla_node not found within {args.node_timeout} s (is it running, same ROS_DOMAIN_ID?)")
    # Matching is mutual: give the node's side a moment to see us too.
    spin_until(lambda: False, 0.5)

    ts = typestore_with_ours()
    t_bag0, t_wall0 = messages[0][0], time.monotonic()
    for t, topic, msgtype, raw in messages:
        due = t_wall0 + (t - t_bag0) / 1e9 / args.rate
        spin_until(lambda: time.monotonic() >= due, max(0.0, due - time.monotonic()) + 0.001)
        if msgtype in IMAGE_TYPES:
            if args.restamp:
                msg = ts.deserialize_cdr(raw, msgtype)
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
                raw = bytes(ts.serialize_cdr(msg, msgtype))
            image_pub.publish(raw)
        else:
            text_pub.publish(raw)
    print(f"played {len(messages)} messages ({frames} frames) in {time.monotonic() - t_wall0:.1f} s")

    actions = received["/vla/action"]
    while len(actions) < frames:
        before = len(actions)
        if not spin_until(lambda: len(actions) > before, args.drain):
            break
    # The node publishes each step's diagnostics right after its action: wait for the last ones.
    diagnostics = received["/vla/cache_diagnostics"]
    spin_until(lambda: len(diagnostics) >= len(actions), args.drain)
    node.destroy_node()
    rclpy.shutdown()

    with Writer(args.out_bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for topic, msgtype in OUTPUTS.items():
            conn = writer.add_connection(topic, msgtype, typestore=ts)
            for t, raw in received[topic]:
                writer.write(conn, t, raw)
    print(f"recorded {len(actions)} actions for {frames} frames into {args.out_bag}")
    if len(actions) < frames:
        print(f"warning: {frames - len(actions)} frames got no action (dropped by the node or lost): try a lower --rate")


if __name__ == "__main__":
    main()
