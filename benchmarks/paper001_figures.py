"""Paper 001's keypoint figures (V-D, V-E) from a bench folder of keypoint tasks.

Per task, of one seed of the paper's method (fuzzy Jacobian, oracle keypoints, ppc): its keypoint
paths with start, end and desired positions (Figs. 12, 14, 16), its per-axis keypoint errors in
their funnels (Figs. 13, 15, 17; skipped with a message where the episode recorded no funnel, a
controller without one) and its control inputs (Fig. 19); and the total keypoint error of every
method in the folder on one plot, mean over seeds with a min-max band (Figs. 20, 22, 24). Writes
OUT/<task>/{keypoint_paths,funnel_errors,control_inputs,total_error}.png and OUT/index.json.

Usage: python benchmarks/paper001_figures.py results/bench/001 --out results/bench/001-figures \
    [--method fuzzy+keypoints-oracle+ppc] [--seed K] [--tasks sponge-shape-v0,...]
(the folder as ``shapeservo bench --task sponge-shape-v0,rope-docking-v0,scarf-dressing-v0
--models fuzzy,broyden,enn --controller ppc --feature keypoints-oracle --seeds 0-9 --out DIR`` writes
it: results.csv and <task>/<model>+<feature>+<controller>/seed<k>/trajectory.npz).
"""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shapeservo.bench.report import STAGES, method_name
from shapeservo.bench.runner import run_dir
from shapeservo.builder import Method, ResolvedRun
from shapeservo.errors import BadInput
from shapeservo.metrics import total_point_error
from shapeservo.types import EpisodeLog
from shapeservo.viz.keypoint_figures import (
    plot_control_inputs,
    plot_funnel_errors,
    plot_keypoint_paths,
    plot_total_error_comparison,
)

PAPER_METHOD = "fuzzy+keypoints-oracle+ppc"
# 001's figure numbers of each task's figures (Task 1: sponge, 2: rope docking, 3: scarf dressing)
PAPER_FIGURES = {
    "sponge-shape-v0": {"keypoint_paths": 12, "funnel_errors": 13, "total_error": 20},
    "rope-docking-v0": {"keypoint_paths": 14, "funnel_errors": 15, "total_error": 22},
    "scarf-dressing-v0": {"keypoint_paths": 16, "funnel_errors": 17, "control_inputs": 19, "total_error": 24},
}


def load_episode(bench: Path, row: dict[str, str]) -> EpisodeLog | None:
    """The row's episode from its trajectory.npz (its funnel where one was recorded); None where the
    file is missing or holds no tick."""
    run = ResolvedRun(row["task"], Method(*(row[k] for k in STAGES)), int(row["seed"]), {})
    path = run_dir(bench, run) / "trajectory.npz"
    if not path.exists():
        return None
    with np.load(path) as d:
        if not len(d["t"]):
            return None
        return EpisodeLog(t=d["t"], s=d["s"], s_goal=d["s_goal"], q=d["q"], u=d["u"], gt_error=d["gt_error"],
                          latency_ms={}, funnel=d["funnel"] if "funnel" in d else None)


def figure_title(task: str, figure: str, what: str) -> str:
    number = PAPER_FIGURES.get(task, {}).get(figure)
    return f"{task}: {what}" + (f" (001 Fig. {number})" if number else "")


def episode_figures(bench: Path, out: Path, task: str, rows: list[dict[str, str]], method: str,
                    seed: int | None) -> tuple[dict[str, str], list[str], int | None]:
    """The per-episode figures of ``method``'s ``seed`` (its first in the rows when None): the
    files written, the messages of what was skipped, and the seed."""
    seeds = [int(r["seed"]) for r in rows if method_name(r) == method]
    if not seeds:
        return {}, [f"{task}: no episode of {method}; no per-episode figures"], None
    seed = seeds[0] if seed is None else seed
    row = next((r for r in rows if method_name(r) == method and int(r["seed"]) == seed), None)
    log = None if row is None else load_episode(bench, row)
    if log is None:
        return {}, [f"{task}: {method} seed {seed} left no trajectory; no per-episode figures"], seed
    name = f"{method} seed {seed}"
    written, skipped = {}, []
    try:
        written["keypoint_paths"] = plot_keypoint_paths(
            log.t, log.s, log.s_goal, out / "keypoint_paths.png",
            figure_title(task, "keypoint_paths", f"keypoint paths, {name}"))
        if log.funnel is not None:
            written["funnel_errors"] = plot_funnel_errors(
                log.t, log.s, log.s_goal, log.funnel, out / "funnel_errors.png",
                figure_title(task, "funnel_errors", f"keypoint errors in their funnels, {name}"))
        else:
            skipped.append(f"{task}: {name} recorded no funnel (a controller without one); no funnel figure")
        written["control_inputs"] = plot_control_inputs(
            log.t, log.u, out / "control_inputs.png",
            figure_title(task, "control_inputs", f"control inputs, {name}"))
    except BadInput as exc:  # a feature that is not stacked 3-d keypoints
        skipped.append(f"{task}: {name} is not a keypoint episode ({exc}); per-episode figures stopped")
    return {k: str(v) for k, v in written.items()}, skipped, seed


def task_figures(bench: Path, out: Path, task: str, rows: list[dict[str, str]], method: str,
                 seed: int | None) -> dict[str, Any]:
    """Every figure of ``task`` into ``out``; its index entry."""
    out.mkdir(parents=True, exist_ok=True)
    written, skipped, seed = episode_figures(bench, out, task, rows, method, seed)
    curves: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for row in rows:
        log = load_episode(bench, row)
        episodes = curves.setdefault(method_name(row), [])
        if log is not None:
            episodes.append((log.t, total_point_error(log)))
    written["total_error"] = str(plot_total_error_comparison(
        curves, out / "total_error.png", figure_title(task, "total_error", "total keypoint error per method")))
    return {"seed": seed, "files": written, "skipped": skipped,
            "episodes": {m: len(e) for m, e in curves.items()}}


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bench", type=Path, help="bench output folder (results.csv and the episode folders)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the figures and index.json")
    parser.add_argument("--method", default=PAPER_METHOD, help="model+feature+controller of the per-episode figures")
    parser.add_argument("--seed", type=int, default=None, help="its seed (default: its first in results.csv)")
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (default: every task in results.csv)")
    args = parser.parse_args(argv)
    results = args.bench / "results.csv"
    if not results.exists():
        parser.error(f"{results} does not exist: not a `shapeservo bench` output folder")
    with open(results, newline="") as fh:
        rows = list(csv.DictReader(fh))
    tasks = list(dict.fromkeys(r["task"] for r in rows)) if args.tasks is None else args.tasks.split(",")
    index: dict[str, Any] = {"bench": str(args.bench), "method": args.method, "tasks": {}}
    for task in tasks:
        task_rows = [r for r in rows if r["task"] == task]
        entry = (task_figures(args.bench, args.out / task, task, task_rows, args.method, args.seed) if task_rows
                 else {"seed": None, "files": {}, "skipped": [f"{task}: not in {results}"], "episodes": {}})
        index["tasks"][task] = entry
        for message in entry["skipped"]:
            print(f"skip: {message}")
        for path in entry["files"].values():
            print(f"wrote {path}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "index.json").write_text(json.dumps(index, indent=2) + "\n")
    print(f"wrote {args.out / 'index.json'}")


if __name__ == "__main__":
    main()
