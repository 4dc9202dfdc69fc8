"""One process serving several robots: a node per robot namespace, their steps batched.

Four robots, each with its own camera at 5 Hz and its own instruction, through one process:
every frame a robot's node received ends in exactly one of its counters, no robot's action
carries another's frame, their steps shared batches, and the RSS stays flat. Then two
processes serving disjoint robot sets on one machine, and per-robot parameters."""

import os
import time

from conftest import DEMO_INSTRUCTION, Harness, demo_frames

FLEET_SECONDS = float(os.environ.get("GATED_VLA_FLEET_SECONDS", "60"))
ROBOTS = ["/arm_a", "/arm_b", "/arm_c", "/arm_d"]
INSTRUCTIONS = [DEMO_INSTRUCTION, "open the drawer", "push the blue block to the left", "stack the cups"]
FATES = [
    "frames_dropped", "frames_rejected", "frames_stale", "frames_without_instruction",
    "frames_incomplete", "steps_failed", "actions_nonfinite", "actions_refused", "frames_planned",
]


def robots_param(robots):
    return "robots:=[" + ", ".join(r.strip("/") for r in robots) + "]"


def wait_all_ready(node, count, timeout=120.0):
    deadline = time.monotonic() + timeout
    while node.text().count(" ready") < count:
        assert node.alive(), node.text()
        assert time.monotonic() < deadline, f"not every robot is ready:\n{node.text()}"
        time.sleep(0.1)


def spin_all(harnesses, seconds):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for h in harnesses:
            h.executor.spin_once(timeout_sec=0.002)


def test_four_robots_through_one_node_no_cross_talk_flat_rss(start_node, harness):
    node = start_node("-p", robots_param(ROBOTS), wait=False)
    wait_all_ready(node, len(ROBOTS))
    assert node.text().count("model loaded") == 1, "the weights are loaded once:\n" + node.text()
    hs = [harness(robot=r) for r in ROBOTS]
    for h in hs:
        h.wait_matched()
    for h, text in zip(hs, INSTRUCTIONS):
        h.instruct(text)
    frames = demo_frames()
    sent = [set() for _ in ROBOTS]
    rss = []
    start = time.monotonic()
    # 5 Hz each, the cameras in step: frames that arrive while a step runs share the next batch.
    next_frame = [start for _ in ROBOTS]
    next_sample = start
    while time.monotonic() - start < FLEET_SECONDS:
        now = time.monotonic()
        for r, h in enumerate(hs):
            if now >= next_frame[r]:
                # The robot's index in the stamp's last digit: whose frame it was.
                ns = time.time_ns() // 10 * 10 + r
                msg = Harness.image(frames[(len(sent[r]) + r) % len(frames)], ns)
                h.image_pub.publish(msg)
                sent[r].add(ns)
                next_frame[r] += 0.2
        if now >= next_sample:
            rss.append((now - start, node.rss_kib()))
            next_sample += 1.0
        for h in hs:
            h.executor.spin_once(timeout_sec=0.002)
    spin_all(hs, 3.0)
    assert node.alive(), node.text()
    after = time.time_ns()
    batched = 0
    for r, h in enumerate(hs):
        kv = h.last_diagnostics(after_ns=after)
        counts = {k: int(v) for k, v in kv.items() if k.startswith(("frames_", "steps_", "actions_"))}
        assert 0.9 * len(sent[r]) <= counts["frames_received"] <= len(sent[r]), (ROBOTS[r], counts)
        assert sum(counts[k] for k in FATES) == counts["frames_received"], (ROBOTS[r], counts)
        assert counts["actions_published"] > 0, (ROBOTS[r], counts)
        h.spin_until(lambda: len(h.actions) >= counts["actions_published"], 5)
        assert len(h.actions) == counts["actions_published"], (ROBOTS[r], counts)
        for _, a in h.actions:
            assert Harness.stamp_of(a) in sent[r], f"{ROBOTS[r]} got an action for another robot's frame"
        for _, d in h.cache:
            assert Harness.stamp_of(d) in sent[r]
            assert 1 <= d.batch_size <= len(ROBOTS) and d.queue_ms >= 0.0
        batched += sum(d.batch_size > 1 for _, d in h.cache)
    assert batched > 0, "the robots' steps never shared a batch"
    print("rss MiB:", [round(kib / 1024, 1) for _, kib in rss])
    warm = [kib for t, kib in rss if t >= FLEET_SECONDS * 0.25]
    assert warm[-1] - warm[0] < 16 * 1024, rss  # KiB: flat within 16 MiB after warm-up


def test_per_robot_parameters_and_two_processes_with_disjoint_robots(start_node, harness, tmp_path):
    params = tmp_path / "fleet.yaml"
    params.write_text(
        "/**:\n  ros__parameters:\n    cache_mode: gated\n"
        "/arm_b/gated_vla_node:\n  ros__parameters:\n    margin_threshold: 0.9\n"
    )
    first = start_node("-p", robots_param(["/arm_a", "/arm_b"]), "--params-file", str(params), wait=False)
    second = start_node("-p", robots_param(["/arm_c"]), wait=False)
    wait_all_ready(first, 2)
    wait_all_ready(second, 1)
    a, b, c = (harness(robot=r) for r in ["/arm_a", "/arm_b", "/arm_c"])
    for h in (a, b, c):
        h.wait_matched()
    assert a.get_param("cache_mode") == b.get_param("cache_mode") == "gated"
    assert b.get_param("margin_threshold") == 0.9, "a robot's own section of the params file"
    assert a.get_param("margin_threshold") != 0.9
    # Set live on one robot: the other keeps its own.
    assert a.set_params(margin_threshold=0.2)[0].successful
    assert b.get_param("margin_threshold") == 0.9
    assert not a.set_params(robots=["x"])[0].successful, "robots is read when the process starts"
    frames = demo_frames()
    for i, h in enumerate((a, b, c)):
        h.instruct()
        _, action = h.send_and_wait(Harness.image(frames[i], time.time_ns()))
        _, diag = h.wait_for(h.cache, Harness.stamp_of(action))
        expected = {0: 0.2, 1: 0.9}.get(i)
        if expected is not None:
            assert abs(diag.margin_threshold - expected) < 1e-6
    names = {(n, ns) for n, ns in a.node.get_node_names_and_namespaces()}
    assert {("gated_vla_node", "/arm_a"), ("gated_vla_node", "/arm_b"), ("gated_vla_node", "/arm_c")} <= names
    assert first.alive() and second.alive()


def test_a_robot_keeps_its_instruction_through_its_lifecycle(start_node, harness):
    """Each robot is told its task once; one is deactivated and activated again (and the
    other never is): both go on acting on the instruction each was given."""
    from test_lifecycle import Lifecycle, acts
    from lifecycle_msgs.msg import Transition

    node = start_node("-p", robots_param(["/arm_a", "/arm_b"]), wait=False)
    wait_all_ready(node, 2)
    a, b = harness(robot="/arm_a"), harness(robot="/arm_b")
    lifecycle = Lifecycle(a, fqn="/arm_a/gated_vla_node")
    b.wait_matched()
    a.instruct(INSTRUCTIONS[0])
    b.instruct(INSTRUCTIONS[1])
    first = acts(a)
    assert first is not None and acts(b) is not None
    assert lifecycle.set(Transition.TRANSITION_DEACTIVATE)
    assert acts(a, 1.0) is None, "deactivated: no command"
    assert acts(b) is not None, "the other robot goes on"
    assert lifecycle.set(Transition.TRANSITION_ACTIVATE)
    again = acts(a)
    assert again is not None, "reactivated: the instruction sent once still acts"
    assert again[1].episode == first[1].episode + 1 and again[1].step == 0
    kv = a.last_diagnostics(time.time_ns())
    assert kv["instruction"] == INSTRUCTIONS[0], kv
    assert b.last_diagnostics(time.time_ns())["instruction"] == INSTRUCTIONS[1]
    assert node.alive()
