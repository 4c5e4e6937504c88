"""The report folder of a sweep: results.csv (one row per episode), summary.md and summary.json
(one table per task, the same numbers), and per task a figure of the ground-truth error.

The summary is computed from the episode rows alone (each row is the episode's metrics.json as
``row_of`` flattens it). Mean ± std is over the finite values, with the population std (ddof=0:
1.0 and 3.0 give 2.0 ± 1.0). Success and settling times are over the successful episodes only;
errors and latency over every episode that reported them; a failed episode counts in k/n and in
the number of seeds. An episode whose settings could not run (``runner.configuration_failure``)
is no result: it is listed as not run and counted nowhere else. summary.json holds the values
unrounded in the metrics' own units (m, s, ms); summary.md shows them rounded, lengths in mm.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from shapeservo.bench.runner import configuration_failure, run_dir
from shapeservo.builder import Method, ResolvedRun

COLUMNS = (
    "task", "model", "feature", "controller", "tracker", "seed", "success", "failure_reason", "success_time_s",
    "settling_time_s", "gt_shape_error_m", "final_gt_error_m", "sim_time_s", "ticks", "wall_time_s", "bad_frames",
    "safety_events", "feature_jumps", "zero_command_ticks", "faults_injected", "within_limits", "max_velocity_ratio",
    "max_separation_m", "pipeline_p95_ms",
)
LIMIT_COLUMNS = ("within_limits", "max_velocity_ratio", "max_separation_m")
TOTAL_ERROR = "steady_state_total_point_error_m"  # point features only
SHAPE_002 = ("chamfer_m", "hausdorff_m", "chamfer_untouched_m", "force_error_n", "support_imprint_m")  # dough
OPTIONAL = (TOTAL_ERROR, "funnel_violations", *SHAPE_002)  # in the rows (and the tables) of the episodes that have them
STAGES = ("model", "feature", "controller", "tracker")
FOOTNOTE = ("Mean ± std (population std, ddof=0) with the number of values n. Times are over the successful "
            "episodes only; errors and latency over every episode that reported them. Failed episodes count in "
            "success k/n and in seeds, never in the times. An episode whose settings could not run (a stage or "
            "the task that could not be built, an extra not installed) is not a result: it is listed under Not run "
            "and counted nowhere else.")
FIGURE_NOTE = ("Ground-truth error against servo time: the mean over seeds, the band their min to max; an "
               "episode that stopped early (its success held) keeps its last value.")


def row_of(metrics: dict[str, Any]) -> dict[str, Any]:
    """A results.csv row: the COLUMNS, then the feature error under its own name."""
    row = {k: metrics.get(k) for k in COLUMNS if k not in ("pipeline_p95_ms", "feature_jumps", *LIMIT_COLUMNS)}
    row.update({k: (metrics.get("limits") or {}).get(k) for k in LIMIT_COLUMNS})
    row["feature_jumps"] = (metrics.get("event_counts") or {}).get("feature jump", 0)
    row["pipeline_p95_ms"] = metrics["latency_ms"].get("pipeline", {}).get("p95")
    if metrics.get("feature_error"):
        key = f"steady_state_{metrics['feature_error']}"
        row[key] = metrics.get(key)
    row.update({k: metrics[k] for k in OPTIONAL if k in metrics})
    return row


TEXT_COLUMNS = ("task", "model", "feature", "controller", "tracker", "failure_reason")


def readable(metrics: Any) -> bool:
    """Whether ``metrics`` (an episode's metrics.json, read back) gives a report row: a dict whose
    latency is a dict of dicts, whose text columns are text (or None) and every other column a
    number, a bool or None, as ``runner`` writes them."""
    try:
        row = row_of(metrics)
        latency = metrics["latency_ms"]
    except (KeyError, TypeError, AttributeError):
        return False
    if not (isinstance(latency, dict) and all(isinstance(v, dict) for v in latency.values())):
        return False
    text, number = (str, type(None)), (int, float, type(None))  # a bool is an int
    return all(isinstance(v, text if k in TEXT_COLUMNS else number) for k, v in row.items())


def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    extra = sorted({k for r in rows for k in r} - set(COLUMNS))
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=[*COLUMNS, *extra])
        writer.writeheader()
        writer.writerows(rows)


def stats(values: Iterable[Any]) -> dict[str, float | int | None]:
    """mean, std (population, ddof=0), max and n of the finite values; None for the three when n = 0."""
    v = np.array([x for x in values if x is not None and math.isfinite(float(x))], dtype=float)
    if len(v) == 0:
        return {"mean": None, "std": None, "max": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "max": float(v.max()), "n": len(v)}


def method_of(row: dict[str, Any]) -> Method:
    """The Method of a row or a summary entry (a row read back from results.csv has "" for no tracker)."""
    return Method(row["model"], row["feature"], row["controller"], tracker=row.get("tracker") or None)


def method_name(row: dict[str, Any]) -> str:
    return method_of(row).name


def summarize(rows: Sequence[dict[str, Any]], overrides: Sequence[str] = ()) -> dict[str, Any]:
    """summary.json: per task (in the rows' order) its feature-error metrics and one entry per
    method (in the rows' order) with its episode and success counts and the ``stats`` of each metric,
    over the episodes that ran; those whose settings could not run (``configuration_failure``) are
    its ``not_run`` alone."""
    tasks: dict[str, Any] = {}
    for task in dict.fromkeys(r["task"] for r in rows):
        task_rows = [r for r in rows if r["task"] == task]
        feature_keys = sorted({k for r in task_rows for k in r if k.startswith("steady_state_feature_")})
        optional = [k for k in OPTIONAL if any(k in r for r in task_rows)]
        methods = []
        for name in dict.fromkeys(map(method_name, task_rows)):
            together = [r for r in task_rows if method_name(r) == name]
            group = [r for r in together if not configuration_failure(r)]
            ok = [r for r in group if r["success"]]
            methods.append({
                **{k: together[0].get(k) for k in STAGES},
                "seeds": [r["seed"] for r in group],
                "episodes": len(group),
                "successes": len(ok),
                "success_time_s": stats(r["success_time_s"] for r in ok),
                "settling_time_s": stats(r["settling_time_s"] for r in ok),
                **{k: stats(r.get(k) for r in group) for k in feature_keys},
                "gt_shape_error_m": stats(r["gt_shape_error_m"] for r in group),
                "pipeline_p95_ms": stats(r["pipeline_p95_ms"] for r in group),
                **{k: stats(r.get(k) for r in group) for k in optional},
                "failures": [{"seed": r["seed"], "reason": r["failure_reason"]} for r in group if not r["success"]],
                "not_run": [{"seed": r["seed"], "reason": r["failure_reason"]} for r in together
                            if configuration_failure(r)],
            })
        tasks[task] = {"feature_errors": feature_keys, "optional": optional, "methods": methods}
    return {"std": "population (ddof=0)", "overrides": list(overrides), "tasks": tasks}


def feature_error_header(key: str) -> tuple[str, float]:
    """Column header and scale for a feature-error metric ``key``, steady_state_feature_<kind>[_<unit>]
    as metrics.feature_error_name builds it; metres are shown in mm."""
    name = key.removeprefix("steady_state_feature_")
    kind = next((k for k in ("point_rms", "component_rms", "chamfer") if name.startswith(k)), None)
    if kind is None:
        return key, 1.0
    unit = name.removeprefix(kind).lstrip("_")
    what = {"point_rms": "RMS per point", "component_rms": "RMS per component", "chamfer": "Chamfer distance"}[kind]
    scale, shown = (1e3, "mm") if unit == "m" else (1.0, unit)
    return f"steady-state feature error, {what}" + (f" [{shown}]" if shown else ""), scale


def cell(s: dict[str, Any], scale: float = 1.0, digits: int = 2, worst: bool = False) -> str:
    """'mean ± std (n=k)' of a ``stats`` entry, times ``scale``; with its max when ``worst``."""
    if not s["n"]:
        return "n/a"
    text = f"{s['mean'] * scale:.{digits}f} ± {s['std'] * scale:.{digits}f}"
    return text + (f" (max {s['max'] * scale:.{digits}f}, n={s['n']})" if worst else f" (n={s['n']})")


def figure_name(task: str) -> str:
    return f"gt_error_{task}.png"


def summary_markdown(summary: dict[str, Any]) -> str:
    """summary.md from ``summarize``'s result: one table per task, a line per method."""
    lines = ["# shapeservo bench", ""]
    if summary["overrides"]:
        lines += ["overrides: " + " ".join(f"`{o}`" for o in summary["overrides"]), ""]
    for task, entry in summary["tasks"].items():
        headers = [feature_error_header(k) for k in entry["feature_errors"]]
        optional = entry.get("optional", [])
        lines += [
            f"## {task}", "",
            "| model | feature | controller | success | success time [s] | settling time [s] | "
            + "".join(f"{h} | " for h, _ in headers)
            + "steady-state ground-truth shape error [mm] | pipeline p95 [ms] | "
            + "".join(f"{OPTIONAL_HEADERS[k][0]} | " for k in optional) + "seeds |",
            "|---|---|---|---|---|---|" + "---|" * len(headers) + "---|---|" + "---|" * len(optional) + "---|",
        ]
        for m in entry["methods"]:
            features = "".join(f"{cell(m[k], scale)} | " for k, (_, scale) in zip(entry["feature_errors"], headers))
            extra = "".join(f"{optional_cell(k, m[k])} | " for k in optional)
            success = f"{m['successes']}/{m['episodes']}" if m["episodes"] else "not run"
            lines.append(
                f"| {m['model']} | {feature_cell(m)} | {m['controller']} | {success} "
                f"| {cell(m['success_time_s'])} | {cell(m['settling_time_s'])} | {features}"
                f"{cell(m['gt_shape_error_m'], 1e3, worst=True)} | {cell(m['pipeline_p95_ms'], digits=1)} "
                f"| {extra}{len(m['seeds'])} |")
        lines += ["", FOOTNOTE]
        failures = [f"{method_name(m)} seed {f['seed']}: {f['reason']}"
                    for m in entry["methods"] for f in m["failures"]]
        if failures:
            lines += ["", "Failures: " + ", ".join(failures)]
        not_run = [f"{method_name(m)} seed {f['seed']}: {f['reason']}"
                   for m in entry["methods"] for f in m["not_run"]]
        if not_run:
            lines += ["", "Not run (settings that could not run, not results): " + ", ".join(not_run)]
        lines += ["", f"![ground-truth error of every method]({figure_name(task)})", "", FIGURE_NOTE, ""]
    return "\n".join(lines + table_i_markdown(summary))


def feature_cell(entry: dict[str, Any]) -> str:
    """The feature, and the tracker whose clouds it reads when there is one."""
    tracker = entry.get("tracker")
    return entry["feature"] if not tracker else f"{entry['feature']} (tracker {tracker})"


OPTIONAL_HEADERS = {TOTAL_ERROR: ("steady-state total point error [mm]", 1e3),  # 001's e-bar for keypoints
                    "funnel_violations": ("funnel violations [ticks]", 1.0),
                    "chamfer_m": ("Chamfer, achieved to desired [mm]", 1e3),
                    "hausdorff_m": ("Hausdorff, achieved to desired [mm]", 1e3),
                    "chamfer_untouched_m": ("Chamfer, untouched to desired [mm]", 1e3),
                    "force_error_n": ("force error [N]", 1.0),
                    "support_imprint_m": ("supporting fingers' imprint [mm]", 1e3)}


def optional_cell(key: str, s: dict[str, Any]) -> str:
    """The cell of an OPTIONAL metric: the total error in mm; violations as mean and their max."""
    scale = OPTIONAL_HEADERS[key][1]
    return cell(s, scale, digits=0, worst=True) if key == "funnel_violations" else cell(s, scale)


def table_i_markdown(summary: dict[str, Any]) -> list[str]:
    """001 Table I's shape for the tasks whose features are points (ordered, in m: keypoints, and
    also a rope's curve points or the vertices): a row per method, per task its settling time t_s
    (successful episodes) and steady-state total point error e-bar (all episodes; 001's total
    keypoint error where the points are keypoints); no lines when no task has points."""
    tasks = {t: e for t, e in summary["tasks"].items() if TOTAL_ERROR in e.get("optional", [])}
    if not tasks:
        return []
    rows: dict[str, dict[str, Any]] = {}
    for task, entry in tasks.items():
        for m in entry["methods"]:
            rows.setdefault(method_name(m), {})[task] = m
    lines = ["## t_s and e-bar across tasks (001 Table I's shape)", "",
             "| method | " + "".join(f"{t}: t_s [s] | {t}: e-bar [mm] | " for t in tasks),
             "|---|" + "---|---|" * len(tasks)]
    for name, per_task in rows.items():
        cells = "".join(f"{cell(m['settling_time_s'])} | {cell(m[TOTAL_ERROR], 1e3)} | " if m else "n/a | n/a | "
                        for m in (per_task.get(t) for t in tasks))
        lines.append(f"| {name} | {cells}")
    return [*lines, "", "t_s over the successful episodes, e-bar (the norm of the stacked point error over "
            "the last seconds: 001's total keypoint error where the feature's points are keypoints) over all; "
            "mean ± std (n).", ""]


def error_curves(rows: Sequence[dict[str, Any]], out: Path, task: str) -> dict[str, list[tuple[np.ndarray, ...]]]:
    """method -> (t, gt_error) of each of its episodes of ``task`` that ran (not a
    ``configuration_failure``) and left a non-empty trajectory.npz."""
    curves: dict[str, list[tuple[np.ndarray, ...]]] = {}
    for r in rows:
        if r["task"] != task or configuration_failure(r):  # not run: no result to draw
            continue
        run = ResolvedRun(task, method_of(r), r["seed"], {})
        path = run_dir(out, run) / "trajectory.npz"
        episodes = curves.setdefault(method_name(r), [])
        if path.exists():
            with np.load(path) as data:
                if len(data["t"]):
                    episodes.append((data["t"], data["gt_error"]))
    return curves


def write_report(rows: Sequence[dict[str, Any]], out: Path, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """results.csv, summary.json, summary.md and a figure per task into ``out``; returns the summary."""
    from shapeservo.viz.bench_figures import plot_error_bands

    write_csv(rows, out / "results.csv")
    summary = summarize(rows, overrides)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "summary.md").write_text(summary_markdown(summary))
    for task in summary["tasks"]:
        plot_error_bands(error_curves(rows, out, task), out / figure_name(task), title=task)
    return summary
