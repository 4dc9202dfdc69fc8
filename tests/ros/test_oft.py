"""gated_vla_node with an OpenVLA-OFT checkpoint over DDS: two cameras and proprio in, the
whole chunk on /vla/action_chunk, its actions streamed one per control tick, the next chunk
planned when the current one runs out, or while it streams (replan_remaining)."""

import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from conftest import FRAMES_DIR, GVLA_BIN, RELIABLE, ROOT, Harness

OFT = ROOT / "tests" / "fixtures" / "tiny-oft"
REFERENCE = json.loads((OFT / "reference" / "reference.json").read_text())
RELIABLE_IMAGES = ["-p", f"checkpoint:={OFT}", "-p", "image_qos_reliability:=reliable", "-p", "stale_image_timeout:=0.0"]


def rgb(name):
    return np.asarray(PILImage.open(FRAMES_DIR / name).convert("RGB"))


def predict_chunk(i):
    args = [str(GVLA_BIN), "predict", "--checkpoint", str(OFT), "--mode", "full",
            str(FRAMES_DIR / f"frame_{i:03d}.png"), "--wrist", str(FRAMES_DIR / f"wrist_{i:03d}.png"),
            "--proprio=" + ",".join(map(str, REFERENCE["proprio"][i])), "--instruction", REFERENCE["instruction"]]
    out = subprocess.run(args, check=True, capture_output=True, text=True).stdout
    step = json.loads(out.splitlines()[0])
    return np.array(step["action_chunk"]), np.array(step["token_ids"]).reshape(-1, 7)


def observe(h, i, stamp, wrist_stamp=None, proprio=None):
    """Wrist image and proprio first, then the camera frame that triggers the step."""
    h.wrist_pub.publish(Harness.image(rgb(f"wrist_{i:03d}.png"), wrist_stamp or stamp, frame_id="wrist"))
    h.proprio_pub.publish(Harness.joint_state(proprio or REFERENCE["proprio"][i], stamp))
    h.spin_until(lambda: False, 0.2)
    h.image_pub.publish(Harness.image(rgb(f"frame_{i:03d}.png"), stamp))


def matched(h):
    h.wait_matched()
    assert h.spin_until(lambda: h.wrist_pub.get_subscription_count() > 0
                        and h.proprio_pub.get_subscription_count() > 0
                        and h.node.count_publishers("/vla/action_chunk") > 0)


def test_chunk_streams_one_action_per_tick_and_replans_when_it_runs_out(start_node, harness):
    expected = [predict_chunk(0), predict_chunk(1)]
    rate = 20.0
    # The test's camera sends two frames only: no watchdog cuts the second chunk short.
    node = start_node(*RELIABLE_IMAGES, "-p", "cache_mode:=full", "-p", f"control_rate:={rate}",
                      "-p", "watchdog_timeout:=0.0")
    h = harness(image_qos=RELIABLE)
    matched(h)
    # OpenVLA-OFT's cache defaults, since none was given.
    assert h.get_param("margin_threshold") == 0.5
    assert h.get_param("max_reused_patches") == 150 and h.get_param("task_relevant_patches") == 100
    h.instruct(REFERENCE["instruction"])

    first, second = time.time_ns(), time.time_ns() + 1
    observe(h, 0, first)
    got = h.wait_for(h.chunks, first, 20)
    assert got is not None, "no chunk"
    chunk = got[1]
    assert (chunk.chunk_size, chunk.action_dim, chunk.step) == (8, 7, 0)
    rows = np.array(chunk.actions).reshape(8, 7)
    assert np.allclose(rows, expected[0][0], rtol=1e-6, atol=1e-9)
    # The next observation waits in the inbox while the chunk streams.
    observe(h, 1, second)

    assert h.spin_until(lambda: sum(Harness.stamp_of(m) == first for _, m in h.actions) == 8, 10)
    streamed = [(t, m) for t, m in h.actions if Harness.stamp_of(m) == first]
    assert [m.chunk_index for _, m in streamed] == list(range(8))
    for (_, m), row, tokens in zip(streamed, rows, expected[0][1]):
        assert np.array_equal(m.action, row) and m.step == 0 and list(m.token_ids) == list(tokens)
    # One per tick, not a burst (loose bounds: arrival times in rclpy carry scheduling jitter).
    gaps = np.diff([t for t, _ in streamed]) * 1e-9
    assert np.median(gaps) > 0.7 / rate and gaps.sum() > 0.7 * 7 / rate, gaps

    got = h.wait_for(h.chunks, second, 10)
    assert got is not None, "no second chunk"
    assert got[1].step == 1
    assert got[0] >= streamed[-1][0], "replanned before the chunk ran out"
    assert np.allclose(np.array(got[1].actions).reshape(8, 7), expected[1][0], rtol=1e-6, atol=1e-9)
    kv = h.last_diagnostics(after_ns=time.time_ns() + 0.6e9)
    assert kv["frames_planned"] == "2" and kv["frames_dropped"] == "0", kv
    assert int(kv["actions_published"]) == 16
    assert node.alive()


def test_missing_unsynced_or_misshapen_inputs_are_counted_not_fatal(start_node, harness):
    node = start_node(*RELIABLE_IMAGES)
    h = harness(image_qos=RELIABLE)
    matched(h)
    h.instruct(REFERENCE["instruction"])

    def last(after_ns):
        return h.last_diagnostics(after_ns=after_ns)

    t = time.time_ns()
    h.image_pub.publish(Harness.image(rgb("frame_000.png"), t))
    kv = last(t + 0.5e9)
    assert kv["frames_incomplete"] == "1" and "no wrist image yet" in kv["last_error"], kv

    t = time.time_ns()
    observe(h, 0, t, wrist_stamp=t - 1_000_000_000)
    kv = last(t + 0.7e9)
    assert kv["frames_incomplete"] == "2" and "past max_sync_skew" in kv["last_error"], kv

    t = time.time_ns()
    observe(h, 0, t, proprio=[0.1, 0.2, 0.3])
    kv = last(t + 0.7e9)
    assert kv["steps_failed"] == "1" and "proprio has 3 values" in kv["last_error"], kv

    t = time.time_ns()
    observe(h, 0, t)
    got = h.wait_for(h.actions, t, 20)
    assert got is not None and got[1].chunk_index == 0
    assert h.wait_for(h.chunks, t, 5)[1].chunk_size == 8
    # Frame-driven (control_rate 0): one action per frame, the chunk's first.
    h.spin_until(lambda: False, 0.5)
    assert sum(Harness.stamp_of(m) == t for _, m in h.actions) == 1
    assert node.alive()


CHUNK_CHECKPOINT = os.environ.get("GATED_VLA_CHUNK_CHECKPOINT", str(OFT))
CHUNK_SECONDS = float(os.environ.get("GATED_VLA_CHUNK_SECONDS", "5"))
CHUNK_RATE = float(os.environ.get("GATED_VLA_CHUNK_RATE", "20"))
CHUNK_REPLAN = int(os.environ.get("GATED_VLA_CHUNK_REPLAN", "6"))


def stream_at_30hz(h, seconds):
    """Camera, wrist camera and proprio at 30 Hz, each frame stamped as sent."""
    period, start, i = 1 / 30, time.monotonic(), 0
    while time.monotonic() - start < seconds:
        k = i % 6
        ns = time.time_ns()
        h.wrist_pub.publish(Harness.image(rgb(f"wrist_{k:03d}.png"), ns, frame_id="wrist"))
        h.proprio_pub.publish(Harness.joint_state(REFERENCE["proprio"][k], ns))
        h.image_pub.publish(Harness.image(rgb(f"frame_{k:03d}.png"), ns))
        i += 1
        h.spin_until(lambda: False, max(0.0, start + i * period - time.monotonic()))


def test_chunks_execute_on_time_with_early_planning(start_node, harness):
    """A 30 Hz camera drives the node at control_rate; with replan_remaining the next chunk
    is planned while the current one streams. No action goes out twice or out of order;
    the command gaps (median, p99, max) are figures, with and without early planning
    (GATED_VLA_CHUNK_CHECKPOINT=<oft-mid> for the measured ones)."""
    from test_load import record

    figures = {}
    for replan in (0, CHUNK_REPLAN):
        node = start_node("-p", f"checkpoint:={CHUNK_CHECKPOINT}", "-p", "stale_image_timeout:=0.0",
                          "-p", f"control_rate:={CHUNK_RATE}", "-p", f"replan_remaining:={replan}",
                          "-p", "watchdog_timeout:=0.0")
        h = harness()
        matched(h)
        h.instruct(REFERENCE["instruction"])
        stream_at_30hz(h, CHUNK_SECONDS)
        kv = h.last_diagnostics(time.time_ns())
        node.stop()
        actions = [(t, m) for t, m in h.actions]
        assert len(actions) > 10, f"{len(actions)} actions in {CHUNK_SECONDS} s"
        order = [(m.step, m.chunk_index) for _, m in actions]
        assert len(set(order)) == len(order), "an action went out twice"
        assert order == sorted(order), "an action went out of order"
        gaps = np.diff([t for t, _ in actions]) * 1e-9
        figures[f"replan_remaining={replan}"] = {
            "actions": len(actions),
            "chunks": int(kv["frames_planned"]),
            "skipped": int(kv["actions_skipped"]),
            "gap_ms_median": round(float(np.median(gaps)) * 1e3, 1),
            "gap_ms_p99": round(float(np.percentile(gaps, 99)) * 1e3, 1),
            "gap_ms_max": round(float(gaps.max()) * 1e3, 1),
            "plan_ms_median": round(float(np.median([m.latency_ms for _, m in h.cache])), 1),
        }
        if replan == 0:
            assert kv["actions_skipped"] == "0", "without early planning nothing is skipped"
    record(f"chunk_timing {Path(CHUNK_CHECKPOINT).name} at {CHUNK_RATE:g} Hz", figures)
