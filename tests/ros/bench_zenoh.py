"""What the Zenoh bridge costs (a benchmark, not in the suite: its figures vary by machine).

    tests/ros/netns.sh bash -c '. launch_scripts/env.sh && python -m pytest tests/ros/bench_zenoh.py -s -p no:cacheprovider'

Per 640x480 rgb8 frame, its time to its Action (p50 / p99 over 200 frames at 10 Hz) through
the two bridges and, on the same namespaces with multicast on the link and no bridge, straight;
then both bridges' CPU while a camera streams at 30 Hz. Figures to build/zenoh_bench.json."""

import json
import os
from pathlib import Path

import numpy as np

from zenoh_support import ROOT, net  # noqa: F401 (the fixture)

OUT = Path(os.environ.get("GATED_VLA_ZENOH_FIGURES", ROOT / "build" / "zenoh_bench.json"))
TICK = os.sysconf("SC_CLK_TCK")


def percentiles(ms):
    return {"p50": round(float(np.percentile(ms, 50)), 2), "p99": round(float(np.percentile(ms, 99)), 2), "n": len(ms)}


def cpu_seconds(pid):
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def test_what_the_bridge_costs(net):
    figures = {}
    for via in ("direct", "bridge"):
        hosts = net.hosts()
        if via == "direct":
            hosts.multicast_across()
        node = net.node(hosts)
        bridges = [net.node_bridge(hosts), net.robot_bridge(hosts, 1)] if via == "bridge" else []
        node.wait_ready()
        client = net.client(hosts)
        assert client("discover", timeout=30.0)["found"]
        client("instruct")
        listener = net.listener(hosts)
        listener.send("listen", seconds=23.0)
        got = client("latency", n=200, width=640, height=480, hz=10.0)
        arrivals = dict(listener.receive("listen")["arrivals"])
        round_trip = {int(s): ms for s, ms in got["round_trip_ms"].items()}
        step = {int(s): ms for s, ms in got["step_ms"].items()}
        # Both clocks are this machine's: a frame's way is its arrival on the node's host less
        # its stamp; an Action's, the round trip less the frame's way and the node's step.
        both = [s for s in round_trip if s in arrivals and s in step]
        frame_ms = [(arrivals[s] - s) * 1e-6 for s in both]
        action_ms = [round_trip[s] - (arrivals[s] - s) * 1e-6 - step[s] for s in both]
        figures[via] = {
            "round_trip_ms": percentiles(list(round_trip.values())),
            "frame_ms": percentiles(frame_ms),
            "action_ms": percentiles(action_ms),
            "step_ms": percentiles(list(step.values())),
            "sent": got["sent"],
        }
        if bridges:
            before = [cpu_seconds(b.proc.pid) for b in bridges]
            got = client("latency", n=300, width=640, height=480, hz=30.0)
            used = [cpu_seconds(b.proc.pid) - t for b, t in zip(bridges, before)]
            figures["bridge_cpu_at_30hz"] = {
                "node_side_cores": round(used[0] / 10.0, 3),
                "robot_side_cores": round(used[1] / 10.0, 3),
                "actions": len(got["round_trip_ms"]),
            }
        client.close()
        node.stop()
    figures["added_ms"] = {
        way: {k: round(figures["bridge"][way][k] - figures["direct"][way][k], 2) for k in ("p50", "p99")}
        for way in ("round_trip_ms", "frame_ms", "action_ms")
    }
    print("bridge cost:", json.dumps(figures))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(figures, indent=1))
    assert figures["bridge"]["round_trip_ms"]["n"] >= 190 and figures["direct"]["round_trip_ms"]["n"] >= 190, figures
