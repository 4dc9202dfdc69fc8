"""The simulator closed loop over DDS: `gvla sim eval --ros` publishes its camera and steps
on the node's actions; the episodes it plays are the ones the in-process engine plays."""

import json
import os
import subprocess

from conftest import GVLA_BIN, SIM_POLICY

STEPS = 12
EPISODE = ["--suites", "object", "--episodes", "1", "--max-steps", str(STEPS)]


def sim_eval(out, *args, env=None):
    proc = subprocess.run([str(GVLA_BIN), "sim", "eval", *EPISODE, "--out", str(out), *args],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "table.json").read_text())


def test_the_node_runs_the_sim_closed_loop_as_the_engine_does(start_node, domain, tmp_path):
    node = start_node("-p", f"checkpoint:={SIM_POLICY}", "-p", "cache_mode:=gated", "-p", "margin_threshold:=0.5",
                      "-p", "image_qos_reliability:=reliable", "-p", "stale_image_timeout:=0.0")
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    over_dds = sim_eval(tmp_path / "ros", "--ros", "--ros-timeout", "60", env=env)
    in_process = sim_eval(tmp_path / "engine", "--modes", "gated", "--thresholds", "0.5")

    (run,) = over_dds["runs"]
    assert run["spec"]["name"] == "node over DDS"
    assert 0 < run["ratio_to_full"] <= 1.0 and run["tflops"] > 0
    (ros_episode,) = over_dds["episodes"]
    (engine_episode,) = in_process["episodes"]
    assert ros_episode["steps"] == engine_episode["steps"] <= STEPS
    assert ros_episode["success"] == engine_episode["success"]
    # The same frames through the same policy: the same margins, step by step.
    for a, b in zip(ros_episode["margins"], engine_episode["margins"], strict=True):
        assert abs(a - b) < 1e-5, (ros_episode["margins"], engine_episode["margins"])
    assert node.alive()
    assert "new episode" in node.text()
