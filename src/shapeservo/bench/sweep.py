"""Sweeps of task x models x seeds on a local process pool: results.csv and summary.md."""

from __future__ import annotations

import csv
import math
import multiprocessing
import re
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from shapeservo.bench.runner import run_one
from shapeservo.builder import Method, resolve
from shapeservo.errors import ConfigError

COLUMNS = (
    "task", "model", "feature", "controller", "seed", "success", "failure_reason", "success_time_s",
    "settling_time_s", "gt_shape_error_m", "final_gt_error_m", "sim_time_s", "wall_time_s", "bad_frames",
    "safety_events", "feature_jumps", "zero_command_ticks", "faults_injected", "within_limits", "max_velocity_ratio",
    "max_separation_m", "pipeline_p95_ms",
)
LIMIT_COLUMNS = ("within_limits", "max_velocity_ratio", "max_separation_m")


def parse_seeds(text: str) -> list[int]:
    """"0-9" -> [0..9]; "1,3,5" -> [1, 3, 5]; "0-2,7" -> [0, 1, 2, 7]. Anything else, an empty or
    descending range included, raises ConfigError."""
    seeds: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if match is None:
            raise ConfigError(f"seeds {text!r}: expected numbers and ranges such as 0-9 or 1,3,5, got {part!r}")
        lo, hi = int(match[1]), int(match[2] if match[2] is not None else match[1])
        if hi < lo:
            raise ConfigError(f"seeds {text!r}: range {part.strip()!r} runs backwards; did you mean {hi}-{lo}?")
        seeds.extend(range(lo, hi + 1))
    return seeds


Job = tuple[str, Method, int, tuple[str, ...], str]


def _episode(job: Job) -> dict[str, Any]:
    """One episode in a worker; an exception that escapes it (a bug) becomes a failed row."""
    task, method, seed, overrides, out = job
    try:
        return run_one(resolve(task, method, seed, overrides), Path(out))
    except Exception as exc:
        return failed_metrics(job, exc)


def failed_metrics(job: Job, exc: BaseException) -> dict[str, Any]:
    """The metrics of an episode that ended in an exception outside the loop's reach."""
    task, method, seed, _, _ = job
    method = method.for_task(task)
    return {"task": task, "model": method.model, "feature": method.feature, "controller": method.controller,
            "seed": seed, "success": False, "failure_reason": f"episode: {type(exc).__name__}: {exc}",
            "traceback": "".join(traceback.format_exception(exc)), "latency_ms": {}}


def row_of(metrics: dict[str, Any]) -> dict[str, Any]:
    """A results.csv row: the COLUMNS, then the feature error under its own name."""
    row = {k: metrics.get(k) for k in COLUMNS if k not in ("pipeline_p95_ms", "feature_jumps", *LIMIT_COLUMNS)}
    row.update({k: (metrics.get("limits") or {}).get(k) for k in LIMIT_COLUMNS})
    row["feature_jumps"] = (metrics.get("event_counts") or {}).get("feature jump", 0)
    row["pipeline_p95_ms"] = metrics["latency_ms"].get("pipeline", {}).get("p95")
    if metrics.get("feature_error"):
        key = f"steady_state_{metrics['feature_error']}"
        row[key] = metrics.get(key)
    return row


def run_jobs(jobs: Sequence[Job], workers: int, episode: Callable[[Job], dict[str, Any]] = _episode,
             desc: str = "bench") -> list[dict[str, Any]]:
    """``episode(job)`` for every job on a spawn process pool, results in job order.

    An episode that raises is a failed result (``_episode`` already turns its exceptions into
    one). A worker that dies breaks the pool for every job in flight; those jobs run again one at
    a time, each in a pool of its own, so only the job that kills its worker is blamed."""
    ctx = multiprocessing.get_context("spawn")  # EGL contexts and MuJoCo do not survive fork
    results: dict[int, dict[str, Any]] = {}
    again: list[int] = []
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx) as pool:
        futures = {pool.submit(episode, job): i for i, job in enumerate(jobs)}
        for f in tqdm(as_completed(futures), total=len(futures), desc=desc, unit="episode"):
            i = futures[f]
            try:
                results[i] = f.result()
            except BrokenProcessPool:
                again.append(i)
            except Exception as exc:
                results[i] = failed_metrics(jobs[i], exc)
    for i in sorted(again):
        with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
            try:
                results[i] = pool.submit(episode, jobs[i]).result()
            except Exception as exc:  # BrokenProcessPool again: this job kills its worker
                results[i] = failed_metrics(jobs[i], exc)
    return [results[i] for i in range(len(jobs))]


def run_sweep(task: str, methods: Sequence[Method], seeds: Sequence[int], out: Path,
              overrides: Sequence[str] = (), workers: int = 2) -> list[dict[str, Any]]:
    """Every (method, seed) episode; rows sorted by method then seed, files written to ``out``
    (results.csv, summary.md, and failures.txt with the traceback of every episode that raised).

    An episode that raises, or a worker that dies, is a failed row with its reason; the sweep goes on."""
    if not seeds:
        raise ConfigError("bench: no seeds to run")
    jobs: list[Job] = [(task, m, s, tuple(overrides), str(out)) for m in methods for s in seeds]
    results = run_jobs(jobs, workers, desc=f"bench {task}")
    out.mkdir(parents=True, exist_ok=True)
    crashed = [m for m in results if "traceback" in m]
    if crashed:
        (out / "failures.txt").write_text("".join(
            f"== {m['model']}+{m['feature']}+{m['controller']} seed {m['seed']}: {m['failure_reason']}\n"
            f"{m['traceback']}\n" for m in crashed))
    rows = sorted((row_of(m) for m in results), key=lambda r: (r["model"], r["feature"], r["controller"], r["seed"]))
    write_csv(rows, out / "results.csv")
    (out / "summary.md").write_text(summary_markdown(rows, task, overrides))
    return rows


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    extra = sorted({k for r in rows for k in r} - set(COLUMNS))
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=[*COLUMNS, *extra])
        writer.writeheader()
        writer.writerows(rows)


def _mean_std(values: Sequence[Any], scale: float = 1.0, digits: int = 2, worst: bool = False) -> str:
    v = np.array([x for x in values if x is not None and math.isfinite(float(x))], dtype=float) * scale
    if len(v) == 0:
        return "n/a"
    text = f"{v.mean():.{digits}f} ± {v.std():.{digits}f}"
    return text + (f" (max {v.max():.{digits}f}, n={len(v)})" if worst else f" (n={len(v)})")


def feature_error_header(key: str) -> tuple[str, float]:
    """Column header and scale for a feature-error metric ``key``, steady_state_feature_<kind>[_<unit>]
    as metrics.feature_error_name builds it; metres are shown in mm."""
    name = key.removeprefix("steady_state_feature_")
    kind = next((k for k in ("point_rms", "component_rms") if name.startswith(k)), None)
    if kind is None:
        return key, 1.0
    unit = name.removeprefix(kind).lstrip("_")
    what = "RMS per point" if kind == "point_rms" else "RMS per component"
    scale, shown = (1e3, "mm") if unit == "m" else (1.0, unit)
    return f"steady-state feature error, {what}" + (f" [{shown}]" if shown else ""), scale


def summary_markdown(rows: Sequence[dict[str, Any]], task: str, overrides: Sequence[str] = ()) -> str:
    """One line per method: success rate, then mean ± std over the episodes where a value exists."""
    lines = [f"# {task}", ""]
    if overrides:
        lines += ["overrides: " + " ".join(f"`{o}`" for o in overrides), ""]
    feature_keys = sorted({k for r in rows for k in r if k.startswith("steady_state_feature_")})
    headers = [feature_error_header(k) for k in feature_keys]
    lines += [
        "| model | feature | controller | success | success time [s] | settling time [s] | "
        + "".join(f"{h} | " for h, _ in headers) + "ground-truth error [mm] | pipeline p95 [ms] |",
        "|---|---|---|---|---|---|" + "---|" * len(headers) + "---|---|",
    ]
    keys = sorted({(r["model"], r["feature"], r["controller"]) for r in rows})
    for key in keys:
        group = [r for r in rows if (r["model"], r["feature"], r["controller"]) == key]
        ok = sum(bool(r["success"]) for r in group)
        feature_cells = "".join(f"{_mean_std([r.get(k) for r in group], scale)} | "
                                for k, (_, scale) in zip(feature_keys, headers))
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {ok}/{len(group)} "
            f"| {_mean_std([r['success_time_s'] for r in group])} "
            f"| {_mean_std([r['settling_time_s'] for r in group])} | {feature_cells}"
            f"{_mean_std([r['gt_shape_error_m'] for r in group], 1e3, worst=True)} "
            f"| {_mean_std([r['pipeline_p95_ms'] for r in group], 1.0, 1)} |"
        )
    failures = [r for r in rows if not r["success"]]
    if failures:
        lines += ["", "Failures: " + ", ".join(f"{r['model']} seed {r['seed']}: {r['failure_reason']}"
                                                 for r in failures)]
    return "\n".join(lines) + "\n"
