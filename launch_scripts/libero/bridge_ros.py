"""The bridge's ROS 2 side (rclpy): what a robot gives gated_vla_node (camera, wrist camera,
proprio, instruction, /clock) and what it takes back (Actions and chunks matched by stamp,
CacheDiagnostics, /diagnostics' counters), the node's ~/reset and its parameters.

Single-threaded: the executor is spun only while the bridge waits, so replies that come
while the env steps wait in the readers' histories (keep last 1000)."""

import array
import time

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from diagnostic_msgs.msg import DiagnosticArray
from gated_vla_msgs.msg import Action, ActionChunk, CacheDiagnostics
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger


class NodeAbsent(Exception):
    """No gated_vla_node answers (exit 3)."""


def qos(reliable=True, depth=10, latched=False):
    return QoSProfile(
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
    )


def stamp_ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def set_stamp(header, ns, frame_id):
    header.stamp.sec, header.stamp.nanosec = divmod(int(ns), 1_000_000_000)
    header.frame_id = frame_id


# /diagnostics counters that mean the node took a frame and will not answer it.
REFUSALS = ("frames_rejected", "frames_stale", "steps_failed", "actions_nonfinite", "actions_refused")


class NodeLink:
    """An rclpy participant on the node's domain that is the robot."""

    def __init__(self, domain, node="/gated_vla_node", prefix=""):
        self.node_fqn = node
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("libero_bridge", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        n = self.node
        # Reliable publishers match both a reliable and a best-effort (sensor data) reader.
        self.image_pub = n.create_publisher(Image, prefix + "/camera/image_raw", qos(depth=2))
        self.wrist_pub = n.create_publisher(Image, prefix + "/camera/wrist/image_raw", qos(depth=2))
        self.proprio_pub = n.create_publisher(JointState, prefix + "/vla/proprio", qos(depth=2))
        self.instruction_pub = n.create_publisher(String, prefix + "/vla/instruction", qos(depth=1, latched=True))
        self.clock_pub = n.create_publisher(Clock, "/clock", qos(depth=1))
        self.actions, self.chunks, self.cache = {}, {}, {}
        self.action_log = []  # (arrival, msg), for the beat
        inbox = qos(depth=1000)
        n.create_subscription(Action, prefix + "/vla/action", self._keep(self.actions, log=True), inbox)
        n.create_subscription(ActionChunk, prefix + "/vla/action_chunk", self._keep(self.chunks), inbox)
        n.create_subscription(CacheDiagnostics, prefix + "/vla/cache_diagnostics", self._keep(self.cache), inbox)
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, qos(depth=100))
        self.reset_client = n.create_client(Trigger, node + "/reset")
        self.params = AsyncParameterClient(n, node)
        self.callbacks = 0
        self.status = {}  # the node's latest /diagnostics key/values
        self.status_at = 0.0
        self.prefix = prefix
        self.recorder = None  # a bridge_bag.BagRecorder when --bag is given

    # --- plumbing ------------------------------------------------------------------

    def _keep(self, inbox, log=False):
        def callback(msg):
            self.callbacks += 1
            now = time.perf_counter()
            inbox.setdefault(stamp_ns(msg), []).append((now, msg))
            if log:
                self.action_log.append((now, msg))

        return callback

    def _on_diagnostics(self, msg):
        self.callbacks += 1
        for status in msg.status:
            if status.hardware_id == self.node_fqn:
                self.status = {kv.key: kv.value for kv in status.values}
                self.status_at = time.perf_counter()

    def spin_until(self, cond, timeout):
        deadline = time.perf_counter() + timeout
        while True:
            if cond():
                return True
            left = deadline - time.perf_counter()
            if left <= 0:
                return False
            self.executor.spin_once(timeout_sec=min(left, 0.005))

    def spin_for(self, seconds):
        self.spin_until(lambda: False, seconds)
        self.drain()

    def drain(self):
        """Handles what is waiting, without waiting for more."""
        idle = 0
        for _ in range(500):
            before = self.callbacks
            self.executor.spin_once(timeout_sec=0.0)
            idle = idle + 1 if self.callbacks == before else 0
            if idle >= 2:
                return

    def counter(self, key):
        try:
            return int(self.status.get(key, "0") or 0)
        except ValueError:
            return 0

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)

    # --- the node ------------------------------------------------------------------

    def connect(self, timeout):
        """Waits for the node: its camera subscription, Action publisher, reset and
        parameter services, and one /diagnostics message."""
        checks = [
            ("subscribes " + self.prefix + "/camera/image_raw", lambda: self.image_pub.get_subscription_count() > 0),
            ("publishes " + self.prefix + "/vla/action", lambda: self.node.count_publishers(self.prefix + "/vla/action") > 0),
            ("serves " + self.node_fqn + "/reset", self.reset_client.service_is_ready),
            ("serves its parameters", lambda: self.params.wait_for_services(timeout_sec=0.0)),
        ]
        if not self.spin_until(lambda: all(c() for _, c in checks), timeout):
            missing = next(what for what, c in checks if not c())
            raise NodeAbsent(f"no gated_vla_node {self.node_fqn} on ROS domain {self.ctx.get_domain_id()}: nothing "
                             f"{missing} within {timeout:.0f} s (is the node running, on this domain and namespace?)")
        # /diagnostics goes out at most once a second.
        self.spin_until(lambda: bool(self.status), 3.0)

    def _call(self, future, timeout, what):
        if not self.spin_until(future.done, timeout):
            raise NodeAbsent(f"the node did not answer {what} within {timeout:.0f} s")
        return future.result()

    def get_params(self, names, timeout=10.0):
        values = self._call(self.params.get_parameters(list(names)), timeout, "a parameter get").values
        return {k: parameter_value_to_python(v) for k, v in zip(names, values)}

    def set_params(self, timeout=10.0, **values):
        params = [Parameter(k, value=v) for k, v in values.items()]
        results = self._call(self.params.set_parameters(params), timeout, "a parameter set").results
        for (k, v), r in zip(values.items(), results):
            if not r.successful:
                raise RuntimeError(f"the node refused {k} := {v!r}: {r.reason}")

    def reset(self, timeout):
        """~/reset: the next frame starts a new episode. False when it does not answer."""
        self.actions.clear()
        self.chunks.clear()
        self.cache.clear()
        self.action_log.clear()
        future = self.reset_client.call_async(Trigger.Request())
        return self.spin_until(future.done, timeout) and future.result() is not None

    def instruct(self, text, timeout):
        """Publishes the task (latched) and waits until the node says it has it (its
        /diagnostics, at most a second), so that the first frame goes with it."""
        msg = String()
        msg.data = text
        self.instruction_pub.publish(msg)
        if self.status.get("instruction") != text:
            self.spin_until(lambda: self.status.get("instruction") == text, min(timeout, 3.0))
        self.instruction = text

    # --- one observation -------------------------------------------------------------

    def tick_clock(self, ns):
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(ns), 1_000_000_000)
        self.clock_pub.publish(msg)

    @staticmethod
    def image_msg(rgb, ns, frame_id):
        msg = Image()
        set_stamp(msg.header, ns, frame_id)
        h, w, _ = rgb.shape
        msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step = h, w, "rgb8", 0, 3 * w
        msg.data = array.array("B", rgb.tobytes())
        return msg

    def observe(self, ns, rgb, wrist=None, proprio=None):
        """/clock at the frame's time, the wrist image and proprio (first, so that the node
        has them when the camera frame triggers the step), then the camera frame."""
        self.tick_clock(ns)
        companions = []
        if wrist is not None:
            msg = self.image_msg(wrist, ns, "robot0_eye_in_hand")
            self.wrist_pub.publish(msg)
            self._record("/camera/wrist/image_raw", "image", msg, ns)
            companions.append(self.wrist_pub)
        if proprio is not None:
            msg = JointState()
            set_stamp(msg.header, ns, "robot0_base")
            msg.position = [float(p) for p in proprio]
            self.proprio_pub.publish(msg)
            self._record("/vla/proprio", "proprio", msg, ns)
            companions.append(self.proprio_pub)
        if companions:
            # Not acks: a reliable writer's first ack waits for its heartbeat (up to 3 s). A
            # companion that still comes late is seen in /diagnostics (frames_incomplete) and
            # the observation sent again (wait_answer).
            self.spin_for(0.02)
        msg = self.image_msg(rgb, ns, "agentview")
        self.image_pub.publish(msg)
        self._record("/camera/image_raw", "image", msg, ns)

    def _record(self, topic, kind, msg, ns):
        if self.recorder is not None:
            self.recorder.write(topic, kind, msg, ns)

    def record_episode_start(self, text, ns):
        """The bag's mark of a new episode: its instruction, at its first stamp."""
        msg = String()
        msg.data = text
        self._record("/vla/instruction", "instruction", msg, ns)

    def wait_answer(self, ns, chunk, timeout, resend):
        """The Action (chunk=False) or ActionChunk answering the frame stamped `ns`, and
        its arrival time; or (None, reason). `resend()` publishes the observation again:
        called when /diagnostics says the node set the frame aside for want of the
        instruction or a companion (a race that acks do not close)."""
        inbox = self.chunks if chunk else self.actions
        base = {k: self.counter(k) for k in ("frames_without_instruction", "frames_incomplete", *REFUSALS)}
        seen_at = self.status_at
        deadline = time.perf_counter() + timeout
        resends = 0
        while True:
            if self.spin_until(lambda: ns in inbox or self.status_at != seen_at, max(0.0, deadline - time.perf_counter())):
                if ns in inbox:
                    t, msg = inbox[ns][0]
                    return msg, t
                seen_at = self.status_at
                refused = [k for k in REFUSALS if self.counter(k) > base[k]]
                if refused:
                    return None, f"node: {refused[0]}: {self.status.get('last_error', '')}"
                if resends < 3:
                    if self.counter("frames_without_instruction") > base["frames_without_instruction"]:
                        self.instruct(self.instruction, 5.0)
                        resend()
                        resends += 1
                    elif self.counter("frames_incomplete") > base["frames_incomplete"]:
                        resend()
                        resends += 1
                    base = {k: self.counter(k) for k in base}
                continue
            return None, f"timeout: no {'ActionChunk' if chunk else 'Action'} for the frame stamped {ns / 1e9:.3f} s within {timeout:g} s"

    def diagnostics_for(self, stamps, timeout=2.0):
        """CacheDiagnostics of each stamp (those still missing waited for a little)."""
        self.spin_until(lambda: all(s in self.cache for s in stamps), timeout)
        return {s: self.cache[s][0][1] for s in stamps if s in self.cache}
