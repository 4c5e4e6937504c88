"""Episode metrics: settling time, steady-state error, ground-truth shape error, latencies.

The feature error is per point: the RMS over the feature's points of their error norm
(``EpisodeLog.feature_error``), so its values and bands mean the same for 8 or 16 points; its
metric names say so (``feature_point_rms_m`` for 3-d points in metres, ``feature_component_rms``
for a dimensionless vector; ``feature_chamfer_m`` for an unordered cloud). Settling time is when
that error enters its band, max(band_frac e(0), band_min), and stays there (001 Table I's t_s);
steady-state values are means over the last ``window_s`` seconds (001's e-bar). Point features
in metres also report the steady state of the total point error, the norm of the stacked error
(001 Table I's e-bar). Values that do not exist
are None, never NaN. A task's own measures of the final shape (``final_metrics``: 002's
Chamfer and Hausdorff distances, force error) join the top level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import EpisodeLog

# written into every episode's metrics; raised whenever a metric's definition changes, so that
# ``bench --resume`` never mixes episodes measured by two definitions in one table
METRICS_VERSION = 1
PIPELINE_STAGES = ("perception", "feature", "model", "control")
OPTIONAL_PIPELINE_STAGES = ("tracker",)  # in the pipeline of the episodes that have one


@dataclass(frozen=True)
class MetricsConfig:
    """band_frac, band_min: the settling band max(band_frac e(0), band_min), band_min in the
    feature's unit per point; window_s: the steady-state window (s)."""

    band_frac: float = 0.05
    band_min: float = 0.002
    window_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("band_frac", "band_min", "window_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise BadInput(f"metrics.{name} must be a positive number, got {value}")


def feature_error_name(log: EpisodeLog) -> str:
    """The name of the episode's feature error: what is averaged, and its unit."""
    kind = "chamfer" if not log.feature_ordered else "point_rms" if log.feature_point_dim > 1 else "component_rms"
    return f"feature_{kind}" + (f"_{log.feature_unit}" if log.feature_unit else "")


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def settling_time(t: np.ndarray, error: np.ndarray, band: float) -> float | None:
    """The time of the first finite ``error`` (T,) from which every finite one stays <= ``band``
    (a reading, never a tick without one: a bad frame's NaN); None if it never does."""
    finite = np.isfinite(error)
    if not finite.any() or error[finite][-1] > band:
        return None
    read = np.flatnonzero(finite)
    outside = np.flatnonzero(finite & (error > band))
    return float(t[read[read > outside[-1]][0] if len(outside) else read[0]])


def tail_mean(t: np.ndarray, values: np.ndarray, window_s: float) -> float | None:
    """Mean of the finite ``values`` over the last ``window_s`` seconds."""
    if len(t) == 0:
        return None
    tail = values[t >= t[-1] - window_s + 1e-9]
    tail = tail[np.isfinite(tail)]
    return float(tail.mean()) if len(tail) else None


def latency_table(latency_ms: dict[str, np.ndarray]) -> dict[str, dict[str, float | None]]:
    """stage -> {p50, p95} in ms, plus per tick "model+control" = the model's update + the
    controller's command (which asks the model) and "pipeline" = perception (+ tracker, when there
    is one) + feature + model + control."""
    table = {}
    stages = dict(latency_ms)
    if "model" in stages and "control" in stages:
        stages["model+control"] = np.asarray(stages["model"]) + np.asarray(stages["control"])
    if all(k in stages for k in PIPELINE_STAGES):
        stages["pipeline"] = sum(stages[k] for k in (*PIPELINE_STAGES, *OPTIONAL_PIPELINE_STAGES) if k in stages)
    for name, v in stages.items():
        v = np.asarray(v)[np.isfinite(v)]
        table[name] = {
            "p50": _num(np.percentile(v, 50)) if len(v) else None,
            "p95": _num(np.percentile(v, 95)) if len(v) else None,
        }
    return table


def episode_metrics(log: EpisodeLog, dt: float, cfg: MetricsConfig | None = None) -> dict[str, Any]:
    """The metrics.json of one episode. Every row of ``log`` is one instant (state before its
    command), so ``initial_*`` is the start of the servo and ``success_time_s`` the first tick of
    the in-tolerance stretch that lasted to the end."""
    cfg = cfg or MetricsConfig()
    err = log.feature_error
    name = feature_error_name(log)
    finite = err[np.isfinite(err)]
    e0 = float(finite[0]) if len(finite) else math.nan
    band = max(cfg.band_frac * e0, cfg.band_min) if math.isfinite(e0) else cfg.band_min
    success_time = log.info.get("success_time_s")
    counts = event_counts(log.events)
    funnel = {} if log.funnel is None else {"funnel_violations": funnel_violations(log)}
    total = {}
    points3 = log.feature_point_dim == 3 and log.feature_unit == "m" and log.feature_ordered
    if points3 and len(log.t):  # keypoints (001 Table I's e-bar)
        total = {"steady_state_total_point_error_m": _num(tail_mean(log.t, total_point_error(log), cfg.window_s))}
    return {
        "metrics_version": METRICS_VERSION,
        "success": log.failure_reason is None and success_time is not None,
        "failure_reason": log.failure_reason,
        "success_time_s": _num(success_time),
        "settling_time_s": settling_time(log.t, err, band) if len(err) else None,
        "feature_error": name,
        f"settling_band_{name}": _num(band),
        f"initial_{name}": _num(e0),
        f"steady_state_{name}": _num(tail_mean(log.t, err, cfg.window_s)),
        "gt_shape_error_m": _num(tail_mean(log.t, log.gt_error, cfg.window_s)),
        "initial_gt_error_m": _num(log.gt_error[0]) if len(log.gt_error) else None,
        "final_gt_error_m": _num(log.gt_error[-1]) if len(log.gt_error) else None,
        "sim_time_s": float(log.t[-1] + dt) if len(log.t) else 0.0,
        "explore_time_s": _num(log.info.get("explore_time_s")),
        "wall_time_s": _num(log.info.get("wall_time_s")),
        "ticks": len(log.t),
        "zero_command_ticks": int(np.sum(np.all(log.u == 0, axis=1))) if len(log.t) else 0,
        "event_counts": counts,
        "bad_frames": counts.get("bad frame", 0),
        "safety_events": counts.get("safety", 0),
        "latency_ms": latency_table(dict(log.latency_ms)),
        **funnel,
        **total,
        **({"after_success": _finite(log.info["after_success"])} if "after_success" in log.info else {}),
        **_finite(log.info.get("task_metrics", {})),
    }


def _finite(value: Any) -> Any:
    """A task's own measures as metrics: every NaN or infinite number (at any depth of dicts and
    lists) as None (a NaN Chamfer would pass into metrics.json as NaN, a value JSON does not have,
    and drop out of a table's mean unseen); booleans and integers as Python's, text and None as
    they are."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):  # a count stays a count
        return int(value)
    if isinstance(value, str) or value is None:
        return value
    return _num(value)


def total_point_error(log: EpisodeLog) -> np.ndarray:
    """(T,) ||s - s_goal||, the norm of the stacked point error: 001's total keypoint position error
    (sqrt(a) times the per-point RMS of a points), in the feature's unit."""
    return np.linalg.norm(log.s - log.s_goal, axis=1)


def funnel_violations(log: EpisodeLog) -> int:
    """Ticks whose error s - s_goal has a component at or past its funnel bound (001 (22): the
    bounds are strict); ticks without a reading (NaN s) are not counted. 0 without a funnel."""
    if log.funnel is None or len(log.t) == 0:
        return 0
    e = log.s - log.s_goal
    read = np.all(np.isfinite(e), axis=1)
    outside = np.any((e <= log.funnel[:, 0]) | (e >= log.funnel[:, 1]), axis=1)
    return int(np.sum(outside & read))


def event_counts(events: tuple[tuple[float, str], ...] | list[tuple[float, str]]) -> dict[str, int]:
    """How many events of each kind: the text before the first colon or bracket ("bad frame",
    "safety", "zero command", "feature jump", ...)."""
    counts: dict[str, int] = {}
    for _, text in events:
        kind = text.split(":", 1)[0].split(" (", 1)[0].strip()
        counts[kind] = counts.get(kind, 0) + 1
    return counts
