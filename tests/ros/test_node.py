"""gated_vla_node driven by real rclpy over DDS: actions, parameters, reset, faults."""

import io
import json
import shutil
import subprocess
import time

import numpy as np
from PIL import Image as PILImage
from rclpy.parameter import Parameter

from conftest import DEMO_INSTRUCTION, FRAMES_DIR, GVLA_BIN, INBOX, RELIABLE, ROOT, TINY, Harness, demo_frames


def gvla_predict(*args):
    """`gvla predict` on the tiny fixture and the fixture frames, as the node tests run."""
    frames = sorted(str(p) for p in FRAMES_DIR.glob("frame_*.png"))
    args = ["predict", "--checkpoint", str(TINY), "--instruction", DEMO_INSTRUCTION, *args, *frames]
    out = subprocess.run([str(GVLA_BIN), *args], check=True, capture_output=True, text=True)
    return [json.loads(line) for line in out.stdout.splitlines() if line.strip()]


def encode(rgb, fmt, **kwargs):
    buf = io.BytesIO()
    PILImage.fromarray(rgb).save(buf, format=fmt, **kwargs)
    return buf.getvalue()


def test_tokens_equal_gvla_predict_and_stamps_carry_over(start_node, harness):
    expected = gvla_predict("--mode", "gated", "--margin-threshold", "0.65")
    node = start_node()
    h = harness()
    h.wait_matched()
    h.instruct()
    frames = demo_frames()
    assert len(frames) == len(expected)
    for i, (rgb, want) in enumerate(zip(frames, expected)):
        msg = Harness.image(rgb, time.time_ns(), frame_id=f"cam{i}")
        _, action = h.send_and_wait(msg)
        stamp = Harness.stamp_of(msg)
        assert Harness.stamp_of(action) == stamp
        assert action.header.frame_id == f"cam{i}"
        assert list(action.token_ids) == want["token_ids"], f"frame {i}"
        assert np.allclose(action.action, want["action"], rtol=1e-6, atol=1e-9)
        assert action.step == want["step"] == i and action.chunk_index == 0
        _, chunk = h.wait_for(h.chunks, stamp)
        assert chunk.chunk_size == 1 and list(chunk.actions) == list(action.action)
        _, diag = h.wait_for(h.cache, stamp)
        assert diag.mode == "gated" and diag.cache_state == want["cache_state"]
        assert diag.step == i and abs(diag.margin - want["margin"]) < 1e-6
        assert diag.reused_patches == want["reused_patches"]
        # Every reused patch is in the histogram of its run of reuse.
        assert sum(diag.reused_age_histogram) == diag.reused_patches
        assert len(diag.reused_age_histogram) in (0, 8)
        assert diag.latency_ms > 0
    kv = h.last_diagnostics(after_ns=time.time_ns())
    assert kv["actions_published"] == str(len(frames))
    assert kv["mode"] == "gated" and kv["instruction"] == DEMO_INSTRUCTION
    assert node.alive()


def test_every_encoding_gives_the_same_tokens(start_node, harness):
    """rgb8, bgr8, rgba8, bgra8 with row padding and png all decode to the same pixels; mono8,
    YUYV (usb_cam), a Bayer mosaic and jpeg decode to something else but still act. Each is a
    cold step after ~/reset."""
    start_node()
    h = harness()
    h.wait_matched()
    h.instruct()
    rgb = demo_frames()[0]
    results = {}
    variants = [("rgb8", 0), ("bgr8", 3), ("rgba8", 0), ("bgra8", 5), ("mono8", 1), ("yuv422_yuy2", 2), ("bayer_rggb8", 0)]
    for enc, pad in variants:
        assert h.reset().success
        _, a = h.send_and_wait(Harness.image(rgb, time.time_ns(), encoding=enc, pad=pad))
        assert a.step == 0
        results[enc] = list(a.token_ids)
    for fmt, data in [("png", encode(rgb, "PNG")), ("jpeg", encode(rgb, "JPEG", quality=95))]:
        assert h.reset().success
        _, a = h.send_and_wait(Harness.compressed(data, fmt, time.time_ns()))
        results[fmt] = list(a.token_ids)
    for enc in ["bgr8", "rgba8", "bgra8", "png"]:
        assert results[enc] == results["rgb8"], enc
    episodes = {a.episode for _, a in h.actions}
    assert len(episodes) == len(h.actions), "each reset starts a new episode"


def test_parameters_set_refuse_and_switch_live(start_node, harness):
    start_node()
    h = harness()
    h.wait_matched()
    h.instruct()
    rgb = demo_frames()
    h.send_and_wait(Harness.image(rgb[0], time.time_ns()))

    (ok,) = h.set_params(margin_threshold=0.5)
    assert ok.successful, ok.reason
    _, a = h.send_and_wait(Harness.image(rgb[1], time.time_ns()))
    _, diag = h.wait_for(h.cache, Harness.stamp_of(a))
    assert abs(diag.margin_threshold - 0.5) < 1e-6

    (bad,) = h.set_params(margin_threshold=1.5)
    assert not bad.successful and "outside [0, 1]" in bad.reason, bad.reason
    (wrong,) = h.set_params(margin_threshold="high")
    assert not wrong.successful
    (mode,) = h.set_params(cache_mode="lru")
    assert not mode.successful and "unknown cache mode" in mode.reason, mode.reason
    (ro,) = h.set_params(checkpoint="/elsewhere")
    assert not ro.successful and "read when the node configures" in ro.reason, ro.reason
    (qos,) = h.set_params(image_qos_depth=5)
    assert not qos.successful and "read when the node configures" in qos.reason, qos.reason
    assert h.get_param("margin_threshold") == 0.5
    assert h.get_param("cache_mode") == "gated"

    # Descriptions and ranges, for `ros2 param describe`; configure-time ones are read-only.
    margin, ckpt = h.call(h.params.describe_parameters(["margin_threshold", "checkpoint"])).descriptors
    assert "θ_m" in margin.description and not margin.read_only
    assert (margin.floating_point_range[0].from_value, margin.floating_point_range[0].to_value) == (0.0, 1.0)
    assert "checkpoint" in ckpt.description and ckpt.read_only
    names = h.call(h.params.list_parameters()).result.names
    assert {"margin_threshold", "cache_mode", "stale_image_timeout", "use_sim_time"} <= set(names)
    atomic = h.call(h.params.set_parameters_atomically(
        [Parameter("margin_threshold", value=0.4), Parameter("similarity_threshold", value=2.0)]
    )).result
    assert not atomic.successful and "similarity_threshold" in atomic.reason
    assert h.get_param("margin_threshold") == 0.5, "all or nothing"

    (full,) = h.set_params(cache_mode="full")
    assert full.successful, full.reason
    _, a = h.send_and_wait(Harness.image(rgb[2], time.time_ns()))
    _, diag = h.wait_for(h.cache, Harness.stamp_of(a))
    assert diag.mode == "full" and diag.cache_state == "disabled"
    (back,) = h.set_params(cache_mode="vla_cache")
    assert back.successful
    for frame in rgb[3:5]:
        _, a = h.send_and_wait(Harness.image(frame, time.time_ns()))
    _, diag = h.wait_for(h.cache, Harness.stamp_of(a))
    assert diag.mode == "vla_cache" and diag.cache_state == "reused"

    # The gate's next steps are live knobs too: verify and the quantile θ_m.
    (bad,) = h.set_params(gate_mode="sometimes")
    assert not bad.successful and "previous or verify" in bad.reason, bad.reason
    (ok,) = h.set_params(cache_mode="gated")
    verify, strict = h.set_params(gate_mode="verify", margin_threshold=1.0)
    assert ok.successful and verify.successful and strict.successful, (verify.reason, strict.reason)
    for frame in rgb[4:6]:
        _, a = h.send_and_wait(Harness.image(frame, time.time_ns()))
    _, diag = h.wait_for(h.cache, Harness.stamp_of(a))
    assert diag.cache_state in ("invalidated", "cold") and diag.margin < 1.0
    quantile, rate = h.set_params(margin_threshold_mode="quantile", target_gate_rate=0.3)
    assert quantile.successful and rate.successful, (quantile.reason, rate.reason)
    (floor,) = h.set_params(margin_threshold_floor=0.99)
    assert not floor.successful and "above margin_threshold_ceiling" in floor.reason, floor.reason


def test_reset_and_new_instruction_start_new_episodes(start_node, harness):
    from rcl_interfaces.msg import Log

    start_node()
    h = harness()
    logs = []
    h.node.create_subscription(Log, "/rosout", logs.append, INBOX)
    h.wait_matched()
    h.instruct()
    rgb = demo_frames()
    steps = [h.send_and_wait(Harness.image(f, time.time_ns()))[1] for f in rgb[:3]]
    assert [a.step for a in steps] == [0, 1, 2]
    assert len({a.episode for a in steps}) == 1
    answer = h.reset()
    assert answer.success and "new episode" in answer.message
    _, after = h.send_and_wait(Harness.image(rgb[3], time.time_ns()))
    assert after.step == 0 and after.episode == steps[0].episode + 1
    h.instruct("put the bowl on the plate")
    _, other = h.send_and_wait(Harness.image(rgb[4], time.time_ns()))
    assert other.step == 0 and other.episode == after.episode + 1
    _, cache = h.wait_for(h.cache, Harness.stamp_of(other))
    assert cache.cache_state == "cold"
    assert h.spin_until(
        lambda: any(m.name == "gated_vla_node" and "put the bowl on the plate" in m.msg for m in logs), 5
    ), "the node logs to /rosout"


def test_non_finite_actions_are_counted_not_published(start_node, harness, tmp_path):
    """A checkpoint whose norm_stats overflow un-normalization: the step runs, no Action."""
    ckpt = tmp_path / "overflow"
    shutil.copytree(ROOT / "tests" / "fixtures" / "tiny-sharded", ckpt)
    config = json.loads((ckpt / "config.json").read_text())
    for stats in config["norm_stats"].values():
        n = len(stats["action"]["q01"])
        stats["action"]["q01"], stats["action"]["q99"] = [-1e308] * n, [1e308] * n
    (ckpt / "config.json").write_text(json.dumps(config))
    node = start_node("-p", f"checkpoint:={ckpt}")
    h = harness()
    h.wait_matched()
    h.instruct()
    msg = Harness.image(demo_frames()[0], time.time_ns())
    diag = None
    for _ in range(3):
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        h.image_pub.publish(msg)
        diag = h.wait_for(h.cache, Harness.stamp_of(msg), 3)
        if diag is not None:
            break
    assert diag is not None, "the step ran and reported"
    assert "not finite" in diag[1].last_error, diag[1].last_error
    assert h.wait_for(h.actions, Harness.stamp_of(msg), 0.5) is None
    kv = h.last_diagnostics(time.time_ns())
    assert kv["actions_nonfinite"] == "1" and kv["actions_published"] == "0", kv
    assert node.alive()


def test_faults_are_counted_reported_and_survived(start_node, harness):
    # Reliable images (a QoS choice), so that a 25 MB 4K frame arrives whole over UDP.
    node = start_node("-p", "stale_image_timeout:=2.0", "-p", "image_qos_reliability:=reliable")
    h = harness(image_qos=RELIABLE)
    h.wait_matched()
    rgb = demo_frames()[0]

    # Frames before any instruction are counted, not acted on. The instruction goes out only
    # once the frame has been counted: sent together, the worker may take both in one turn.
    for _ in range(10):
        h.image_pub.publish(Harness.image(rgb, time.time_ns()))
        h.spin_until(lambda: False, 0.3)
        if int(h.last_diagnostics(time.time_ns())["frames_without_instruction"]) >= 1:
            break
    assert int(h.last_diagnostics(time.time_ns())["frames_without_instruction"]) >= 1
    h.instruct("")
    h.instruct()
    kv = h.last_diagnostics(after_ns=time.time_ns() + 1_100_000_000)
    assert kv["instructions_rejected"] == "1" and "empty instruction" in kv["last_error"], kv

    short = Harness.image(rgb, time.time_ns())
    short.data = short.data[: len(short.data) // 2]
    unknown = Harness.image(rgb, time.time_ns())
    unknown.encoding = "nv12"
    depth = Harness.image(rgb, time.time_ns())
    depth.encoding = "16UC1"
    zero = Harness.image(rgb, time.time_ns())
    zero.width = zero.height = zero.step = 0
    zero.data = []
    mid = np.full((2160, 3840, 3), 90, np.uint8)
    big = Harness.compressed(encode(mid, "PNG"), "png", time.time_ns())
    corrupt_bytes = bytearray(encode(rgb, "JPEG"))
    corrupt_bytes[2:40] = bytes(38)
    corrupt = Harness.compressed(bytes(corrupt_bytes[: len(corrupt_bytes) // 2]), "jpeg", time.time_ns())
    cases = [
        (short, h.image_pub, "less than step"),
        (unknown, h.image_pub, "unsupported encoding"),
        (depth, h.image_pub, "publish 8-bit colour"),
        (zero, h.image_pub, "zero-sized"),
        (big, h.compressed_pub, "exceeds max_image_pixels"),
        (corrupt, h.compressed_pub, "corrupt jpeg"),
    ]
    rejected = 0
    for msg, pub, text in cases:
        rejected += 1
        for _ in range(3):  # best effort: resend if it was lost
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
            pub.publish(msg)
            h.spin_until(lambda: False, 0.3)
            if int(h.last_diagnostics(time.time_ns())["frames_rejected"]) >= rejected:
                break
        _, a = h.send_and_wait(Harness.image(rgb, time.time_ns()))
        _, diag = h.wait_for(h.cache, Harness.stamp_of(a))
        assert diag.rejected_frames == rejected, (text, diag.last_error)
        assert text in diag.last_error, diag.last_error
        assert node.alive()

    # A raw 4K frame (25 MB).
    raw4k = Harness.image(mid, time.time_ns())
    for _ in range(5):
        raw4k.header.stamp.sec, raw4k.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        h.image_pub.publish(raw4k)
        h.spin_until(lambda: False, 0.3)
        if int(h.last_diagnostics(time.time_ns())["frames_rejected"]) > rejected:
            break
    kv = h.last_diagnostics(time.time_ns())
    assert int(kv["frames_rejected"]) == rejected + 1, kv
    assert "3840x2160 exceeds max_image_pixels" in kv["last_error"]

    # A frame older than stale_image_timeout gives no action.
    old = time.time_ns() - 5_000_000_000
    h.image_pub.publish(Harness.image(rgb, old))
    h.spin_until(lambda: False, 0.5)
    assert h.wait_for(h.actions, old, timeout=0.5) is None
    kv = h.last_diagnostics(time.time_ns())
    assert kv["frames_stale"] == "1" and "stale_image_timeout" in kv["last_error"]

    # The image publisher goes away and comes back.
    h.node.destroy_publisher(h.image_pub)
    h.node.destroy_publisher(h.compressed_pub)
    kv = h.last_diagnostics(time.time_ns() + 1_500_000_000)
    assert kv["image_publishers_lost"] == "1" and "image publisher" in kv["last_error"], kv
    from sensor_msgs.msg import Image

    h.image_pub = h.node.create_publisher(Image, "/camera/image_raw", RELIABLE)
    assert h.spin_until(lambda: h.image_pub.get_subscription_count() > 0, 10)
    _, action = h.send_and_wait(Harness.image(rgb, time.time_ns()))
    assert node.alive()
    assert "image publisher(s) matched" in node.text()
    assert "frame rejected" in node.text(), "faults are logged"


def test_command_line_params_file_and_remaps(start_node, harness, tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text(
        "/**:\n  ros__parameters:\n    cache_mode: vla_cache\n    margin_threshold: 0.3\n"
        "/arm/vla:\n  ros__parameters:\n    similarity_threshold: 0.99\n"
    )
    start_node(
        "-p", "margin_threshold:=0.5", "--params-file", str(params),
        "-r", "__node:=vla", "-r", "__ns:=/arm", "-r", "/camera/image_raw:=/cam/color",
    )
    h = harness(node_fqn="/arm/vla", image_topic="/cam/color")
    h.wait_matched()
    assert h.get_param("margin_threshold") == 0.5, "-p wins over the params file"
    assert h.get_param("cache_mode") == "vla_cache"
    assert abs(h.get_param("similarity_threshold") - 0.99) < 1e-12
    h.instruct()
    _, a = h.send_and_wait(Harness.image(demo_frames()[0], time.time_ns()))
    _, diag = h.wait_for(h.cache, Harness.stamp_of(a))
    assert diag.mode == "vla_cache" and abs(diag.margin_threshold - 0.5) < 1e-6
    assert h.reset().success
    names = dict(h.node.get_node_names_and_namespaces())
    assert names.get("vla") == "/arm"


def test_bad_start_up_values_exit_with_a_reason(start_node):
    node = start_node("-p", "margin_threshold:=7.0", wait=False)
    assert node.proc.wait(60) != 0
    assert "margin_threshold 7 is outside [0, 1]" in node.text(), node.text()


def test_under_use_sim_time_frames_age_by_the_clock_topic(start_node, harness):
    """rclpy publishes rosgraph_msgs/Clock at 100 s and frames stamped in that time: the
    node judges their age by /clock, not by the wall clock (decades ahead), and goes back
    to the wall clock when use_sim_time is set false."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    start_node("-p", "use_sim_time:=true", "-p", "stale_image_timeout:=1.0",
               "-p", "image_qos_reliability:=reliable")
    h = harness(image_qos=RELIABLE)
    clock_pub = h.node.create_publisher(Clock, "/clock", 10)
    h.wait_matched()
    assert h.spin_until(lambda: clock_pub.get_subscription_count() > 0, 10), "/clock not matched"
    h.instruct()
    sim_now = 100_000_000_000
    for _ in range(5):  # The node reads /clock best effort, as rclcpp's ClockQoS does.
        clock_pub.publish(Clock(clock=Time(sec=100)))
        h.spin_until(lambda: False, 0.05)
    rgb = demo_frames()[0]

    fresh = sim_now - 500_000_000
    h.image_pub.publish(Harness.image(rgb, fresh))
    assert h.wait_for(h.actions, fresh) is not None, "a frame 0.5 s old in sim time is acted on"
    stale = sim_now - 5_000_000_000
    h.image_pub.publish(Harness.image(rgb, stale))
    h.spin_until(lambda: False, 0.5)
    assert h.wait_for(h.actions, stale, timeout=0.5) is None
    kv = h.last_diagnostics(time.time_ns())
    assert kv["frames_stale"] == "1" and "stale_image_timeout" in kv["last_error"], kv

    (ok,) = h.set_params(use_sim_time=False)
    assert ok.successful, ok.reason
    h.image_pub.publish(Harness.image(rgb, fresh + 1))
    h.spin_until(lambda: False, 0.5)
    assert h.wait_for(h.actions, fresh + 1, timeout=0.5) is None, "by the wall clock it is old"
    kv = h.last_diagnostics(time.time_ns())
    assert kv["frames_stale"] == "2", kv
