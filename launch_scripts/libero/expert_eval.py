#!/usr/bin/env python3
"""Runs the scripted expert on a LIBERO suite's own init states under OpenVLA's evaluation
conventions (env.seed(0), reset + set_init_state per episode, 10 wait steps, max steps per
suite), physics only (no renderer). Results are appended per episode to OUT/episodes.jsonl
(a rerun skips what is there) and summarized in OUT/summary.json.

    $LIBERO_VENV/bin/python launch_scripts/libero/expert_eval.py --suite libero_spatial \\
        --tasks 0 --init-states 0-0 --out /tmp/expert-smoke     # the smoke test
"""

import argparse
import json
import os
import sys
import time

T0 = time.time()
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import envs  # noqa: E402
from results import EpisodeLog, summarize  # noqa: E402


def run_episode(env, state, max_steps, trace=False):
    """One episode from `state`; returns (success, policy steps, last phase, steps a phase)."""
    from expert import Expert, Unsupported
    envs.reset_to(env, state)
    _, done = envs.wait(env)
    try:
        expert = Expert(env)
    except Unsupported as e:
        return False, 0, f"unsupported: {e}", {}
    steps = 0
    while not done and steps < max_steps:
        action = expert.act()
        _, _, done, _ = env.step(action)
        steps += 1
        if trace:
            print(f"  {steps:3d} {expert.phase:9s} {expert.describe()} a {action.round(2)}")
    return bool(done), steps, expert.phase, expert.phase_steps


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", help="e.g. 0,3,5 or 0-4 (default: all)")
    p.add_argument("--init-states", help="A-B inclusive (default: 0-49)")
    p.add_argument("--out", default="out/libero-expert", help="results directory")
    p.add_argument("--max-steps", type=int, help="default: OpenVLA's for the suite")
    p.add_argument("--trace", action="store_true", help="print every step")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--min-success", type=float, default=1.0,
                   help="exit 0 when the selected episodes' success rate reaches this")
    args = p.parse_args(argv)

    suite = envs.load_suite(args.suite)
    tasks = envs.parse_list(args.tasks, suite.n_tasks)
    max_steps = args.max_steps or envs.MAX_STEPS.get(args.suite, 300)
    os.makedirs(args.out, exist_ok=True)
    log = EpisodeLog(os.path.join(args.out, "episodes.jsonl"))

    plan = []
    for t in tasks:
        n = len(suite.get_task_init_states(t))
        for i in envs.parse_range(args.init_states, n):
            if (args.suite, t, i) not in log.done:
                plan.append((t, i))
    from tqdm import tqdm
    bar = tqdm(total=len(plan), disable=args.quiet, unit="ep", dynamic_ncols=True)
    env, env_task, resets, wins = None, None, 0, 0
    for t, i in plan:
        task = suite.get_task(t)
        if env_task != t:
            if env is not None:
                env.close()
            env, env_task, resets = envs.make_env(task, resolution=None), t, 0
        states = suite.get_task_init_states(t)
        # OpenVLA's loop resets once per episode after env.seed(0): the fixtures' small
        # re-placement follows that RNG sequence, so skipped episodes' resets are replayed.
        while resets < i:
            env.reset()
            resets += 1
        start = time.time()
        success, steps, phase, phases = run_episode(env, states[i], max_steps, trace=args.trace)
        resets += 1
        wins += success
        log.append({"suite": args.suite, "task": t, "init_state": i, "success": success,
                    "steps": steps, "phase": phase, "phases": phases,
                    "wall_s": round(time.time() - start, 3), "instruction": task.language})
        bar.update(1)
        bar.set_postfix(task=t, success=f"{wins}/{bar.n}")
    bar.close()
    if env is not None:
        env.close()
    summary = summarize(log.rows)
    summary_path = os.path.join(args.out, "summary.json")
    with open(summary_path, "w") as f:
        json.dump(summary, f, indent=2)
    for name, s in summary.items():
        print(f"{name}: {s['successes']}/{s['episodes']} ({100 * s['success_rate']:.1f}%), "
              f"mean steps {s['mean_steps_success']:.0f} (max {s['max_steps_success']}), "
              f"{s['mean_wall_s']:.1f} s/episode; failures: {s['failures'][:10]}")
    print(f"total wall {time.time() - T0:.1f} s (imports and env builds included); {summary_path}")
    selected = [r for r in log.rows if r["suite"] == args.suite and r["task"] in tasks]
    selected = [r for r in selected if r["init_state"] in set(envs.parse_range(
        args.init_states, len(suite.get_task_init_states(r["task"]))))]
    rate = sum(r["success"] for r in selected) / max(1, len(selected))
    return 0 if selected and rate >= args.min_success else 1


if __name__ == "__main__":
    sys.exit(main())
