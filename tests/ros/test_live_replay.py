"""Live replay: a bag written by rosbags (launch_scripts/make_bag.py), played into
gated_vla_node over DDS by launch_scripts/live_replay.py at a pace slow enough that no frame
is dropped, gives the same tokens as `gvla replay` offline, frame by frame."""

import json
import os
import subprocess
import sys
from pathlib import Path

from rosbags.highlevel import AnyReader

from conftest import GVLA_BIN, ROOT, TINY

GATED = ["-p", "cache_mode:=gated", "-p", "margin_threshold:=0.65", "-p", "stale_image_timeout:=0.0"]


def stamp_ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_live_replay_gives_the_offline_tokens(start_node, domain, tmp_path):
    bag = tmp_path / "bag"
    subprocess.run(
        [sys.executable, ROOT / "launch_scripts/make_bag.py", bag, "--episodes", "2", "--frames", "5",
         "--topics", "raw", "--rate", "4"],
        check=True,
    )
    node = start_node(*GATED)
    recorded = tmp_path / "recorded"
    live = subprocess.run(
        [sys.executable, ROOT / "launch_scripts/live_replay.py", bag, recorded, "--rate", "1.0"],
        env=dict(os.environ, ROS_DOMAIN_ID=str(domain)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert live.returncode == 0, f"{live.stdout}\n{live.stderr}\n{node.text()}"
    assert "recorded 10 actions for 10 frames" in live.stdout, live.stdout

    offline = tmp_path / "offline"
    subprocess.run(
        [GVLA_BIN, "replay", "--bag", bag, "--checkpoint", TINY, "--modes", "gated", "--thresholds", "0.65",
         "--out", offline],
        check=True,
        capture_output=True,
    )
    expected = {}
    for line in (offline / "steps.jsonl").read_text().splitlines():
        step = json.loads(line)
        if step["run"] == "gated_0_65":
            expected[step["stamp_ns"]] = (step["token_ids"], step["episode"], step["step"], step["cache_state"])
    assert len(expected) == 10

    got, diagnostics = {}, {}
    with AnyReader([Path(recorded)]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/vla/action":
                got[stamp_ns(msg.header)] = ([int(t) for t in msg.token_ids], int(msg.episode), int(msg.step))
            else:
                diagnostics[stamp_ns(msg.header)] = msg.cache_state
    assert got.keys() == expected.keys()
    for stamp, (tokens, episode, step, cache_state) in expected.items():
        assert got[stamp][0] == tokens, f"frame stamped {stamp}"
        assert got[stamp][2] == step, f"frame stamped {stamp}"
        assert diagnostics[stamp] == cache_state, f"frame stamped {stamp}"
    # Two instructions in the bag: the node's episode counter moved once between them.
    assert len({ep for _, ep, _ in got.values()}) == 2
