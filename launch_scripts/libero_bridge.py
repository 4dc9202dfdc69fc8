#!/usr/bin/env python3
"""LIBERO over ROS 2: runs a LIBERO suite headless and is the robot for a running
gated_vla_node. Per episode: the node's ~/reset, the task's language on /vla/instruction
(latched), the env reset to the start state, OpenVLA's 10 wait steps, then the agentview
camera (256x256 rgb8, rotated 180 degrees, the env's time in the stamp; the wrist camera and
OFT's 8-D proprio when the checkpoint takes them) and /clock, and the node's Actions
applied: lockstep by stamp by default, or on the beat (--control-rate 20, the node's
control_rate) at LIBERO's 20 Hz. Success is the env's `done` (the task's BDDL goal).

Each (mode, task, start state) episode is one JSON line in OUT/episodes.jsonl (a rerun
skips those done), its per-step trace in OUT/traces/, and OUT/table.json is rewritten
after each: per mode episodes, successes with a 95% Wilson interval, TFLOPs per step,
ratio to full, gate rate (from /vla/cache_diagnostics), and per task.

  libero_bridge.py --suite libero_spatial [--tasks 0,3] [--init-states 0-9 | --init-file F.npy]
      [--modes full,vla_cache,gated] [--out DIR] [--control-rate 20] [--max-steps N] ...

Usually started by launch_scripts/libero_eval.sh, which starts the node too. Exit codes:
2 bad input, 3 no node (or it went away), 4 LIBERO or headless rendering missing."""

import argparse
import datetime
import json
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
# launch_scripts/libero/ holds the bridge's modules; launch_scripts/ itself must not be on
# the path, where that folder would stand for the `libero` package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]
sys.path.insert(0, str(HERE / "libero"))

# bddl's lark imports deprecated modules: noise on stderr, where errors go.
warnings.filterwarnings("ignore", category=DeprecationWarning)

import bridge_sim  # noqa: E402
from bridge_sim import BadInput, Unavailable  # noqa: E402

MODES = ("full", "vla_cache", "gated")
PROG = "libero_bridge"


class Parser(argparse.ArgumentParser):
    def error(self, message):
        fail(2, message)


def fail(code, message):
    print(f"{PROG}: error: {message}", file=sys.stderr)
    sys.exit(code)


def parse_args(argv):
    p = Parser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", required=True, help="libero_spatial, libero_object, libero_goal, libero_10 or libero_90")
    p.add_argument("--tasks", help="task indices, e.g. 0,3,5-9 (default: every task)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--init-states", help="the suite's start states, e.g. 0-9 (default: all 50)")
    g.add_argument("--init-file", help=".npy of (N, D) start states for the one task given")
    p.add_argument("--modes", default=",".join(MODES), help="cache_mode per run (default full,vla_cache,gated)")
    p.add_argument("--out", help="results folder (default build/libero_eval/SUITE)")
    p.add_argument("--node", default="/gated_vla_node", help="the node's fully qualified name")
    p.add_argument("--prefix", default="", help="a robot namespace its topics are under (e.g. /arm_a)")
    p.add_argument("--checkpoint", help="the node's checkpoint folder, to see whether it takes the wrist camera "
                   "and proprio (default: the node's checkpoint parameter)")
    p.add_argument("--control-rate", type=float, default=0.0, help="0: lockstep by stamp; HZ: on the beat (LIBERO: 20)")
    p.add_argument("--max-steps", type=int, help="override the suite's max steps (a short CI run)")
    p.add_argument("--open-loop", type=int, help="rows of an OFT chunk run before the next query (default: all)")
    p.add_argument("--wrist", action=argparse.BooleanOptionalAction, help="publish the wrist camera (default: the checkpoint's)")
    p.add_argument("--proprio", action=argparse.BooleanOptionalAction, help="publish OFT's 8-D proprio (default: the checkpoint's)")
    p.add_argument("--timeout", type=float, default=60.0, help="s to wait for one Action before the episode fails")
    p.add_argument("--connect-timeout", type=float, default=30.0, help="s to wait for the node to appear")
    p.add_argument("--reset-timeout", type=float, default=30.0, help="s to wait for ~/reset before the node counts as gone")
    p.add_argument("--enable-output", action="store_true", help="set the node's enable_output true (it sends no Action while false)")
    p.add_argument("--retry-faults", action="store_true", help="run again episodes recorded as faults (timeouts)")
    p.add_argument("--bag", help="also write what is sent to the node (instruction, cameras, proprio) as a rosbag2 "
                   "bag (MCAP) at this path, for `gvla replay --episode-per-instruction`")
    p.add_argument("--check-only", action="store_true", help="check the input, LIBERO and rendering, then exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    a.modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    bad = [m for m in a.modes if m not in MODES]
    if bad or not a.modes:
        fail(2, f"unknown mode {bad[0] if bad else a.modes!r} (modes: {', '.join(MODES)})")
    if a.max_steps is not None and a.max_steps < 1:
        fail(2, "--max-steps must be at least 1")
    if a.control_rate < 0 or a.timeout <= 0:
        fail(2, "--control-rate must be >= 0 and --timeout > 0")
    return a


def plan(a):
    """The suite, its tasks and the (task, start state) pairs; every bad input caught here."""
    suite = bridge_sim.Suite(a.suite)
    tasks = bridge_sim.parse_indices(a.tasks, suite.n_tasks, "task", suite.name) if a.tasks else list(range(suite.n_tasks))
    if a.init_file and len(tasks) != 1:
        fail(2, "--init-file holds the start states of one task: give --tasks N")
    if a.init_file and not os.path.isfile(a.init_file):
        fail(2, f"no init file {a.init_file}")
    specs = [suite.task(i, a.init_file) for i in tasks]
    inits = {}
    for s in specs:
        n = len(s.init_states)
        inits[s.index] = bridge_sim.parse_indices(a.init_states, n, "start state", f"{suite.name} task {s.index}") if a.init_states else list(range(n))
    return suite, specs, inits


def model_inputs(a, link):
    """Chunk size, wrist camera and proprio of the node's checkpoint (its oft_config.json)."""
    ckpt = a.checkpoint or link.get_params(["checkpoint"])["checkpoint"]
    oft = Path(ckpt) / "oft_config.json" if ckpt else None
    chunk, wrist, proprio = 1, False, False
    if oft and oft.is_file():
        c = json.loads(oft.read_text())
        chunk = int(c.get("chunk_size", 8))
        wrist = int(c.get("num_images_in_input", 1)) > 1
        proprio = bool(c.get("use_proprio", False))
    return ckpt, chunk, (wrist if a.wrist is None else a.wrist), (proprio if a.proprio is None else a.proprio)


class Config:
    pass


def prepare_node(a, link):
    params = link.get_params(["enable_output", "action_scale", "use_sim_time", "cache_mode", "control_rate",
                              "image_qos_reliability", "margin_threshold", "image_pipeline", "center_crop"])
    if not params["enable_output"]:
        if not a.enable_output:
            fail(3, f"{a.node} has enable_output false and sends no Action: start it with -p enable_output:=true "
                    "or pass --enable-output")
        link.set_params(enable_output=True)
    if params["action_scale"] != 1.0:
        fail(2, f"{a.node} scales actions by {params['action_scale']}: LIBERO's actions are the policy's, "
                "start it with -p action_scale:=1.0")
    # Frames carry the env's time: the node judges their age by /clock.
    link.set_params(use_sim_time=True, control_rate=float(a.control_rate))
    return params


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        bridge_sim.import_libero()
        suite, specs, inits = plan(a)
    except BadInput as e:
        fail(2, str(e))
    except Unavailable as e:
        fail(4, str(e))
    if a.check_only:
        n = sum(len(v) for v in inits.values()) * len(a.modes)
        print(f"{suite.name}: {len(specs)} task(s), {n} episode(s); LIBERO and rendering ok")
        return 0
    try:
        from bridge_ros import NodeAbsent, NodeLink
    except ImportError as e:
        fail(4, f"rclpy or gated_vla_msgs missing ({e}): run through launch_scripts/libero_eval.sh, or build the "
                "messages for this venv (launch_scripts/build_msgs.sh) and source launch_scripts/env.sh")
    from tqdm import tqdm

    from bridge_episode import EPISODE_OFFSET_NS, Clocked, run_beat, run_lockstep
    from bridge_results import Results, episode_key, write_table

    out = a.out or str(HERE.parent / "build" / "libero_eval" / suite.name)
    results = Results(out)
    domain = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    link = NodeLink(domain, a.node, a.prefix)
    if a.bag:
        from bridge_bag import BagRecorder
        if os.path.exists(a.bag):
            fail(2, f"--bag {a.bag} exists: a bag is written whole, give a new path")
        link.recorder = BagRecorder(a.bag, a.prefix)
    try:
        link.connect(a.connect_timeout)
        node_params = prepare_node(a, link)
        ckpt, chunk, wrist, proprio = model_inputs(a, link)
    except NodeAbsent as e:
        fail(3, str(e))
    except RuntimeError as e:
        fail(3, str(e))
    cfg = Config()
    cfg.max_steps = a.max_steps or suite.max_steps
    cfg.chunk_size, cfg.wrist, cfg.proprio = chunk, wrist, proprio
    cfg.open_loop = a.open_loop or chunk
    cfg.timeout, cfg.control_rate = a.timeout, a.control_rate
    control = f"beat {a.control_rate:g} Hz" if a.control_rate else "lockstep"

    episodes = [(s, k, m) for s in specs for k in inits[s.index] for m in a.modes]
    keys = [episode_key(m, s.suite, s.index, s.init_source, k) for s, k, m in episodes]
    todo = [(e, key) for e, key in zip(episodes, keys) if not results.done(key, a.retry_faults)]
    meta = {"suite": suite.name, "checkpoint": ckpt or "(the node's embedded policy)", "control": control,
            "max_steps": cfg.max_steps, "wait_steps": bridge_sim.WAIT_STEPS, "resolution": bridge_sim.RESOLUTION,
            "chunk_size": chunk, "open_loop": cfg.open_loop, "wrist": wrist, "proprio": proprio,
            "node_params": node_params, "episodes_planned": len(keys)}

    def table():
        recs = [results.records[k] for k in keys if k in results.records]
        write_table(out, recs, a.modes, {**meta, "episodes_done": len(recs)})

    bar = tqdm(total=len(keys), initial=len(keys) - len(todo), unit="ep", disable=a.no_progress, file=sys.stderr,
               dynamic_ncols=True)
    env, env_task, mode_now, run_no, answered = None, None, node_params["cache_mode"], 0, False
    try:
        for (spec, k, mode), key in todo:
            if env_task != spec.index:
                if env is not None:
                    env.close()
                need = max(kk for (s, kk, _), _ in todo if s.index == spec.index) + 1
                env = bridge_sim.LiberoEnv(spec, wrist, need)
                env_task = spec.index
                link.instruct(spec.language, 10.0)
            clocked = Clocked()
            t0 = time.perf_counter()
            if mode != mode_now:
                link.set_params(cache_mode=mode)
                mode_now = mode
            if not link.reset(a.reset_timeout):
                fail(3, f"{a.node} did not answer ~/reset within {a.reset_timeout:g} s: the node is gone "
                        f"({len(results.records)} episode(s) recorded in {out}; rerun to resume)")
            run_no += 1
            base = run_no * EPISODE_OFFSET_NS
            link.record_episode_start(spec.language, base)
            clocked.add("reset", time.perf_counter() - t0)
            run = run_beat if a.control_rate else run_lockstep
            success, reason, t, queries = run(env, link, k, base, cfg, clocked)
            fault = reason not in ("success", "max_steps")
            if fault and not answered and not queries:
                fail(3, f"{a.node} answered no frame: {reason}")
            answered = answered or bool(queries)
            rec, trace = record(spec, k, mode, success, reason, fault, t, queries, link, clocked,
                                time.perf_counter() - t0, a.control_rate, cfg, key)
            results.add(rec, trace)
            table()
            bar.update(1)
            bar.set_postfix_str(f"{mode} t{spec.index} #{k}: {reason[:40]}")
    except NodeAbsent as e:
        fail(3, str(e))
    except KeyboardInterrupt:
        bar.close()
        print(f"{PROG}: interrupted; {sum(k in results.records for k in keys)} of {len(keys)} episode(s) recorded in "
              f"{out}: rerun to resume", file=sys.stderr)
        sys.exit(130)
    finally:
        bar.close()
        if env is not None:
            env.close()
        if link.recorder is not None:
            link.recorder.close()
            print(f"{PROG}: {link.recorder.messages} message(s) in {a.bag}", file=sys.stderr)
    table()
    recs = [results.records[k] for k in keys if k in results.records]
    faults = sum(1 for r in recs if r.get("fault"))
    wins = sum(1 for r in recs if r["success"])
    print(f"{PROG}: {wins}/{len(recs)} successes, {faults} fault(s); {out}/table.json", file=sys.stderr)
    link.close()
    return 0


def record(spec, k, mode, success, reason, fault, t, queries, link, clocked, wall, rate, cfg, key):
    stamps = [q[0] for q in queries] if not rate else sorted(link.cache)
    diags = link.diagnostics_for(stamps, 2.0 if queries else 0.0)
    node_s = sum((d.latency_ms + d.queue_ms) / 1000.0 for d in diags.values())
    waited = clocked.s.get("wait", 0.0)
    parts = {p: round(v, 4) for p, v in clocked.s.items()}
    if not rate:
        parts["node"] = round(node_s, 4)
        parts["dds_and_decode"] = round(max(0.0, waited - node_s), 4)
    parts["other"] = round(wall - sum(clocked.s.values()), 4)
    trace = []
    for ns, sent, arrival, rows in queries:
        d = diags.get(ns)
        trace.append({
            "stamp_ns": ns,
            "roundtrip_ms": None if sent is None else round((arrival - sent) * 1e3, 3),
            "action": [float(x) for x in rows[0]],
            "env_gripper": float(bridge_sim.env_action(rows[0])[6]),
            "rows": len(rows),
            **({} if d is None else {"step": d.step, "episode": d.episode, "mode": d.mode, "margin": d.margin,
                                     "margin_threshold": d.margin_threshold, "gate_fired": d.gate_fired,
                                     "cache_state": d.cache_state, "reused_patches": d.reused_patches,
                                     "tflops": d.tflops, "tflops_full": d.tflops_full, "latency_ms": d.latency_ms}),
        })
    rts = [q["roundtrip_ms"] for q in trace if q["roundtrip_ms"] is not None]
    lat = [d.latency_ms for d in diags.values()]
    rec = {
        "key": key, "suite": spec.suite, "task": spec.index, "task_name": spec.name, "instruction": spec.language,
        "init": k, "init_source": spec.init_source, "mode": mode,
        "control": f"beat {rate:g} Hz" if rate else "lockstep",
        "success": success, "reason": reason, "fault": fault,
        "steps": max(0, t - bridge_sim.WAIT_STEPS), "env_steps": t, "max_steps": cfg.max_steps,
        "queries": len(queries), "diagnostics": len(diags),
        "tflops": sum(d.tflops for d in diags.values()), "tflops_full": sum(d.tflops_full for d in diags.values()),
        "gate_fired": sum(1 for d in diags.values() if d.gate_fired),
        "modes_seen": sorted({d.mode for d in diags.values()}),
        "node_episode": max((d.episode for d in diags.values()), default=None),
        "wall_s": round(wall, 3), "time_s": parts, **({"counts": clocked.n} if clocked.n else {}),
        "roundtrip_ms_median": round(statistics.median(rts), 3) if rts else None,
        "node_latency_ms_median": round(statistics.median(lat), 3) if lat else None,
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    return rec, trace


if __name__ == "__main__":
    sys.exit(main())
