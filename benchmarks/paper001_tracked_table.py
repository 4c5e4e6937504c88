"""docs/benchmarks.md's table of 001's tasks with tracked keypoints, from the episodes' metrics.json.

Reads every ``<task>/<method>/seed<k>/metrics.json`` under the folders given, and from each
folder's results.csv the episodes that raised before writing one (one sweep, or a sweep split
over several runs: a later folder's episode replaces an earlier one of the same task, method and
seed) and prints one markdown row per task and model, in the order of ``--tasks`` and
``--models``: successes, t_s (the feature error's settling time, over the successful episodes that
settled), e-bar (steady-state total keypoint error), the ground-truth error at the end, funnel
violations, the feature's p95 latency (median over the episodes) and the failed seeds; each column
over the episodes that have its value.

    python benchmarks/paper001_tracked_table.py results/bench/001-tracked results/bench/001-tracked-scarf
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from shapeservo.bench.report import method_name, stats
from shapeservo.bench.runner import configuration_failure

HEADER = ("| task | model | success | t_s [s] | e-bar of the tracker's keypoints [mm] | ground-truth error at the end "
          "[mm] | funnel violations [ticks], mean (max) | feature p95 [ms], median over episodes | failed seeds |")


def mean_std(values: list[Any], scale: float = 1.0) -> str:
    s = stats(values)
    if not s["n"]:
        return "- (n=0)"
    text = f"{s['mean'] * scale:.2f} ± {s['std'] * scale:.2f}"
    return text if s["n"] == len(values) else f"{text} (n={s['n']})"


def row(task: str, model: str, episodes: list[dict[str, Any]]) -> str:
    """The markdown row of ``episodes`` (their metrics; a crashed episode's holds no measures):
    each column over the episodes that have its value, "-" where none has."""
    ok = [m for m in episodes if m["success"]]
    t_s = [m.get("settling_time_s") for m in ok]
    gt = [m.get("final_gt_error_m") for m in episodes]
    violations = stats(m.get("funnel_violations") for m in episodes)
    feature_p95 = [m["latency_ms"]["feature"]["p95"] for m in episodes if (m.get("latency_ms") or {}).get("feature")]
    failed = ",".join(str(m["seed"]) for m in sorted(episodes, key=lambda m: m["seed"]) if not m["success"])
    gt_stats = stats(gt)
    worst = f" (max {gt_stats['max'] * 1e3:.1f})" if gt_stats["n"] else ""
    funnel = f"{violations['mean']:.0f} (max {violations['max']:.0f})" if violations["n"] else "-"
    return (f"| {task} | {model} | {len(ok)}/{len(episodes)} | {mean_std(t_s)} "
            f"| {mean_std([m.get('steady_state_total_point_error_m') for m in episodes], 1e3)} "
            f"| {mean_std(gt, 1e3)}{worst} | {funnel} "
            f"| {f'{np.median(feature_p95):.0f}' if feature_p95 else '-'} | {failed or '-'} |")


def episodes_of(folder: Path) -> dict[tuple[str, str, int], dict[str, Any]]:
    """(task, method name, seed) -> metrics of every episode of the sweep in ``folder`` that ran:
    its metrics.json, or for an episode that raised before writing one (results.csv has its row,
    "episode: ..."; failures.txt its traceback) the row's failure alone. An episode whose settings
    could not run (``configuration_failure``) is no result, as in summary.md."""
    found = {}
    for path in sorted(folder.glob("*/*/seed*/metrics.json")):
        metrics = json.loads(path.read_text())
        found[(metrics["task"], method_name(metrics), metrics["seed"])] = metrics
    table = folder / "results.csv"
    if table.exists():
        with open(table, newline="") as fh:
            for r in csv.DictReader(fh):  # an older sweep's other rows may be stale (folders cleared since)
                if (r["failure_reason"] or "").startswith("episode: "):
                    key = (r["task"], method_name(r), int(r["seed"]))
                    found.setdefault(key, {"task": r["task"], "model": r["model"], "seed": int(r["seed"]),
                                           "success": False, "failure_reason": r["failure_reason"]})
    return {key: m for key, m in found.items() if not configuration_failure(m)}  # not run: no result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path)
    parser.add_argument("--tasks", default="sponge-shape-v0,rope-docking-v0,scarf-dressing-v0")
    parser.add_argument("--models", default="fuzzy,broyden,enn")
    args = parser.parse_args()
    episodes: dict[tuple[str, str, int], dict[str, Any]] = {}
    for folder in args.folders:
        episodes.update(episodes_of(folder))
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    methods: dict[tuple[str, str], set[str]] = defaultdict(set)
    for (task, method, _), metrics in episodes.items():
        groups[(task, metrics["model"])].append(metrics)
        methods[(task, metrics["model"])].add(method)
    print(HEADER)
    print("|---" * 9 + "|")
    for task in args.tasks.split(","):
        for model in args.models.split(","):
            if len(methods[(task, model)]) > 1:
                raise SystemExit(f"{task} {model}: the folders hold {sorted(methods[(task, model)])}; "
                                 "a row per model needs one method each")
            if groups.get((task, model)):
                print(row(task, model, groups[(task, model)]))


if __name__ == "__main__":
    main()
