"""Per-episode results appended to a JSONL file (a run cut off resumes where it stopped) and
their summary."""

import json
import os


class EpisodeLog:
    def __init__(self, path):
        self.path = path
        self.rows = []
        if os.path.exists(path):
            with open(path) as f:
                for line in f:
                    line = line.strip()
                    if line:
                        try:
                            self.rows.append(json.loads(line))
                        except json.JSONDecodeError:
                            pass  # a line cut off mid-write: that episode runs again
        self.done = {self.key(r) for r in self.rows}

    @staticmethod
    def key(row):
        return (row["suite"], int(row["task"]), int(row["init_state"]))

    def append(self, row):
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.rows.append(row)
        self.done.add(self.key(row))


def summarize(rows):
    """Success per task and per suite, mean steps and wall time per episode."""
    suites = {}
    for r in rows:
        suite = suites.setdefault(r["suite"], {"tasks": {}})
        t = suite["tasks"].setdefault(str(r["task"]), {"episodes": 0, "successes": 0,
                                                       "instruction": r.get("instruction", "")})
        t["episodes"] += 1
        t["successes"] += int(bool(r["success"]))
    for name, suite in suites.items():
        mine = [r for r in rows if r["suite"] == name]
        wins = [r for r in mine if r["success"]]
        suite["episodes"] = len(mine)
        suite["successes"] = len(wins)
        suite["success_rate"] = len(wins) / max(1, len(mine))
        suite["mean_steps_success"] = sum(r["steps"] for r in wins) / max(1, len(wins))
        suite["max_steps_success"] = max((r["steps"] for r in wins), default=0)
        suite["mean_wall_s"] = sum(r["wall_s"] for r in mine) / max(1, len(mine))
        suite["failures"] = [
            {k: r[k] for k in ("task", "init_state", "steps", "phase") if k in r}
            for r in mine if not r["success"]
        ]
        for t in suite["tasks"].values():
            t["success_rate"] = t["successes"] / max(1, t["episodes"])
        suite["tasks"] = dict(sorted(suite["tasks"].items(), key=lambda kv: int(kv[0])))
    return suites
