"""~/cache_overlay: made only while someone views it, each overlay the frame the model saw
(scaled, with its strip) stamped as the frame it shows, and the control beat the same with a
viewer as without one (control_rate 10 Hz from a 30 Hz camera, the commands' stamps on the tick grid).

The two beats' figures go to build/ros-figures.json ("overlay beat ...")."""

import time

import numpy as np
from sensor_msgs.msg import Image

from conftest import INBOX
from test_beat import SECONDS, Beat, check, figures_of, on_grid
from test_load import record

RATE = 10.0
CAMERA = 30.0  # at least two frames a tick: every tick has a new one to plan from
TOPIC = "/gated_vla_node/cache_overlay"
# The embedded policy's towers take 224 x 224; overlay_scale 2; the strip: 4 lines of 16 + 6.
SIDE, SCALE, STRIP = 224, 2, 70


def overlays_published(h):
    return int(h.last_diagnostics(time.time_ns())["overlays_published"])


def test_an_overlay_only_for_a_viewer_and_the_beat_unchanged(start_node, harness):
    start_node("-p", "twist_output:=true", "-p", "watchdog_timeout:=0.0", "-p", "stale_image_timeout:=0.0",
               "-p", "control_rate:=5.0")
    h = harness()
    beat = Beat(h)
    beat.matched()
    h.instruct()

    alone = beat.measure(RATE, CAMERA)
    assert overlays_published(h) == 0, "an overlay was made with no one subscribed"

    overlays = []
    viewer = h.node.create_subscription(Image, TOPIC, h._on(overlays), INBOX)
    # The node looks for viewers once a second; overlays come with the steps.
    beat.stream(CAMERA, 3.0)
    assert overlays_published(h) > 0, "no overlay for a viewer"
    watched = beat.measure(RATE, CAMERA)
    assert h.spin_until(lambda: len(overlays) > 0, 5.0), "the overlays never arrived"

    for label, run in (("overlay beat: no viewer", alone), ("overlay beat: a viewer", watched)):
        record(label, figures_of(*run[:1], RATE, *run[1:]))
        check(label, run[0], RATE, run[1], run[2])
    off = [np.percentile(on_grid(run[0], 1 / RATE), 99) for run in (alone, watched)]
    # The overlay is drawn after the commands are out, on a thread of its own: the ticks
    # keep their grid (a millisecond of noise either way on a shared machine).
    assert off[1] <= off[0] + 0.005, f"off the ticks p99: {off[0] * 1e3:.1f} ms alone, {off[1] * 1e3:.1f} with a viewer"
    assert abs(len(watched[0]) - len(alone[0])) <= 2, (len(alone[0]), len(watched[0]))

    _, msg = overlays[-1]
    assert (msg.encoding, msg.width, msg.height) == ("rgb8", SIDE * SCALE, SIDE * SCALE + STRIP)
    assert msg.step == msg.width * 3 and len(msg.data) == msg.step * msg.height
    assert msg.header.frame_id == "camera", "stamped as the camera frame it shows"
    pixels = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)
    # Scaled up by 2: the frame's pixels come in 2 x 2 blocks wherever nothing is drawn on
    # them, so most blocks are uniform.
    blocks = pixels[: SIDE * SCALE].reshape(SIDE, SCALE, SIDE, SCALE, 3)
    uniform = (blocks == blocks[:, :1, :, :1]).all(axis=(1, 3, 4)).mean()
    assert uniform > 0.5, f"only {uniform:.0%} of the 2 x 2 blocks are one pixel scaled"

    # The viewer leaves: within the watch's second the node stops making them.
    h.node.destroy_subscription(viewer)
    h.spin_until(lambda: False, 2.5)
    before = overlays_published(h)
    beat.stream(CAMERA, 2.0)
    assert overlays_published(h) == before, "overlays still made with no viewer"
