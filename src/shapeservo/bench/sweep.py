"""Sweeps of task x models x seeds on a local process pool: results.csv and summary.md."""

from __future__ import annotations

import csv
import math
import multiprocessing
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from shapeservo.bench.runner import Method, resolve, run_one

COLUMNS = (
    "task", "model", "feature", "controller", "seed", "success", "failure_reason", "settling_time_s",
    "steady_state_error_m", "gt_shape_error_m", "sim_time_s", "wall_time_s", "pipeline_p95_ms",
)


def parse_seeds(text: str) -> list[int]:
    """"0-9" -> [0..9]; "1,3,5" -> [1, 3, 5]; "0-2,7" -> [0, 1, 2, 7]."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return seeds


def _episode(args: tuple[str, Method, int, tuple[str, ...], str]) -> dict[str, Any]:
    task, method, seed, overrides, out = args
    return run_one(resolve(task, method, seed, overrides), Path(out))


def row_of(metrics: dict[str, Any]) -> dict[str, Any]:
    row = {k: metrics.get(k) for k in COLUMNS if k != "pipeline_p95_ms"}
    row["pipeline_p95_ms"] = metrics["latency_ms"].get("pipeline", {}).get("p95")
    return row


def run_sweep(task: str, methods: Sequence[Method], seeds: Sequence[int], out: Path,
              overrides: Sequence[str] = (), workers: int = 2) -> list[dict[str, Any]]:
    """Every (method, seed) episode; rows sorted by method then seed, files written to ``out``."""
    jobs = [(task, m, s, tuple(overrides), str(out)) for m in methods for s in seeds]
    rows: list[dict[str, Any]] = []
    ctx = multiprocessing.get_context("spawn")  # EGL contexts and MuJoCo do not survive fork
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx) as pool:
        futures = [pool.submit(_episode, j) for j in jobs]
        for f in tqdm(as_completed(futures), total=len(futures), desc=f"bench {task}", unit="episode"):
            rows.append(row_of(f.result()))
    rows.sort(key=lambda r: (r["model"], r["feature"], r["controller"], r["seed"]))
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "results.csv")
    (out / "summary.md").write_text(summary_markdown(rows, task, overrides))
    return rows


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def _mean_std(values: Sequence[Any], scale: float = 1.0, digits: int = 2) -> str:
    v = np.array([x for x in values if x is not None and math.isfinite(x)], dtype=float) * scale
    if len(v) == 0:
        return "n/a"
    return f"{v.mean():.{digits}f} ± {v.std():.{digits}f} (n={len(v)})"


def summary_markdown(rows: Sequence[dict[str, Any]], task: str, overrides: Sequence[str] = ()) -> str:
    """One line per method: success rate, then mean ± std over the episodes where a value exists."""
    lines = [f"# {task}", ""]
    if overrides:
        lines += ["overrides: " + " ".join(f"`{o}`" for o in overrides), ""]
    lines += [
        "| model | feature | controller | success | settling time [s] | steady-state feature error [mm] "
        "| ground-truth error [mm] | pipeline p95 [ms] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(r["model"], r["feature"], r["controller"]) for r in rows})
    for key in keys:
        group = [r for r in rows if (r["model"], r["feature"], r["controller"]) == key]
        ok = sum(bool(r["success"]) for r in group)
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {ok}/{len(group)} "
            f"| {_mean_std([r['settling_time_s'] for r in group])} "
            f"| {_mean_std([r['steady_state_error_m'] for r in group], 1e3)} "
            f"| {_mean_std([r['gt_shape_error_m'] for r in group], 1e3)} "
            f"| {_mean_std([r['pipeline_p95_ms'] for r in group], 1.0, 1)} |"
        )
    failures = [r for r in rows if not r["success"]]
    if failures:
        lines += ["", "Failures: " + ", ".join(f"{r['model']} seed {r['seed']}: {r['failure_reason']}"
                                                 for r in failures)]
    return "\n".join(lines) + "\n"
