"""What the LIBERO bridge sends the node, as a rosbag2 bag (MCAP, written by `rosbags`), so
that `gvla replay` runs the same frames through full / VLA-Cache / gated afterwards.

Each episode starts with its instruction (std_msgs/String), then every observation as
published: the agentview camera (sensor_msgs/Image rgb8), and the wrist camera and proprio
when the checkpoint takes them. Log times are the frames' stamps (the env's time on the
bridge's per-episode base), so the bag replays at the env's pace. Replay it with
`gvla replay --bag DIR --episode-per-instruction`: LIBERO's consecutive episodes of a task
share their instruction, and only this marks where one ends.
"""

from rclpy.serialization import serialize_message
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TYPES = {
    "image": "sensor_msgs/msg/Image",
    "proprio": "sensor_msgs/msg/JointState",
    "instruction": "std_msgs/msg/String",
}


class BagRecorder:
    def __init__(self, path, prefix=""):
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.prefix = prefix
        self.connections = {}
        self.messages = 0

    def _connection(self, topic, kind):
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(
                self.prefix + topic, TYPES[kind], typestore=self.typestore)
        return self.connections[topic]

    def write(self, topic, kind, msg, log_ns):
        """`msg` (an rclpy message) as its CDR bytes, as DDS carried it."""
        self.writer.write(self._connection(topic, kind), int(log_ns), serialize_message(msg))
        self.messages += 1

    def close(self):
        self.writer.close()
