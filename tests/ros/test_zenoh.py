"""Robots on other networks: the node and its clients in network namespaces joined by veth
pairs with multicast off, so DDS discovery cannot cross; a gvla-zenoh-bridge on each host
(launch_scripts/zenoh_bridge.sh's binary and params/zenoh/*.json5) carries the graph.

Without the bridges the client finds nothing; with them rclpy drives the node end to end
(Actions with the reference tokens, CacheDiagnostics, /diagnostics, a parameter, a lifecycle
transition, a RunPolicy goal), two robot hosts share one node under their namespaces, and a
bridge killed on either side, or the node restarted behind the bridges, costs a few seconds."""

import json
import time

import numpy as np
import pytest

from test_node import gvla_predict
from zenoh_support import net  # noqa: F401 (the fixture)

RECOVERY_S = 5.0


def assert_reference_actions(got):
    """The node's answers through the bridges are the in-process engine's, frame for frame."""
    expected = gvla_predict("--mode", "gated", "--margin-threshold", "0.65")
    assert len(got) == len(expected)
    for i, (g, want) in enumerate(zip(got, expected)):
        assert g["token_ids"] == want["token_ids"], f"frame {i}"
        assert np.allclose(g["action"], want["action"], rtol=1e-6, atol=1e-9)
        assert g["frame_id"] == f"cam{i}" and g["step"] == i
        assert g["mode"] == "gated" and g["cache_state"] == want["cache_state"]
        assert abs(g["margin"] - want["margin"]) < 1e-6


def test_without_bridges_nothing_crosses_and_with_them_the_robot_drives_the_node(net):
    hosts = net.hosts()
    node = net.node(hosts)
    node.wait_ready()
    client = net.client(hosts)
    assert not client("discover", timeout=8.0)["found"], "DDS crossed a link without multicast"

    net.node_bridge(hosts)
    robot = net.robot_bridge(hosts, 1)
    assert client("discover", timeout=30.0)["found"], "the node was not found through the bridges:\n" + robot.text()
    client("instruct")
    assert_reference_actions(client("frames")["actions"])
    kv = client("diagnostics")["values"]
    assert int(kv["actions_published"]) >= 6 and kv["mode"] == "gated"

    assert client("set_param", name="margin_threshold", value=0.7)["successful"]
    assert client("get_param", name="margin_threshold")["value"] == pytest.approx(0.7)
    assert client("lifecycle", transition=4) == {"success": True, "state": "inactive"}  # deactivate
    assert client("lifecycle", transition=3) == {"success": True, "state": "active"}  # activate
    run = client("run_policy", max_steps=3)
    assert run["accepted"] and run["outcome"] == 1 and run["steps"] == 3, run  # MAX_STEPS
    assert node.alive()


def test_two_robot_hosts_share_one_node_under_their_namespaces(net):
    hosts = net.hosts(robots=2)
    node = net.node(hosts, "-p", "robots:=[robot1, robot2]")
    net.node_bridge(hosts)
    clients = []
    for i in (1, 2):
        # The robot's own nodes keep plain names: its bridge adds the namespace.
        net.robot_bridge(hosts, i, "--namespace", f"/robot{i}")
        clients.append(net.client(hosts, i, namespace=f"/robot{i}"))
    deadline = time.monotonic() + 120
    while node.text().count(" ready") < 2:
        assert node.alive() and time.monotonic() < deadline, node.text()
        time.sleep(0.1)
    for c in clients:
        assert c("discover", timeout=30.0)["found"]
        c("instruct")
    for c in clients:
        assert_reference_actions(c("frames")["actions"])
    assert node.alive()


def test_a_bridge_or_the_node_restarted_costs_seconds(net):
    hosts = net.hosts()
    node = net.node(hosts)
    node_bridge = net.node_bridge(hosts)
    robot_bridge = net.robot_bridge(hosts, 1)
    node.wait_ready()
    client = net.client(hosts)
    assert client("discover", timeout=30.0)["found"]
    client("instruct")
    assert client("until_action", timeout=10.0)["seconds"] is not None
    figures = {}
    for name, bridge in (("robot bridge", robot_bridge), ("node bridge", node_bridge)):
        bridge.kill()
        time.sleep(2.0)
        bridge.start()
        # The robot bridge is up once it reaches the node's; the node's listens at once.
        bridge.wait_up()
        seconds = client("until_action", timeout=30.0)["seconds"]
        figures[f"{name} killed and restarted"] = seconds
        assert seconds is not None and seconds <= RECOVERY_S, (name, seconds, bridge.text())
        assert node.alive()
    kv = client("diagnostics")["values"]
    print("after the bridge restarts:", {k: kv[k] for k in ("watchdog_stops", "image_publishers_lost", "frames_received", "actions_published")})
    assert int(kv["watchdog_stops"]) >= 2, "each outage is counted as the watchdog's stop"
    node.stop()
    node = net.node(hosts)
    node.wait_ready()
    # The instruction is transient-local: the bridge's cache gives it to the new node.
    seconds = client("until_action", timeout=30.0)["seconds"]
    figures["node restarted behind the bridges"] = seconds
    assert seconds is not None and seconds <= RECOVERY_S, (seconds, node.text())
    print("recovery (s):", json.dumps(figures))


def test_a_bridge_without_its_peer_says_so_once_and_retries(net):
    hosts = net.hosts()
    robot = net.robot_bridge(hosts, 1)
    time.sleep(6.0)
    assert robot.proc.poll() is None, "the bridge gave up:\n" + robot.text()
    lines = [l for l in robot.text().splitlines() if "10.77.1.1" in l]
    assert lines, "no line says the peer is not reachable:\n" + robot.text()
    assert len(lines) == len(set(l.split(" ", 1)[-1] for l in lines)) or len(lines) <= 2, lines
    node = net.node(hosts)
    net.node_bridge(hosts)
    node.wait_ready()
    client = net.client(hosts)
    assert client("discover", timeout=30.0)["found"], "no retry reached the peer:\n" + robot.text()
