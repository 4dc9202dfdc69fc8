"""Fixtures: the built gated_vla_node binary as a subprocess, and an rclpy harness that talks
DDS to it. Each test gets its own ROS domain (so the node is shown to honor ROS_DOMAIN_ID)
and its own rclpy context. Run inside a private network namespace (tests/ros/run.sh)."""

import array
import itertools
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from diagnostic_msgs.msg import DiagnosticArray
from gated_vla_msgs.msg import Action, ActionChunk, CacheDiagnostics
from sensor_msgs.msg import CompressedImage, Image, JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

ROOT = Path(__file__).resolve().parents[2]
TARGET = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
PROFILE = os.environ.get("GATED_VLA_PROFILE", "debug")
NODE_BIN = Path(os.environ.get("GATED_VLA_NODE_BIN", TARGET / PROFILE / "gated_vla_node"))
GVLA_BIN = Path(os.environ.get("GVLA_BIN", TARGET / PROFILE / "gvla"))
FRAMES_DIR = ROOT / "tests" / "fixtures" / "frames"
# The node tests run the tiny random-weight fixture on the fixture frames (the embedded
# default is the simulator policy, which test_sim.py drives).
TINY = ROOT / "tests" / "fixtures" / "tiny-sharded"
SIM_POLICY = ROOT / "tests" / "fixtures" / "sim-policy"
DEMO_INSTRUCTION = "Pick up the Red block and place it in the bowl"

_domains = itertools.count(int(os.environ.get("GATED_VLA_TEST_DOMAIN", "40")))

RELIABLE = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)
INBOX = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
)


def demo_frames():
    from PIL import Image as PILImage

    return [np.asarray(PILImage.open(p).convert("RGB")) for p in sorted(FRAMES_DIR.glob("frame_*.png"))]


class NodeProcess:
    """gated_vla_node in a subprocess; its stderr goes to a log file."""

    def __init__(self, domain, args, log_path, env=None, wrap=()):
        """`wrap`: a command the node runs under (e.g. `ip netns exec NS`)."""
        self.log_path = log_path
        self.log = open(log_path, "wb")
        full_env = dict(os.environ, ROS_DOMAIN_ID=str(domain), RUST_LOG="info,ros2_client=warn,rustdds=error", **(env or {}))
        argv = [*wrap, str(NODE_BIN), *args]
        self.proc = subprocess.Popen(argv, stdout=self.log, stderr=subprocess.STDOUT, env=full_env)

    def text(self):
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, line=" ready", timeout=60.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if line in self.text():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"node exited with {self.proc.returncode}:\n{self.text()}")
            time.sleep(0.05)
        raise AssertionError(f"node not ready after {timeout} s:\n{self.text()}")

    def alive(self):
        return self.proc.poll() is None

    def rss_kib(self):
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    def stop(self, timeout=15.0):
        """Ctrl-C; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"node ignored SIGINT for {timeout} s:\n{self.text()}")
        self.log.close()
        return self.proc.returncode


class Harness:
    """An rclpy node that feeds gated_vla_node and records what it publishes."""

    def __init__(self, domain, node_fqn=None, image_topic=None, image_qos=None, robot=""):
        """`robot`: a robot's namespace (`/arm_a`) of a node serving several: its node and
        topics are under it (/diagnostics is shared)."""
        node_fqn = node_fqn or f"{robot}/gated_vla_node"
        image_topic = image_topic or f"{robot}/camera/image_raw"
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("gated_vla_tester" + robot.replace("/", "_"), context=self.ctx)
        self.robot = robot
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.node_fqn = node_fqn
        self.image_topic = image_topic
        self.actions, self.chunks, self.cache, self.diagnostics = [], [], [], []
        self.image_qos = image_qos or qos_profile_sensor_data
        self.image_pub = self.node.create_publisher(Image, image_topic, self.image_qos)
        self.compressed_pub = self.node.create_publisher(CompressedImage, image_topic + "/compressed", self.image_qos)
        self.wrist_pub = self.node.create_publisher(Image, robot + "/camera/wrist/image_raw", self.image_qos)
        self.proprio_pub = self.node.create_publisher(JointState, robot + "/vla/proprio", self.image_qos)
        self.instruction_pub = self.node.create_publisher(String, robot + "/vla/instruction", RELIABLE)
        self.node.create_subscription(Action, robot + "/vla/action", self._on(self.actions), INBOX)
        self.node.create_subscription(ActionChunk, robot + "/vla/action_chunk", self._on(self.chunks), INBOX)
        self.node.create_subscription(CacheDiagnostics, robot + "/vla/cache_diagnostics", self._on(self.cache), INBOX)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on(self.diagnostics), INBOX)
        self.params = AsyncParameterClient(self.node, node_fqn)
        self.reset_client = self.node.create_client(Trigger, node_fqn + "/reset")

    def _on(self, inbox):
        def callback(msg):
            inbox.append((time.time_ns(), msg))

        return callback

    def spin_until(self, cond, timeout=10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            self.executor.spin_once(timeout_sec=0.01)
        return cond()

    def wait_matched(self, timeout=20.0):
        ok = self.spin_until(
            lambda: self.image_pub.get_subscription_count() > 0
            and self.compressed_pub.get_subscription_count() > 0
            and self.instruction_pub.get_subscription_count() > 0
            and self.node.count_publishers(self.robot + "/vla/action") > 0
            and self.node.count_publishers(self.robot + "/vla/cache_diagnostics") > 0
            and self.params.wait_for_services(timeout_sec=0.0)
            and self.reset_client.service_is_ready(),
            timeout,
        )
        assert ok, "gated_vla_node was not discovered"

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)

    # --- messages -------------------------------------------------------------------

    @staticmethod
    def image(rgb, stamp_ns, encoding="rgb8", pad=0, frame_id="camera"):
        """An Image of `rgb` (HxWx3 uint8) in `encoding`, rows padded with `pad` bytes."""
        if encoding == "rgb8":
            px = rgb
        elif encoding == "bgr8":
            px = rgb[:, :, ::-1]
        elif encoding == "rgba8":
            px = np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
        elif encoding == "bgra8":
            px = np.concatenate([rgb[:, :, ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)
        elif encoding == "mono8":
            px = rgb[:, :, :1]
        elif encoding == "yuv422_yuy2":
            px = Harness.yuyv(rgb)
        elif encoding == "bayer_rggb8":
            px = np.stack([rgb[0::2, 0::2, 0], rgb[0::2, 1::2, 1], rgb[1::2, 0::2, 1], rgb[1::2, 1::2, 2]])
            px = px.reshape(2, 2, *px.shape[1:]).transpose(2, 0, 3, 1).reshape(*rgb.shape[:2], 1)
        else:
            raise ValueError(encoding)
        h, w, c = px.shape
        rows = np.ascontiguousarray(px).reshape(h, w * c)
        if pad:
            rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1)
        msg = Image()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.header.frame_id = frame_id
        msg.height, msg.width, msg.encoding, msg.step = h, w, encoding, w * c + pad
        msg.data = array.array("B", rows.tobytes())
        return msg

    @staticmethod
    def yuyv(rgb):
        """Packed Y0 U Y1 V (BT.601 studio range), as a usb_cam in YUYV mode publishes."""
        f = rgb.astype(np.float64)
        y = 16 + (65.481 * f[..., 0] + 128.553 * f[..., 1] + 24.966 * f[..., 2]) / 255
        u = 128 + (-37.797 * f[..., 0] - 74.203 * f[..., 1] + 112.0 * f[..., 2]) / 255
        v = 128 + (112.0 * f[..., 0] - 93.786 * f[..., 1] - 18.214 * f[..., 2]) / 255
        pairs = lambda c: (c[:, 0::2] + c[:, 1::2]) / 2
        packed = np.stack([y[:, 0::2], pairs(u), y[:, 1::2], pairs(v)], axis=-1)
        return np.clip(np.round(packed), 0, 255).astype(np.uint8).reshape(rgb.shape[0], rgb.shape[1], 2)

    @staticmethod
    def joint_state(position, stamp_ns):
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.position = [float(p) for p in position]
        return msg

    @staticmethod
    def compressed(data, fmt, stamp_ns, frame_id="camera"):
        msg = CompressedImage()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.header.frame_id = frame_id
        msg.format = fmt
        msg.data = array.array("B", data)
        return msg

    def instruct(self, text=DEMO_INSTRUCTION):
        msg = String()
        msg.data = text
        self.instruction_pub.publish(msg)
        # Reliable: wait until the node has it, so that the next frame goes with it.
        assert self.instruction_pub.wait_for_all_acked(Duration(seconds=10)), "instruction not acked"
        self.spin_until(lambda: False, 0.05)

    @staticmethod
    def stamp_of(msg):
        return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    def wait_for(self, inbox, stamp_ns, timeout=10.0):
        """The message in `inbox` whose header stamp is `stamp_ns`, with its arrival time."""
        found = []

        def cond():
            found[:] = [(t, m) for t, m in inbox if self.stamp_of(m) == stamp_ns]
            return bool(found)

        return found[0] if self.spin_until(cond, timeout) else None

    def send_and_wait(self, msg, timeout=10.0):
        """Publishes an image (raw or compressed) and waits for its Action. Best effort may
        lose a frame (e.g. before discovery settles), so it is sent again with a new stamp;
        `msg` keeps the stamp that got through."""
        pub = self.image_pub if isinstance(msg, Image) else self.compressed_pub
        for attempt in range(3):
            if attempt:
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
            pub.publish(msg)
            got = self.wait_for(self.actions, self.stamp_of(msg), timeout / 3)
            if got is not None:
                return got
        raise AssertionError(f"no action for the frame stamped {self.stamp_of(msg)}")

    def last_diagnostics(self, after_ns=0, timeout=5.0):
        """Key/values of the first /diagnostics message received after `after_ns`."""
        # Several nodes may publish /diagnostics: this harness's node's.
        ours = lambda: [m for t, m in self.diagnostics if t > after_ns and m.status[0].hardware_id == self.node_fqn]
        ok = self.spin_until(lambda: bool(ours()), timeout)
        assert ok, f"no /diagnostics from {self.node_fqn}"
        return {kv.key: kv.value for kv in ours()[0].status[0].values}

    # --- parameters and services ----------------------------------------------------

    def call(self, future, timeout=10.0):
        assert self.spin_until(future.done, timeout), "no answer"
        return future.result()

    def set_params(self, **values):
        params = [Parameter(k, value=v) for k, v in values.items()]
        return self.call(self.params.set_parameters(params)).results

    def get_param(self, name):
        value = self.call(self.params.get_parameters([name])).values[0]
        return parameter_value_to_python(value)

    def reset(self):
        return self.call(self.reset_client.call_async(Trigger.Request()))


@pytest.fixture
def domain():
    return next(_domains)


@pytest.fixture
def start_node(tmp_path, domain):
    started = []

    def start(*ros_args, env=None, wait=True, autostart=True):
        if not any(str(a).startswith("checkpoint:=") for a in ros_args):
            ros_args = ("-p", f"checkpoint:={TINY}", *ros_args)
        # Commands are off by default (a real robot's safe start); the tests read them.
        if not any(str(a).startswith("enable_output:=") for a in ros_args):
            ros_args = ("-p", "enable_output:=true", *ros_args)
        args = [*(["--autostart"] if autostart else []), "--ros-args", *ros_args]
        proc = NodeProcess(domain, args, tmp_path / f"node{len(started)}.log", env)
        started.append(proc)
        if wait:
            proc.wait_ready(" ready" if autostart else "unconfigured:")
        return proc

    yield start
    for proc in started:
        was_running = proc.alive()
        code = proc.stop()
        if was_running:
            assert code == 0, f"node exit code {code} after Ctrl-C:\n{proc.text()}"


@pytest.fixture
def harness(domain):
    made = []

    def make(**kwargs):
        h = Harness(domain, **kwargs)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()
