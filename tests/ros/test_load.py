"""640x480 frames: end-to-end overhead, and a 30 Hz stream while inference runs slower.

The figures go to stdout (pytest -s, or the -v summary) and to build/ros-figures.json."""

import json
import os
import statistics
import time

import numpy as np
from rclpy.parameter import Parameter

from conftest import ROOT, Harness

LOAD_SECONDS = float(os.environ.get("GATED_VLA_LOAD_SECONDS", "20"))
FIGURES = ROOT / "build" / "ros-figures.json"


def record(key, value):
    FIGURES.parent.mkdir(parents=True, exist_ok=True)
    figures = json.loads(FIGURES.read_text()) if FIGURES.exists() else {}
    figures[key] = value
    FIGURES.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"{key}: {json.dumps(value)}")


def frame_640x480(seed):
    rng = np.random.default_rng(seed)
    img = np.zeros((480, 640, 3), np.uint8)
    img[:] = (90, 110, 130)
    x, y = rng.integers(40, 560), rng.integers(40, 400)
    img[y : y + 40, x : x + 40] = (200, 30, 30)
    return img


def stamp(msg):
    ns = time.time_ns()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
    return ns


def test_end_to_end_overhead_640x480(start_node, harness):
    """Image stamp to Action in rclpy, minus the inference time the node reports."""
    start_node()
    h = harness()
    h.wait_matched()
    h.instruct()
    overheads, latencies = [], []
    for i in range(40):
        msg = Harness.image(frame_640x480(i % 4), 0)
        stamp(msg)
        t_recv, _ = h.send_and_wait(msg)
        ns = Harness.stamp_of(msg)
        _, diag = h.wait_for(h.cache, ns)
        if i >= 5:  # after warm-up
            latencies.append(diag.latency_ms)
            overheads.append((t_recv - ns) / 1e6 - diag.latency_ms)
    node_side = [float(kv.value) for _, m in h.diagnostics for kv in m.status[0].values if kv.key == "node_overhead_ms"]
    overheads.sort()
    figures = {
        "node_side_median_ms": round(statistics.median(node_side), 3),
        "median_ms": round(statistics.median(overheads), 3),
        "p90_ms": round(overheads[int(0.9 * len(overheads))], 3),
        "max_ms": round(overheads[-1], 3),
        "inference_median_ms": round(statistics.median(latencies), 3),
        "frames": len(overheads),
    }
    record("overhead_640x480", figures)
    # The target is 5 ms (about 3-4.5 ms measured on 2 shared cores); the bound leaves room
    # for a busy machine and still catches a queue or a copy storm.
    assert figures["median_ms"] < 10.0, figures


def test_30hz_load_memory_flat_drops_counted_parameters_answered(start_node, harness):
    # f16 on CPU: the demo model runs slower than the 33 ms between frames.
    node = start_node("-p", "dtype:=f16")
    h = harness()
    h.wait_matched()
    h.instruct()
    frames = [Harness.image(frame_640x480(i), 0) for i in range(8)]
    published, rss, param_answers = 0, [], []
    start = time.monotonic()
    next_frame, next_sample, next_param = start, start, start + 0.5
    pending = None
    while time.monotonic() - start < LOAD_SECONDS:
        now = time.monotonic()
        if now >= next_frame:
            msg = frames[published % len(frames)]
            stamp(msg)
            h.image_pub.publish(msg)
            published += 1
            next_frame += 1 / 30
        if now >= next_sample:
            rss.append((now - start, node.rss_kib()))
            next_sample += 0.5
        if pending is None and now >= next_param:
            value = 0.6 if len(param_answers) % 2 else 0.65
            pending = (now, h.params.set_parameters([Parameter("margin_threshold", value=value)]))
        if pending is not None and pending[1].done():
            assert pending[1].result().results[0].successful
            param_answers.append(time.monotonic() - pending[0])
            pending, next_param = None, time.monotonic() + 1.0
        h.executor.spin_once(timeout_sec=max(0.0, min(next_frame, next_sample) - time.monotonic()))
    assert node.alive()
    kv = h.last_diagnostics(after_ns=time.time_ns() + 1_500_000_000)
    counts = {k: int(v) for k, v in kv.items() if k.startswith(("frames_", "steps_", "actions_"))}
    fates = sum(counts[k] for k in [
        "frames_dropped", "frames_rejected", "frames_stale", "frames_without_instruction",
        "frames_incomplete", "steps_failed", "actions_nonfinite", "frames_planned",
    ])
    h.spin_until(lambda: len(h.actions) >= counts["actions_published"], 5)

    warm = [kib for t, kib in rss if t >= LOAD_SECONDS * 0.25]
    figures = {
        "seconds": LOAD_SECONDS,
        "published": published,
        "received": counts["frames_received"],
        "dropped": counts["frames_dropped"],
        "actions": counts["actions_published"],
        "actions_in_rclpy": len(h.actions),
        "inference_ms_median": round(statistics.median(d.latency_ms for _, d in h.cache), 2),
        "rss_mib_first_quarter_end": round(warm[0] / 1024, 1),
        "rss_mib_end": round(warm[-1] / 1024, 1),
        "rss_mib_max": round(max(kib for _, kib in rss) / 1024, 1),
        "param_calls": len(param_answers),
        "param_answer_max_s": round(max(param_answers), 3),
    }
    record("load_640x480_30hz", figures)
    assert counts["frames_received"] <= published
    assert counts["frames_received"] >= 0.9 * published, "frames lost on loopback"
    assert fates == counts["frames_received"], counts
    assert len(h.actions) == counts["actions_published"]
    assert counts["frames_dropped"] > 0, "inference was expected to be slower than 30 Hz"
    assert counts["actions_published"] > 0
    assert warm[-1] - warm[0] < 16 * 1024, figures  # KiB: flat within 16 MiB after warm-up
    assert len(param_answers) >= LOAD_SECONDS / 2 and max(param_answers) < 2.0, figures
