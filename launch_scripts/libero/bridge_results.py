"""Episode records (one JSON line each, appended as each episode ends, so a run cut off
resumes where it stopped), per-episode traces, and DIR/table.json: per mode (and per task)
episodes, successes with a 95% Wilson interval, TFLOPs per step and ratio to full from the
node's CacheDiagnostics, gate rate."""

import json
import math
import os
from collections import defaultdict

Z95 = 1.959963984540054


def wilson(successes, n, z=Z95):
    """The 95% Wilson score interval of successes / n."""
    if n == 0:
        return [0.0, 1.0]
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


def episode_key(mode, suite, task, init_source, init):
    return f"{mode}/{suite}/{task}/{init_source}/{init}"


class Results:
    def __init__(self, out_dir):
        self.dir = out_dir
        os.makedirs(os.path.join(out_dir, "traces"), exist_ok=True)
        self.path = os.path.join(out_dir, "episodes.jsonl")
        self.records = {}
        if os.path.exists(self.path):
            with open(self.path) as f:
                for line in f:
                    line = line.strip()
                    if not line:
                        continue
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut short by a kill: that episode runs again
                    self.records[rec["key"]] = rec

    def done(self, key, retry_faults=False):
        rec = self.records.get(key)
        return rec is not None and not (retry_faults and rec.get("fault"))

    def add(self, rec, trace):
        name = rec["key"].replace("/", "_").replace(":", "_") + ".json"
        with open(os.path.join(self.dir, "traces", name), "w") as f:
            json.dump(trace, f)
        rec["trace"] = os.path.join("traces", name)
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.records[rec["key"]] = rec


def summarize(records):
    n = len(records)
    wins = sum(1 for r in records if r["success"])
    queries = sum(r["queries"] for r in records)
    with_diag = sum(r["diagnostics"] for r in records)
    tflops = sum(r["tflops"] for r in records)
    tflops_full = sum(r["tflops_full"] for r in records)
    gates = sum(r["gate_fired"] for r in records)
    return {
        "episodes": n,
        "successes": wins,
        "success_rate": wins / n if n else 0.0,
        "ci95": wilson(wins, n),
        "faults": sum(1 for r in records if r.get("fault")),
        "steps": queries,
        "tflops_per_step": tflops / with_diag if with_diag else None,
        "tflops_full_per_step": tflops_full / with_diag if with_diag else None,
        "gate_rate": gates / with_diag if with_diag else None,
        "mean_steps": sum(r["steps"] for r in records) / n if n else 0.0,
        "wall_s_per_episode": sum(r["wall_s"] for r in records) / n if n else 0.0,
    }


def table(records, modes, meta):
    """table.json's object: `runs`, one per mode in `modes` order. ratio_to_full is the
    mode's TFLOPs over what the same steps cost in full (the node's CacheDiagnostics
    tflops_full, step by step); ratio_to_full_run divides by the full run's TFLOPs per step
    instead, when full was run."""
    by_mode = defaultdict(list)
    for r in records:
        by_mode[r["mode"]].append(r)
    full = summarize(by_mode["full"]) if by_mode.get("full") else None
    runs = []
    for mode in modes:
        recs = by_mode.get(mode, [])
        run = {"mode": mode, **summarize(recs)}
        run["ratio_to_full"], run["ratio_to_full_run"] = ratio(run, full)
        tasks = defaultdict(list)
        for r in recs:
            tasks[(r["suite"], r["task"])].append(r)
        full_tasks = defaultdict(list)
        for r in by_mode.get("full", []):
            full_tasks[(r["suite"], r["task"])].append(r)
        run["per_task"] = []
        for (suite, task), trs in sorted(tasks.items()):
            s = summarize(trs)
            ft = summarize(full_tasks[(suite, task)]) if full_tasks.get((suite, task)) else None
            s["ratio_to_full"], s["ratio_to_full_run"] = ratio(s, ft)
            run["per_task"].append({"suite": suite, "task": task, "task_name": trs[0]["task_name"], **s})
        runs.append(run)
    return {**meta, "runs": runs}


def ratio(run, full):
    """(over the same steps in full, over the full run's per step)."""
    own = run["tflops_per_step"] / run["tflops_full_per_step"] if run["tflops_per_step"] and run["tflops_full_per_step"] else None
    vs_run = run["tflops_per_step"] / full["tflops_per_step"] if run["tflops_per_step"] and full and full["tflops_per_step"] else None
    return own, vs_run


def write_table(out_dir, records, modes, meta):
    obj = table(records, modes, meta)
    tmp = os.path.join(out_dir, "table.json.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, os.path.join(out_dir, "table.json"))
    return obj
