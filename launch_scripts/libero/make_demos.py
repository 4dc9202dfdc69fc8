#!/usr/bin/env python3
"""Expert demos on freshly sampled LIBERO start states, written as `gvla train`'s dataset.

Start states are never the suites' 50 init states (the test set): each demo samples new
placements with a hard reset of a physics-only env seeded with its own seed (--seed-base +
1000 x task + index). The demo is then recorded under the evaluation's conventions: reset +
the sampled state (fixtures put back where they were sampled), 10 wait steps, the agentview
frame as the bridge publishes it (256x256, rotated 180 deg), the expert's action in OpenVLA's
convention (gripper 1 open / 0 close). Only successful demos are kept.

Generation is resumable per task: OUT/shards/task_NN/ holds one .npz per kept demo (256x256
frames, actions, the start state) and log.jsonl (every attempt); a rerun continues each task
until it has --demos-per-task. Then the merge writes OUT/demos.safetensors (frames resized to
224 with PIL bicubic, the node's default preprocessing), episodes.json,
dataset_statistics.json and start_states/task_NN.npy (the kept demos' start states, as
`get_task_init_states` returns them, for the bridge's --init-file).

    $LIBERO_VENV/bin/python launch_scripts/libero/make_demos.py --suite libero_spatial \\
        --demos-per-task 50 --out out/libero-demos/spatial
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

import dataset  # noqa: E402
import envs  # noqa: E402


# DART's noise per axis, in the action's units (1 = 5 cm or 0.5 rad a step): the arm's
# translation and yaw, where a policy's errors show; little on roll and pitch, which the
# expert keeps near zero; none on the gripper.
PERTURB_SCALE = np.array([1.0, 1.0, 1.0, 0.1, 0.1, 0.5])


class Perturbation:
    """DART (Laskey et al. 2017): bursts of 1-5 steps on which the arm executes the expert's
    action plus a uniform offset of up to `scale` x PERTURB_SCALE per axis, covering a share
    `share` of the steps. The demo records the expert's own action, so it shows how to come
    back from the states a slightly wrong policy reaches."""

    def __init__(self, share, scale, seed):
        self.share, self.scale = share, scale
        self.rng = np.random.default_rng(seed)
        self.left, self.offset = 0, np.zeros(6)

    def apply(self, action):
        if self.left == 0 and self.share > 0 and self.rng.random() < self.share / 3:
            self.left = int(self.rng.integers(1, 6))  # mean burst of 3 steps
            self.offset = self.rng.uniform(-1, 1, 6) * self.scale * PERTURB_SCALE
        if self.left == 0:
            return action
        self.left -= 1
        out = action.copy()
        out[:6] = np.clip(out[:6] + self.offset, -1.0, 1.0)
        return out


def record(env, state, fixtures, max_steps, perturbation=None):
    """One expert episode with frames; returns (success, frames, proprio, policy actions, env
    actions) (the expert's actions; the executed ones differ on a perturbation's steps)."""
    from expert import Expert, to_policy
    envs.reset_to(env, state, fixtures)
    obs, done = envs.wait(env)
    expert = Expert(env)
    frames, proprio, actions, env_actions = [], [], [], []
    while not done and len(actions) < max_steps:
        frames.append(envs.agentview(obs))
        proprio.append(envs.proprio(obs))
        a = expert.act()
        env_actions.append(a)
        actions.append(to_policy(a))
        obs, _, done, _ = env.step(perturbation.apply(a) if perturbation else a)
    return bool(done), frames, proprio, actions, env_actions


def proprio_path(demo):
    """Where `add_proprio` keeps a demo's proprio (beside it: rewriting its frames is slow)."""
    return demo[:-len(".npz")] + ".proprio.npy"


def load_proprio(demo):
    """The demo's proprio [steps, 8], recorded with it or added after; None when it has none."""
    with np.load(demo) as z:
        if "proprio" in z.files:
            return z["proprio"]
    return np.load(proprio_path(demo)) if os.path.exists(proprio_path(demo)) else None


def add_proprio(suite, shards, bar):
    """Demos recorded before proprio was kept get it (a `.proprio.npy` beside each) by
    replaying their actions from their start state in a physics-only env; the replay must
    reach the goal within the demo's last tenth of steps, or it is refused (a DART demo,
    whose executed actions are not kept, always has its proprio)."""
    from tqdm import tqdm
    for name in sorted(d for d in os.listdir(shards) if d.startswith("task_")):
        shard, t = os.path.join(shards, name), int(name.split("_")[1])
        files = [f for f in sorted(os.listdir(shard)) if f.startswith("demo_") and
                 f.endswith(".npz") and ".partial" not in f]
        todo = [f for f in files if load_proprio(os.path.join(shard, f)) is None]
        if not todo:
            continue
        env = envs.make_env(suite.get_task(t), resolution=None)
        try:
            for f in tqdm(todo, desc=f"proprio {name}", unit="demo", disable=not bar):
                path = os.path.join(shard, f)
                with np.load(path) as z:  # not the frames: decompressing them is the cost
                    state, fixtures = z["state"], json.loads(str(z["fixtures"]))
                    env_actions = z["env_actions"]
                envs.reset_to(env, state, fixtures)
                obs, done = envs.wait(env)
                proprio, succeeded = [], None
                for i, a in enumerate(env_actions):
                    proprio.append(envs.proprio(obs))
                    obs, _, done, _ = env.step(a)
                    succeeded = i + 1 if done and succeeded is None else succeeded
                # Contacts amplify the soft reset's ~1e-9 differences: the replay may reach
                # the goal a step or two before the demo did; it must reach it near the end.
                if succeeded is None or succeeded < 0.9 * len(env_actions):
                    raise SystemExit(f"{path}: the replay does not end in success near the "
                                     f"demo's end (step {succeeded} of {len(env_actions)})")
                tmp = proprio_path(path) + ".partial.npy"
                np.save(tmp, np.array(proprio))
                os.replace(tmp, proprio_path(path))
        finally:
            env.close()


def novel(state, init_states):
    """The smallest max-abs difference to the suite's init states (0 = the same state)."""
    n = min(len(state), init_states.shape[1])
    return float(np.abs(init_states[:, 1:n] - state[1:n]).max(axis=1).min())


def read_log(path):
    rows = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    pass  # cut off mid-write: that attempt runs again
    return rows


def generate_task(suite, suite_name, t, want, shard, seed_base, max_attempts, bar, perturb):
    os.makedirs(shard, exist_ok=True)
    log_path = os.path.join(shard, "log.jsonl")
    rows = read_log(log_path)
    kept = [r for r in rows if r["success"] and os.path.exists(os.path.join(shard, r["file"]))]
    bar.update(min(len(kept), want))
    if len(kept) >= want:
        return kept
    task = suite.get_task(t)
    init_states = suite.get_task_init_states(t)
    max_steps = envs.MAX_STEPS.get(suite_name, 300)
    sampler = envs.make_env(task, resolution=None, hard_reset=True)
    recorder = envs.make_env(task, resolution=envs.RESOLUTION)
    index = max((r["index"] for r in rows), default=-1) + 1
    try:
        while len(kept) < want and index < max_attempts:
            seed = seed_base + 1000 * t + index
            start = time.time()
            sampler.seed(seed)  # LIBERO's placement samplers draw from numpy's global RNG
            state, fixtures = envs.sample_start(sampler)
            distance = novel(state, init_states)
            row = {"index": index, "seed": seed, "novelty": round(distance, 5)}
            if distance < 1e-4:
                row.update(success=False, reason="equals a suite init state")
            else:
                t0 = time.time()
                noise = Perturbation(perturb[0], perturb[1], seed) if perturb[0] > 0 else None
                ok, frames, proprio, actions, env_actions = record(recorder, state, fixtures,
                                                                   max_steps, noise)
                row.update(success=ok, steps=len(actions), record_s=round(time.time() - t0, 2))
                if noise:
                    row.update(perturb=perturb[0], perturb_scale=perturb[1])
                if ok:
                    name = f"demo_{index:04d}.npz"
                    tmp = os.path.join(shard, name + ".partial.npz")
                    np.savez_compressed(tmp, frames=np.stack(frames), proprio=np.array(proprio),
                                        actions=np.array(actions),
                                        env_actions=np.array(env_actions), state=state,
                                        fixtures=json.dumps(fixtures))
                    os.replace(tmp, os.path.join(shard, name))
                    mb = os.path.getsize(os.path.join(shard, name)) / 1e6
                    row.update(file=name, mb=round(mb, 2))
            row["wall_s"] = round(time.time() - start, 2)
            with open(log_path, "a") as f:
                f.write(json.dumps(row) + "\n")
            if row["success"]:
                kept.append(row)
                bar.update(1)
            bar.set_postfix(task=t, kept=len(kept), attempts=index + 1)
            index += 1
    finally:
        sampler.close()
        recorder.close()
    if len(kept) < want:
        print(f"task {t}: only {len(kept)} of {want} demos in {max_attempts} attempts")
    return kept


def merge(roots, out, suite_name, suite, want, stats_from=None):
    """The kept demos of every shard root (up to `want` a task from each, in index order) ->
    the trainer's dataset in `out`; its statistics those of `stats_from` when given (to
    fine-tune a checkpoint, whose action bins they define), else computed."""
    os.makedirs(out, exist_ok=True)
    plan = []
    for shards in roots:
        tasks = sorted(int(d.split("_")[1]) for d in os.listdir(shards) if d.startswith("task_"))
        for t in tasks:
            shard = os.path.join(shards, f"task_{t:02d}")
            rows = [r for r in read_log(os.path.join(shard, "log.jsonl"))
                    if r["success"] and os.path.exists(os.path.join(shard, r["file"]))]
            rows.sort(key=lambda r: r["index"])
            plan.extend((t, shard, r) for r in rows[:want])
    plan.sort(key=lambda p: p[0])
    if not plan:
        raise SystemExit(f"no demos under {shards}")
    frames = sum(r["steps"] for _, _, r in plan)
    proprio = [load_proprio(os.path.join(shard, r["file"])) for _, shard, r in plan]
    with_proprio = all(p is not None for p in proprio)
    if not with_proprio and any(p is not None for p in proprio):
        print(f"merge: {sum(p is None for p in proprio)} demos have no proprio "
              "(--add-proprio gives it them): the dataset has none")
    writer = dataset.SafetensorsWriter(os.path.join(out, "demos.safetensors"), frames,
                                       proprio_dim=proprio[0].shape[1] if with_proprio else 0)
    episodes, states = [], {}
    from tqdm import tqdm
    for e, (t, shard, r) in enumerate(tqdm(plan, desc="merge", unit="demo")):
        with np.load(os.path.join(shard, r["file"])) as z:
            small = np.stack([dataset.resize_frame(f) for f in z["frames"]])
            writer.add(small, z["actions"], e, proprio[e] if with_proprio else None)
            states.setdefault(t, []).append(z["state"])
        episodes.append({"suite": suite_name, "seed": r["seed"],
                         "instruction": suite.get_task(t).language,
                         "start": sum(x["len"] for x in episodes), "len": r["steps"],
                         "success": True, "task": t, "sample": r["index"],
                         "perturb": r.get("perturb", 0.0)})
    actions, proprio = writer.close()
    # Read the header back: the shapes `gvla train` checks.
    check = dataset.read_safetensors(os.path.join(out, "demos.safetensors"))
    assert check["images"].shape == (frames, dataset.IMAGE_SIZE, dataset.IMAGE_SIZE, 3)
    assert check["actions"].shape == (frames, 7) and check["episode"].shape == (frames,)
    assert proprio is None or check["proprio"].shape == proprio.shape
    os.makedirs(os.path.join(out, "start_states"), exist_ok=True)
    for t, s in states.items():
        np.save(os.path.join(out, "start_states", f"task_{t:02d}.npy"), np.stack(s))
    stats = dataset.write_metadata(out, episodes, actions, key=f"{suite_name}_no_noops",
                                   stats_from=stats_from, proprio=proprio)
    return len(episodes), frames, stats


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", help="e.g. 0,3,5 or 0-4 (default: all)")
    p.add_argument("--demos-per-task", type=int, default=50)
    p.add_argument("--out", default="out/libero-demos")
    p.add_argument("--seed-base", type=int, default=100000,
                   help="sample seeds are seed-base + 1000 x task + attempt")
    p.add_argument("--max-attempts", type=int, default=None,
                   help="per task (default: 2 x demos-per-task + 10)")
    p.add_argument("--merge-only", action="store_true", help="only merge the shards there are")
    p.add_argument("--dataset", help="where the merged dataset goes (default: OUT); e.g. the "
                   "first 25 demos a task merged apart while generation goes on")
    p.add_argument("--no-merge", action="store_true",
                   help="only generate (e.g. one task a process, merged later)")
    p.add_argument("--perturb", type=float, default=0.0,
                   help="DART: the share of steps (in bursts of 1-5) on which the arm executes "
                   "the expert's action plus noise; the demo records the expert's (default 0)")
    p.add_argument("--perturb-scale", type=float, default=0.5,
                   help="the noise's bound, as a share of a full step per axis (default 0.5)")
    p.add_argument("--add-proprio", action="store_true",
                   help="give the demos recorded without OFT's proprio theirs (replayed "
                   "without rendering), then merge")
    p.add_argument("--merge-with", nargs="*", default=[], metavar="DIR",
                   help="other generation dirs whose shards join the merged dataset")
    p.add_argument("--stats-from", metavar="JSON",
                   help="the action statistics to give the merged dataset, from a "
                   "dataset_statistics.json or a checkpoint's config.json (a checkpoint being "
                   "fine-tuned defines its action bins by its own), instead of computing them")
    args = p.parse_args(argv)
    if args.merge_only and args.no_merge:
        p.error("--merge-only and --no-merge exclude each other")
    if not 0.0 <= args.perturb <= 1.0:
        p.error(f"--perturb is a share of the steps, in [0, 1], not {args.perturb}")

    started = time.time()
    suite = envs.load_suite(args.suite)
    if args.add_proprio:
        add_proprio(suite, os.path.join(args.out, "shards"), bar=True)
    elif not args.merge_only:
        from tqdm import tqdm
        tasks = envs.parse_list(args.tasks, suite.n_tasks)
        bar = tqdm(total=len(tasks) * args.demos_per_task, unit="demo", dynamic_ncols=True)
        attempts = args.max_attempts or 2 * args.demos_per_task + 10
        for t in tasks:
            shard = os.path.join(args.out, "shards", f"task_{t:02d}")
            generate_task(suite, args.suite, t, args.demos_per_task, shard, args.seed_base,
                          attempts, bar, (args.perturb, args.perturb_scale))
        bar.close()
    if not args.no_merge:
        dataset_dir = args.dataset or args.out
        roots = [os.path.join(d, "shards") for d in [args.out, *args.merge_with]]
        n, frames, _ = merge(roots, dataset_dir, args.suite, suite, args.demos_per_task,
                             args.stats_from)
        size = os.path.getsize(os.path.join(dataset_dir, "demos.safetensors")) / 1e6
        print(f"{dataset_dir}: {n} demos, {frames} frames ({frames / n:.0f} a demo), "
              f"demos.safetensors {size:.0f} MB")
    print(f"wall {time.time() - started:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
