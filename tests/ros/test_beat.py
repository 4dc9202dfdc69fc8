"""On the beat: with control_rate > 0 the commands leave on the ticks of a fixed-rate clock,
at most one a tick, whatever the chunk length (1 for OpenVLA, 8 for the tiny OFT fixture),
the camera's rate or the step's time.

Measured on the TwistStamped commands' stamps (the node's clock when each left), for every
control rate x camera rate, OpenVLA and OFT, and a 1080p camera whose step cannot fit in
the period. The interval tables go to build/ros-figures.json ("beat ...") before anything is
asserted, so the same file measures an older binary (GATED_VLA_NODE_BIN=...)."""

import io
import os
import time

import numpy as np
from geometry_msgs.msg import TwistStamped
from PIL import Image as PILImage

from conftest import FRAMES_DIR, INBOX, RELIABLE, ROOT, Harness
from test_load import record

OFT = ROOT / "tests" / "fixtures" / "tiny-oft"
RATES = (2.0, 5.0, 10.0, 30.0)
CAMERAS = (15.0, 30.0)
SECONDS = float(os.environ.get("GATED_VLA_BEAT_SECONDS", "10"))
# The stream before the window opens: the first plans, the clock settling on a new rate.
WARMUP = 1.5


def rgb(name):
    return np.asarray(PILImage.open(FRAMES_DIR / name).convert("RGB"))


class Beat:
    """Streams a camera (and for OFT the wrist camera and proprio) and records the commands."""

    def __init__(self, h, oft=False, frame=None):
        self.h, self.oft = h, oft
        self.twists = []
        h.node.create_subscription(TwistStamped, "/vla/twist_cmd", h._on(self.twists), INBOX)
        self.frame = frame or (lambda ns: Harness.image(rgb("frame_000.png"), ns))
        self.wrist = rgb("wrist_000.png")

    def matched(self):
        h = self.h
        h.wait_matched()
        assert h.spin_until(lambda: h.node.count_publishers("/vla/twist_cmd") > 0)
        if self.oft:
            assert h.spin_until(lambda: h.wrist_pub.get_subscription_count() > 0
                                and h.proprio_pub.get_subscription_count() > 0)

    def stream(self, camera_hz, seconds):
        h, period = self.h, 1.0 / camera_hz
        start, i = time.monotonic(), 0
        while time.monotonic() - start < seconds:
            ns = time.time_ns()
            if self.oft:
                h.wrist_pub.publish(Harness.image(self.wrist, ns, frame_id="wrist"))
                h.proprio_pub.publish(Harness.joint_state([0.0] * 8, ns))
            msg = self.frame(ns)
            (h.image_pub if hasattr(msg, "encoding") else h.compressed_pub).publish(msg)
            i += 1
            h.spin_until(lambda: False, max(0.0, start + i * period - time.monotonic()))

    def measure(self, rate, camera_hz):
        """Commands of a window of SECONDS after WARMUP at `rate`: their stamps in seconds."""
        h = self.h
        h.set_params(control_rate=rate)
        h.spin_until(lambda: False, 0.1)
        opened = time.time_ns() + int(WARMUP * 1e9)
        h.cache.clear()
        self.stream(camera_hz, WARMUP + SECONDS)
        closed = opened + int(SECONDS * 1e9)
        stamps = [Harness.stamp_of(m) for _, m in self.twists]
        self.twists.clear()
        steps_ms = [m.latency_ms for t, m in h.cache if t > opened]
        kv = h.last_diagnostics(time.time_ns())
        window = np.array([s for s in stamps if opened <= s < closed], dtype=np.int64)
        return window * 1e-9, steps_ms, kv


def on_grid(stamps, period):
    """Each command's distance to the best-fitting grid: tick numbers from the gaps, then a
    least-squares line through (tick, stamp). The line's slope is fitted too: the stamps are
    wall-clock (ROS) time, the ticks monotonic time, and a wall clock being slewed runs a
    little fast or slow against it (0.5% seen on these machines)."""
    if len(stamps) < 2:
        return np.zeros(len(stamps))
    ticks = np.concatenate([[0], np.cumsum(np.maximum(1, np.round(np.diff(stamps) / period)))])
    slope, intercept = np.polyfit(ticks, stamps, 1)
    return np.abs(stamps - (intercept + slope * ticks))


def figures_of(stamps, rate, steps_ms, kv):
    gaps = np.diff(stamps)
    period = 1.0 / rate
    return {
        "commands": int(len(stamps)),
        "expected": round(rate * SECONDS),
        "median_ms": round(float(np.median(gaps)) * 1e3, 1) if len(gaps) else None,
        "p99_ms": round(float(np.percentile(gaps, 99)) * 1e3, 1) if len(gaps) else None,
        "min_ms": round(float(gaps.min()) * 1e3, 1) if len(gaps) else None,
        "off_tick_ms_p99": round(float(np.percentile(on_grid(stamps, period), 99)) * 1e3, 1)
        if len(stamps) else None,
        "step_ms_median": round(float(np.median(steps_ms)), 1) if steps_ms else None,
        "command_rate_hz": kv.get("command_rate_hz"),
    }


def check(label, stamps, rate, steps_ms, kv, fed=True):
    """The beat's promises: what holds always, and what holds when the step fits and every
    tick has something new to send (`fed`: a chunk streams, or the camera brings a new frame
    for each tick; OpenVLA's chunk of one at 30 Hz from a 15 Hz camera sends 15 commands a
    second, on ticks: a tick with nothing new sends nothing)."""
    period = 1.0 / rate
    gaps = np.diff(stamps)
    assert len(stamps) >= 2, f"{label}: {len(stamps)} commands"
    assert gaps.min() >= period / 2, f"{label}: two commands {gaps.min() * 1e3:.1f} ms apart"
    off = on_grid(stamps, period)
    tolerance = min(0.010, period / 4)
    assert np.mean(off <= tolerance) >= 0.97, f"{label}: off the ticks by {np.sort(off)[-5:] * 1e3} ms"
    fits = np.percentile(steps_ms, 95) < 0.6 * period * 1e3 and fed
    if fits:
        assert abs(len(stamps) - rate * SECONDS) <= 1, f"{label}: {len(stamps)} commands in {SECONDS} s"
        assert abs(np.percentile(gaps, 99) - period) <= 0.020, f"{label}: p99 gap {np.percentile(gaps, 99)}"
    return fits


def run_matrix(beat, model, min_fitted, chunk):
    """Every control rate x camera rate measured and recorded, then checked."""
    runs = []
    for rate in RATES:
        for camera in CAMERAS:
            stamps, steps_ms, kv = beat.measure(rate, camera)
            label = f"beat {model} control_rate {rate:g} Hz camera {camera:g} Hz"
            record(label, figures_of(stamps, rate, steps_ms, kv))
            # A frame at least every other tick, so that jitter never leaves a tick unfed.
            runs.append((label, stamps, rate, steps_ms, kv, chunk > 1 or camera >= 2 * rate))
    fitted = sum(check(*run) for run in runs)
    # The strict promises must have been checked somewhere: the tiny fixtures' steps fit the
    # slowest rates' periods on any machine the tests run on (OpenVLA's ~40 ms at 2 and 5 Hz,
    # OFT's 70-120 ms at 2 Hz).
    assert fitted >= min_fitted, f"only {fitted} configurations had steps that fit"


def test_openvla_one_command_a_tick(start_node, harness):
    start_node("-p", "twist_output:=true", "-p", "watchdog_timeout:=0.0", "-p", "stale_image_timeout:=0.0",
               "-p", "control_rate:=5.0")
    h = harness()
    beat = Beat(h)
    beat.matched()
    h.instruct()
    run_matrix(beat, "openvla (chunk 1)", min_fitted=4, chunk=1)


def test_oft_chunk_streams_on_the_beat(start_node, harness):
    start_node("-p", f"checkpoint:={OFT}", "-p", "twist_output:=true", "-p", "watchdog_timeout:=0.0",
               "-p", "stale_image_timeout:=0.0", "-p", "control_rate:=5.0", "-p", "max_sync_skew:=0.0")
    h = harness()
    beat = Beat(h, oft=True)
    beat.matched()
    h.instruct("pick up the red block")
    run_matrix(beat, "oft (chunk 8)", min_fitted=2, chunk=8)


def test_a_step_longer_than_the_period_still_lands_on_ticks(start_node, harness):
    """A 1080p camera through tf_eval: its JPEG round trip and lanczos3 take several 100 Hz
    periods (~30 ms here; a 30 Hz beat no longer tells, as the step got faster). Commands
    come every few ticks, on ticks, and /diagnostics says the rate the node sustains."""
    y, x = np.mgrid[0:1080, 0:1920]
    big = np.stack([(x // 15) % 256, (y // 9) % 256, ((x + y) // 24) % 256], axis=-1).astype(np.uint8)
    buf = io.BytesIO()
    PILImage.fromarray(big).save(buf, "JPEG", quality=90)
    data = buf.getvalue()
    start_node("-p", "twist_output:=true", "-p", "watchdog_timeout:=0.0", "-p", "stale_image_timeout:=0.0",
               "-p", "image_pipeline:=tf_eval", "-p", "image_qos_reliability:=reliable")
    h = harness(image_qos=RELIABLE)
    beat = Beat(h, frame=lambda ns: Harness.compressed(data, "jpeg", ns))
    beat.matched()
    h.instruct()
    rate = 100.0
    stamps, steps_ms, kv = beat.measure(rate, 15.0)
    label = "beat openvla 1080p tf_eval control_rate 100 Hz camera 15 Hz"
    record(label, figures_of(stamps, rate, steps_ms, kv))
    assert np.median(steps_ms) > 1e3 / rate, f"the step fits ({np.median(steps_ms)} ms): not the case tested"
    assert not check(label, stamps, rate, steps_ms, kv)
    sustained = len(stamps) / SECONDS
    reported = float(kv["command_rate_hz"])
    assert reported < 0.8 * rate and abs(reported - sustained) <= 0.3 * sustained, (reported, sustained)
    assert int(kv["ticks_without_command"]) > 0
