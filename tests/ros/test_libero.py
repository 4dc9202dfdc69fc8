"""LIBERO over ROS 2 through the node (launch_scripts/libero_eval.sh and libero_bridge.py):
one libero_spatial task, one start state, a few dozen steps in lockstep by stamp, watched
from a separate rclpy participant; a node that stops answering mid-episode; bad input.

Needs the LIBERO venv (.venv-libero, made by tests/ros/run.sh through
launch_scripts/libero/bridge_venv.sh): a missing one fails these tests, it does not skip
them. ~1 min on a 2-core machine (the env's first build ~7 s, ~4 steps/s rendering)."""

import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rosbags.highlevel import AnyReader

from conftest import GVLA_BIN, INBOX, NODE_BIN, ROOT
from gated_vla_msgs.msg import Action, ActionChunk, CacheDiagnostics
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState

LIBERO_VENV = Path(os.environ.get("LIBERO_VENV", ROOT / ".venv-libero"))
MSGS = Path(os.environ.get("GATED_VLA_LIBERO_MSGS_DIR", ROOT / "build" / "gated_vla_msgs-libero"))
EVAL = ROOT / "launch_scripts" / "libero_eval.sh"
LIBERO_POLICY = ROOT / "tests" / "fixtures" / "libero-policy"
LIBERO_OFT_POLICY = ROOT / "tests" / "fixtures" / "libero-policy-oft"
BRIDGE = ROOT / "launch_scripts" / "libero_bridge.py"
STEPS = 30
SECOND = 1_000_000_000
TASK = ["--suite", "libero_spatial", "--tasks", "0"]


def require_libero():
    python = LIBERO_VENV / "bin" / "python"
    assert python.exists(), f"no LIBERO venv at {LIBERO_VENV}: tests/ros/run.sh makes it (launch_scripts/libero/bridge_venv.sh)"
    probe = subprocess.run([str(python), "-c", "import libero.libero, robosuite, mujoco, rclpy"], capture_output=True, text=True)
    assert probe.returncode == 0, f"LIBERO is not usable in {LIBERO_VENV}:\n{probe.stderr[-2000:]}"


def libero_env(domain, **extra):
    """The environment libero_eval.sh gives the bridge: the LIBERO venv and its own
    gated_vla_msgs, none of this test's .venv-ros paths (nor the ROS wheels' re-exec guard:
    the child's interpreter must put its own venv's libraries on LD_LIBRARY_PATH)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH", "VIRTUAL_ENV",
                                                     "_ROS_WHEELS_BOOTSTRAP_COMPLETE")}
    site = next((MSGS / "install" / "lib").glob("python3*/site-packages"))
    env.update(ROS_DOMAIN_ID=str(domain), GATED_VLA_NODE_BIN=str(NODE_BIN), LIBERO_VENV=str(LIBERO_VENV),
               GATED_VLA_LIBERO_MSGS_DIR=str(MSGS), PYTHONPATH=str(site), LD_LIBRARY_PATH=str(MSGS / "install" / "lib"),
               AMENT_PREFIX_PATH=f"{MSGS / 'install'}:{LIBERO_VENV}", PATH=f"{LIBERO_VENV / 'bin'}:{env['PATH']}",
               MUJOCO_GL="egl")
    env.update(extra)
    return env


class Observer:
    """A third participant that records what goes between the bridge and the node."""

    def __init__(self, domain):
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("libero_observer", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.frames, self.actions, self.cache, self.clock = [], [], [], []
        self.chunks, self.proprio = [], []
        for kind, topic, inbox in [(Image, "/camera/image_raw", self.frames), (Action, "/vla/action", self.actions),
                                   (CacheDiagnostics, "/vla/cache_diagnostics", self.cache), (Clock, "/clock", self.clock),
                                   (ActionChunk, "/vla/action_chunk", self.chunks), (JointState, "/vla/proprio", self.proprio)]:
            self.node.create_subscription(kind, topic, lambda m, box=inbox: box.append(m), INBOX)

    def spin_while(self, proc, timeout, hook=None):
        deadline = time.monotonic() + timeout
        while proc.poll() is None:
            assert time.monotonic() < deadline, "the LIBERO run did not finish in time"
            self.executor.spin_once(timeout_sec=0.01)
            if hook:
                hook()
        for _ in range(200):  # what is still in flight
            self.executor.spin_once(timeout_sec=0.005)

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def stamp(msg):
    return msg.header.stamp.sec * SECOND + msg.header.stamp.nanosec


def run_eval(domain, out, observer, *args, timeout=240, checkpoint=LIBERO_POLICY):
    """libero_eval.sh on the first start state; the OpenVLA policy unless told (the default
    checkpoint is the OFT one, whose chunks have their own test)."""
    proc = subprocess.Popen([str(EVAL), *TASK, "--init-states", "0", "--modes", "gated", "--max-steps", str(STEPS),
                             "--checkpoint", str(checkpoint), "--out", str(out), "--no-progress", *args],
                            env=libero_env(domain), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    observer.spin_while(proc, timeout)
    stdout, stderr = proc.communicate()
    log = out / "node.log"
    assert proc.returncode == 0, f"libero_eval.sh exit {proc.returncode}:\n{stderr[-3000:]}\n{log.read_text()[-3000:] if log.exists() else ''}"
    return stderr


def check_bag(bag, out, observer):
    """The bridge's bag holds what the node was sent (the episode's instruction, then each
    frame as published), and `gvla replay` of it gives the node's tokens frame by frame."""
    counts, frames = {}, []
    with AnyReader([bag]) as reader:
        for conn, t, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/camera/image_raw":
                frames.append((t, stamp(reader.deserialize(raw, conn.msgtype))))
    assert counts == {"/vla/instruction": 1, "/camera/image_raw": len(observer.frames)}, counts
    assert all(t == s for t, s in frames), "logged at the frames' stamps"
    threshold = observer.cache[0].margin_threshold
    # The OpenVLA policy the episode ran, its frames prepared as its node_params.yaml says.
    replay = subprocess.run([str(GVLA_BIN), "replay", "--bag", str(bag), "--out", str(out), "--modes", "gated",
                             "--checkpoint", str(LIBERO_POLICY), "--image-pipeline", "hf_processor", "--center-crop",
                             "--thresholds", f"{threshold:g}", "--episode-per-instruction"],
                            capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0, replay.stderr[-3000:]
    offline = {}
    for line in (out / "steps.jsonl").read_text().splitlines():
        step = json.loads(line)
        if step["run"].startswith("gated"):
            offline[step["stamp_ns"]] = step["token_ids"]
    online = {stamp(a): [int(t) for t in a.token_ids] for a in observer.actions}
    assert offline == online, "replay of the bridge's bag differs from the node's actions"


def test_one_libero_episode_in_lockstep_through_the_node(domain, tmp_path):
    require_libero()
    out = tmp_path / "eval"
    observer = Observer(domain)
    try:
        started = time.monotonic()
        bag = tmp_path / "libero_bag"
        run_eval(domain, out, observer, "--bag", str(bag))
        took = time.monotonic() - started
        (line,) = (out / "episodes.jsonl").read_text().splitlines()
        rec = json.loads(line)

        # The camera: 256x256 rgb8 frames stamped with the env's time (episode 1's offset
        # 100 s, after OpenVLA's 10 wait steps of 50 ms), one control step apart.
        frames = observer.frames
        assert len(frames) == rec["queries"] == (STEPS if not rec["success"] else rec["steps"]), (len(frames), rec)
        assert all((f.height, f.width, f.encoding, f.step, f.header.frame_id) == (256, 256, "rgb8", 768, "agentview") for f in frames)
        stamps = [stamp(f) for f in frames]
        assert stamps[0] == 100 * SECOND + 10 * SECOND // 20, stamps[:3]
        # Lockstep: the env stepped exactly once (50 ms of its time) per Action.
        assert np.all(np.diff(stamps) == SECOND // 20), np.diff(stamps)
        # One Action answering each frame, by stamp, and the bridge applied what was sent.
        by_stamp = {}
        for a in observer.actions:
            by_stamp.setdefault(stamp(a), []).append(a)
        assert sorted(by_stamp) == stamps and all(len(v) == 1 for v in by_stamp.values())
        trace = json.loads((out / rec["trace"]).read_text())
        assert [t["stamp_ns"] for t in trace] == stamps
        for t in trace:
            sent = by_stamp[t["stamp_ns"]][0]
            assert t["action"] == list(sent.action) and t["step"] == sent.step and t["mode"] == "gated"
            # OpenVLA's gripper: [0, 1] -> [-1, 1] -> sign -> inverted (env: -1 open, +1 close).
            assert t["env_gripper"] == -np.sign(2 * sent.action[6] - 1)
            assert t["roundtrip_ms"] > 0
        assert [a.step for a in sorted(observer.actions, key=stamp)] == list(range(len(stamps)))
        # /clock: the env's time, the frames' stamps among its ticks.
        clock = {m.clock.sec * SECOND + m.clock.nanosec for m in observer.clock}
        assert set(stamps) <= clock and min(clock) == 100 * SECOND + SECOND // 20

        # The episode's record and the table.
        assert rec["mode"] == "gated" and rec["modes_seen"] == ["gated"] and rec["control"] == "lockstep"
        assert (rec["suite"], rec["task"], rec["init"], rec["init_source"]) == ("libero_spatial", 0, 0, "suite")
        assert rec["instruction"] == "pick up the black bowl between the plate and the ramekin and place it on the plate"
        assert rec["reason"] in ("success", "max_steps") and rec["fault"] is False
        assert rec["diagnostics"] == rec["queries"] and 0 < rec["tflops"] <= rec["tflops_full"] + 1e-12
        assert abs(rec["tflops"] - sum(c.tflops for c in observer.cache)) < 1e-9
        assert {"render", "physics", "node", "dds_and_decode", "reset"} <= set(rec["time_s"])
        table = json.loads((out / "table.json").read_text())
        (run,) = table["runs"]
        for key in ("mode", "episodes", "successes", "tflops_per_step", "ratio_to_full", "gate_rate", "ci95", "per_task"):
            assert key in run, key
        assert (run["mode"], run["episodes"], run["successes"]) == ("gated", 1, int(rec["success"]))
        assert 0 < run["ratio_to_full"] <= 1 and 0 <= run["gate_rate"] <= 1
        assert 0 <= run["ci95"][0] <= run["success_rate"] <= run["ci95"][1] <= 1
        assert abs(run["tflops_per_step"] - rec["tflops"] / rec["queries"]) < 1e-12
        assert run["per_task"][0]["task"] == 0 and run["per_task"][0]["episodes"] == 1
        assert table["suite"] == "libero_spatial" and table["max_steps"] == STEPS and table["episodes_done"] == 1
        # The pictures (gvla libero-plots): success against compute, the gated episode's trace.
        assert all((out / png).stat().st_size > 10_000 for png in ("accuracy_compute.png", "gating_trace.png"))
        check_bag(bag, tmp_path / "replay", observer)
        print(f"LIBERO episode: {took:.1f} s for {STEPS} steps through the node "
              f"(record: {rec['wall_s']} s, {json.dumps(rec['time_s'])})")

        # Resumable: the same command again finds the episode done and sends nothing.
        before = len(observer.frames)
        run_eval(domain, out, observer)
        assert len((out / "episodes.jsonl").read_text().splitlines()) == 1
        assert len(observer.frames) == before
    finally:
        observer.close()


def test_the_oft_policy_sends_proprio_and_runs_each_chunk_open_loop(domain, tmp_path):
    """The shipped OFT policy (libero_eval.sh's default): OFT's 8-D proprio beside each frame,
    one chunk of 4 answering it, its rows applied open loop before the next frame."""
    require_libero()
    out = tmp_path / "oft"
    observer = Observer(domain)
    try:
        run_eval(domain, out, observer, checkpoint=LIBERO_OFT_POLICY)
        (rec,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
        assert rec["fault"] is False and rec["reason"] in ("success", "max_steps")
        queries = -(-rec["steps"] // 4)
        assert rec["queries"] == queries == len(observer.frames) == len(observer.chunks), (rec, len(observer.frames))
        stamps = [stamp(f) for f in observer.frames]
        # Four env steps (50 ms each) between frames: the chunk's rows, open loop.
        assert np.all(np.diff(stamps) == 4 * SECOND // 20), np.diff(stamps)
        assert sorted(stamp(c) for c in observer.chunks) == stamps
        assert sorted(stamp(p) for p in observer.proprio) == stamps
        assert all(len(p.position) == 8 for p in observer.proprio)
        trace = json.loads((out / rec["trace"]).read_text())
        assert [t["rows"] for t in trace] == [4] * queries
    finally:
        observer.close()


def test_a_node_that_stops_answering_fails_that_episode_and_the_run_goes_on(start_node, domain, tmp_path):
    """Four episodes planned: in the first the node stops answering (enable_output set false
    mid-episode; back on once that episode is recorded), the second runs whole, in the third
    the node dies: that episode is recorded failed too, and the fourth's reset finds no
    node: the run ends there, exit 3, the three records kept for a rerun to resume."""
    require_libero()
    node = start_node("-p", "use_sim_time:=true", "-p", "image_qos_reliability:=reliable", "-p", "watchdog_timeout:=0.0")
    observer = Observer(domain)
    params = AsyncParameterClient(observer.node, "/gated_vla_node")
    out = tmp_path / "fault"
    lines = lambda: (out / "episodes.jsonl").read_text().splitlines() if (out / "episodes.jsonl").exists() else []
    state = {"n": 0}

    def hook():
        n = state["n"]
        if n == 0 and len(observer.actions) >= 5:
            params.set_parameters([Parameter("enable_output", value=False)])
            state["n"] = 1
        elif n == 1 and len(lines()) >= 1:
            params.set_parameters([Parameter("enable_output", value=True)])
            state["n"], state["seen"] = 2, len(observer.actions)
        elif n == 2 and len(lines()) >= 2 and len(observer.actions) >= state["seen"] + 20:
            node.proc.kill()
            state["n"] = 3

    try:
        proc = subprocess.Popen(["python", str(BRIDGE), *TASK, "--init-states", "0-3", "--modes", "gated",
                                 "--max-steps", "15", "--timeout", "3", "--reset-timeout", "3", "--out", str(out),
                                 "--no-progress"],
                                env=libero_env(domain), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        observer.spin_while(proc, 240, hook)
        _, stderr = proc.communicate()
        errors = [line for line in stderr.splitlines() if line.strip()]
        assert proc.returncode == 3 and len(errors) == 1, stderr[-3000:]
        assert "did not answer ~/reset within 3 s: the node is gone (3 episode(s) recorded" in errors[0], errors
        first, second, third = (json.loads(line) for line in lines())
        for rec, init in ((first, 0), (third, 2)):
            assert rec["init"] == init and rec["fault"] is True and rec["success"] is False, rec
            assert rec["reason"].startswith("timeout: no Action for the frame stamped"), rec["reason"]
            assert 5 <= rec["queries"] < 15, rec
        assert second["init"] == 1 and second["fault"] is False and second["queries"] == 15, second
        table = json.loads((out / "table.json").read_text())
        assert table["episodes_planned"] == 4 and table["episodes_done"] == 3
        assert table["runs"][0]["episodes"] == 3 and table["runs"][0]["faults"] == 2
    finally:
        observer.close()


def bad(args, domain, tmp_path, **env):
    proc = subprocess.run([str(EVAL), *args, "--out", str(tmp_path / "bad")], env=libero_env(domain, **env),
                          capture_output=True, text=True, timeout=120)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    return proc.returncode, lines


def test_bad_input_is_one_line_and_a_non_zero_exit(domain, tmp_path):
    require_libero()
    shape = tmp_path / "states.npy"
    np.save(shape, np.zeros((3, 10)))
    cases = [
        (["--suite", "libero_nope"], {}, 2, "no LIBERO suite 'libero_nope'"),
        ([*TASK[:2], "--tasks", "12"], {}, 2, "libero_spatial has 10 tasks (0-9): no task 12"),
        ([*TASK, "--init-file", str(shape)], {}, 2, "(N, 92) start states"),
        ([*TASK], {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent.json"}, 4, "headless rendering (MUJOCO_GL=egl) is not available"),
        ([*TASK], {"LIBERO_VENV": str(tmp_path / "no-venv")}, 4, "no LIBERO venv"),
    ]
    for args, env, code, says in cases:
        rc, lines = bad(args, domain, tmp_path, **env)
        assert rc == code and len(lines) == 1 and says in lines[0], (args, rc, lines)
    # A node that is not there: the bridge alone, nobody on this domain.
    proc = subprocess.run(["python", str(BRIDGE), *TASK, "--init-states", "0", "--connect-timeout", "2",
                           "--out", str(tmp_path / "none")], env=libero_env(domain), capture_output=True, text=True, timeout=120)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 3 and len(lines) == 1 and "no gated_vla_node /gated_vla_node on ROS domain" in lines[0], lines


def test_the_scripted_expert_solves_a_libero_spatial_episode(tmp_path):
    """The expert (launch_scripts/libero/expert_eval.py) on the suite's own init state 0 of
    task 0, with OpenVLA's conventions: the demos' source works on the real scenes."""
    require_libero()
    out = tmp_path / "expert"
    env = dict(os.environ, MUJOCO_GL="egl")
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    proc = subprocess.run(
        [str(LIBERO_VENV / "bin" / "python"), str(ROOT / "launch_scripts" / "libero" / "expert_eval.py"),
         *TASK, "--init-states", "0-0", "--out", str(out)],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())["libero_spatial"]
    assert (summary["episodes"], summary["successes"]) == (1, 1), summary


DART_CHECK = r"""
import json, os, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
import envs, make_demos
from make_demos import PERTURB_SCALE, Perturbation

# DART's noise: bursts cover about the share asked, stay within the bound, leave the
# gripper and the expert's own action alone.
noise, expert = Perturbation(0.3, 0.5, seed=7), np.array([0.4, -1.0, 0.2, 0.0, 0.01, -0.3, 1.0])
executed = np.array([noise.apply(expert.copy()) for _ in range(20000)])
moved = np.any(executed != expert, axis=1)
assert 0.25 < moved.mean() < 0.35, moved.mean()
assert np.all(executed[:, 6] == 1.0) and np.all(np.abs(executed[:, :6]) <= 1.0)
bound = np.minimum(expert[:6] + 0.5 * PERTURB_SCALE, 1) - np.maximum(expert[:6] - 0.5 * PERTURB_SCALE, -1)
assert np.all(executed[:, :6].max(0) - executed[:, :6].min(0) <= bound + 1e-9)
assert np.all(Perturbation(0.0, 0.5, seed=7).apply(expert) == expert)

# Two generation dirs merged into one dataset, with the statistics of the checkpoint it
# fine-tunes (not recomputed) and the proprio's (recorded with the demo, or added beside
# it): the tasks' demos from both, in task order.
out, rng = sys.argv[2], np.random.default_rng(0)
proprio = rng.uniform(-1, 1, (9, 8))
for k, (root, task, perturb) in enumerate((("clean", 0, None), ("dart", 0, 0.3), ("dart", 1, 0.3))):
    shard = os.path.join(out, root, "shards", f"task_{task:02d}")
    os.makedirs(shard, exist_ok=True)
    demo = os.path.join(shard, "demo_0000.npz")
    extra = {"proprio": proprio[3 * k:3 * k + 3]} if perturb else {}
    np.savez(demo, frames=rng.integers(0, 255, (3, 256, 256, 3), np.uint8),
             actions=rng.uniform(-1, 1, (3, 7)).astype(np.float32), state=np.zeros(9), **extra)
    if not perturb:
        np.save(make_demos.proprio_path(demo), proprio[:3])
    row = {"index": 0, "seed": 5 + task, "success": True, "steps": 3, "file": "demo_0000.npz"}
    row.update({"perturb": perturb} if perturb else {})
    open(os.path.join(shard, "log.jsonl"), "w").write(json.dumps(row) + "\n")
stats = os.path.join(out, "stats.json")
json.dump({"libero_spatial_no_noops": {"action": {"q01": [-1] * 7, "q99": [1] * 7}}}, open(stats, "w"))
make_demos.main(["--merge-only", "--out", os.path.join(out, "clean"), "--merge-with", os.path.join(out, "dart"),
                 "--stats-from", stats, "--dataset", os.path.join(out, "merged"), "--demos-per-task", "1"])
episodes = json.load(open(os.path.join(out, "merged", "episodes.json")))
assert [(e["task"], e["perturb"], e["start"]) for e in episodes] == [(0, 0.0, 0), (0, 0.3, 3), (1, 0.3, 6)], episodes
merged = json.load(open(os.path.join(out, "merged", "dataset_statistics.json")))["libero_spatial_no_noops"]
assert merged["action"] == json.load(open(stats))["libero_spatial_no_noops"]["action"]
assert np.allclose(merged["proprio"]["q99"], np.quantile(proprio, 0.99, axis=0)) and merged["proprio"]["mask"] == [True] * 8
import dataset
assert np.allclose(dataset.read_safetensors(os.path.join(out, "merged", "demos.safetensors"))["proprio"], proprio)
print("ok")
"""


def test_dart_demos_perturb_the_arm_and_merge_with_the_clean_ones(tmp_path):
    """make_demos.py --perturb: the noise the arm executes (the demo keeps the expert's action),
    and --merge-with / --stats-from: clean and DART shards into one dataset with a fine-tuned
    checkpoint's action statistics and the proprio's."""
    require_libero()
    env = dict(os.environ, MUJOCO_GL="egl")
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    proc = subprocess.run([str(LIBERO_VENV / "bin" / "python"), "-c", DART_CHECK, str(ROOT / "launch_scripts" / "libero"), str(tmp_path)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stdout[-1000:] + proc.stderr[-2000:]
