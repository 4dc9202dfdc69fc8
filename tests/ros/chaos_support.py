"""The chaos soak's pieces (tests/ros/test_chaos.py): its settings, the disturbances and
parameters it draws from, the RunPolicy client it kills, and the per-robot bookkeeping."""

import io
import os
import subprocess
import time
from pathlib import Path

from lifecycle_msgs.srv import ChangeState

from conftest import DEMO_INSTRUCTION

CHAOS_SECONDS = float(os.environ.get("GATED_VLA_CHAOS_SECONDS", "60"))
ROBOTS = ["/arm_a", "/arm_b"]
FPS = 5.0
WATCHDOG_S = 0.5
MAX_PIXELS = 200_000  # the fixture frames are 224x224 (50 176 px); oversize: 640x480
RECOVERY_S = 2.0
STALL_S = 20.0
INSTRUCTIONS = [DEMO_INSTRUCTION, "open the drawer", "push the blue block to the left", "stack the cups"]
GOAL_INSTRUCTIONS = ["pick up the red block", "put the bowl on the plate"]
VALID_KINDS = ("raw", "jpeg")
MALFORMED = ("bad_encoding", "wrong_step", "wrong_size", "truncated", "corrupt_jpeg")
OVERSIZE = ("oversize_raw", "oversize_png")
DISTURBANCES = (
    "camera_restart", "instruction", "reactivate", "reconfigure", "param_valid",
    "param_invalid", "malformed", "oversize", "client_kill", "camera_pause",
)
# Live parameters and values the soak may set: each keeps the robot answering.
VALID_PARAMS = {
    "margin_threshold": [0.1, 0.3, 0.5, 0.8],
    "cache_mode": ["gated", "full", "vla_cache"],
    "gate_mode": ["previous", "verify"],
    "stale_image_timeout": [2.0, 3.0, 5.0],
    "watchdog_timeout": [0.4, 0.5, 0.6],
    "similarity_threshold": [0.9, 0.99],
}
# On the control clock the ticks send the actions: the rate-driven path, and back; set in
# half the valid sets beside the others.
CONTROL_RATES = [0.0, 10.0, 20.0]
# (name, value, part of the reason it is refused with).
INVALID_PARAMS = [
    ("margin_threshold", 1.5, "outside [0, 1]"),
    ("margin_threshold", "high", "from Double to String"),
    ("cache_mode", "lru", "unknown cache mode"),
    ("gate_mode", "sometimes", "previous or verify"),
    ("stale_image_timeout", -1.0, "outside"),
    ("watchdog_timeout", 100.0, "outside"),
    ("max_image_pixels", 0, "outside"),
    ("checkpoint", "/elsewhere", "read when the node configures"),
    ("image_qos_depth", 5, "read when the node configures"),
    ("robots", ["x"], "read when the process starts"),
]

# A RunPolicy client as a user would run it: its own process and DDS participant.
CLIENT = r"""
import sys
import time
import rclpy
from rclpy.action import ActionClient
from gated_vla_msgs.action import RunPolicy

name, instruction, max_steps, max_duration = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
rclpy.init()
node = rclpy.create_node("chaos_run_policy_client")
client = ActionClient(node, RunPolicy, name)
deadline = time.monotonic() + 60
while not client.server_is_ready():
    rclpy.spin_once(node, timeout_sec=0.01)
    if time.monotonic() > deadline:
        print("no server", flush=True)
        sys.exit(2)
goal = RunPolicy.Goal(instruction=instruction, max_steps=max_steps, max_duration=max_duration)
sent = client.send_goal_async(goal, feedback_callback=lambda f: print("feedback", f.feedback.step, flush=True))
rclpy.spin_until_future_complete(node, sent, timeout_sec=30)
handle = sent.result()
if handle is None or not handle.accepted:
    print("rejected", flush=True)
    sys.exit(3)
print("accepted", flush=True)
result = handle.get_result_async()
rclpy.spin_until_future_complete(node, result, timeout_sec=60)
if not result.done():
    print("no result", flush=True)
    sys.exit(4)
r = result.result()
print("result", r.status, r.result.outcome, r.result.steps, r.result.message, flush=True)
"""


def proc_status(pid):
    """VmRSS (KiB) and Threads of a process."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
    return int(fields["VmRSS"].split()[0]), int(fields["Threads"])


def thread_stacks(pid):
    """Every thread's stack of `pid`, by gdb (or each thread's name and kernel wait)."""
    try:
        out = subprocess.run(
            ["gdb", "-p", str(pid), "-batch", "-ex", "set pagination off", "-ex", "thread apply all bt"],
            capture_output=True, text=True, timeout=120,
        )
        if "Thread" in out.stdout:
            return out.stdout
        text = out.stdout + out.stderr
    except (OSError, subprocess.TimeoutExpired) as e:
        text = f"gdb failed: {e}"
    tasks = []
    for task in sorted(Path(f"/proc/{pid}/task").iterdir()):
        read = lambda f: (task / f).read_text(errors="replace").strip() if (task / f).exists() else "?"
        tasks.append(f"{task.name} {read('comm')} wchan={read('wchan')}")
    return text + "\n" + "\n".join(tasks)


def percentile(values, q):
    values = sorted(values)
    return values[min(len(values) - 1, int(round(q / 100 * (len(values) - 1))))]


def encoded(rgb, fmt):
    from PIL import Image as PILImage

    out = io.BytesIO()
    PILImage.fromarray(rgb).save(out, format=fmt)
    return out.getvalue()


class Recovery:
    def __init__(self, kind):
        self.kind = kind
        self.first = None  # (stamp, send time ns) of the first valid frame after it
        self.seconds = None
        self.action = None


class Robot:
    def __init__(self, idx, name, h):
        self.idx, self.name, self.h = idx, name, h
        self.fqn = name + "/gated_vla_node"
        self.change = h.node.create_client(ChangeState, self.fqn + "/change_state")
        # stamp -> (kind, lifecycle state when sent, frame_id)
        self.sent = {}
        self.state = "active"
        self.camera_on = False
        self.queue = []  # frames of these kinds go out next, in place of valid ones
        self.next_frame = 0.0
        self.last_stamp = 0
        self.seen = 0  # actions checked so far
        self.answers = []  # when each Action arrived (monotonic)
        self.last_answer = time.monotonic()
        # Not expected to answer (being disturbed, not yet instructed), and since when; the
        # spans it was, for the longest silence while undisturbed.
        self.quiet, self.quiet_from, self.spans = True, time.monotonic(), []
        self.recovering = None
        self.instruction = None
        self.params = {}

    def hush(self):
        if not self.quiet:
            self.quiet, self.quiet_from = True, time.monotonic()

    def unhush(self):
        if self.quiet:
            self.spans.append((self.quiet_from, time.monotonic()))
            self.quiet, self.last_answer = False, time.monotonic()

    def longest_silence(self):
        """The longest time between two Actions with no disturbance of its own between."""
        gaps = [b - a for a, b in zip(self.answers, self.answers[1:])
                if not any(s < b and e > a for s, e in self.spans + [(self.quiet_from, 1e18)] * self.quiet)]
        return max(gaps, default=0.0)
