"""One episode from names: build the stages (``shapeservo.builder``), run, write the results folder.

Results land in ``OUT/<task>/<method.name>/seed<k>/`` (``<model>+<feature>+<controller>``, with
``+track-<tracker>`` when there is a tracker): metrics.json,
config.yaml (the resolved configuration), events.json (every event of the episode: bad frames,
safety, zero commands, injected faults, tracebacks), errors.png, shape.png (start, goal and reached
ground-truth shapes, when the task has them), funnel.png and keypoints.png (a funnel controller on
keypoints: each error inside its funnel, each keypoint's path), transfer.png (a teach-and-transfer
plan), trajectory.npz, and episode.rrd when rerun is asked for and installed (``RESULT_FILES``,
which a rerun into the folder removes first). metrics.json is written last, atomically: a folder
that has it holds a whole episode, which ``finished`` reads back for ``shapeservo bench --resume``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from shapeservo.builder import ResolvedRun, build
from shapeservo.config import to_dict
from shapeservo.errors import SimulationDiverged, StageFailed
from shapeservo.extras import require
from shapeservo.faults import FaultyTask, with_faults
from shapeservo.loop import Recorder, call_stage, run_episode
from shapeservo.metrics import METRICS_VERSION, episode_metrics
from shapeservo.offline.files import atomic_path
from shapeservo.recording import SESSION, SessionRecorder
from shapeservo.robots.audit import LimitAudit
from shapeservo.types import EpisodeLog


def run_dir(out: Path, run: ResolvedRun) -> Path:
    return Path(out) / run.task / run.method.name / f"seed{run.seed}"


def configuration_failure(metrics: Mapping[str, Any]) -> bool:
    """Whether an episode's metrics say its configuration cannot run, whatever the episode: the
    task could not be built (failure_reason "build/<stage>: ..."; a build that diverged is
    "diverged", a result), a stage was not fitted before the first tick, e.g. a feature without
    its trained weights ("servo/feature: NotFitted: ..."), stages that cannot work together
    ("...: StagesMismatch: ..."), or a setting a stage refused when the episode set it up, such
    as learned keypoints of another task ("setup/feature: ConfigError: ...") or an optional extra
    not installed (MissingExtra). The error is read from the reason's text, "<phase>[/<stage>]:
    <error>: <message>" (``loop._failure_reason``), which is all a metrics.json keeps of it; the
    ticks may be a results.csv row's text. A task that could not be built is counted so whatever
    the error (its goal unreachable for the seed, a bug in it): the method never ran."""
    reason = metrics.get("failure_reason")
    if not reason:
        return False
    if reason.startswith("build/"):
        return True
    error = reason.partition(": ")[2].partition(": ")[0]
    settings = ("StagesMismatch", "ConfigError", "MissingExtra")
    return error in settings or (error == "NotFitted" and not int(float(metrics.get("ticks") or 0)))


def _as_recorded(current: Any, saved: Any, default: Any) -> Any:
    """``current`` (plain data of a resolved config) without the keys that ``saved`` lacks where
    they hold their ``default``: fields added since ``saved`` was written, whose defaults keep what
    the code before them did (the convention for adding one)."""
    if not (isinstance(current, dict) and isinstance(saved, dict)):
        return current
    default = default if isinstance(default, dict) else {}
    return {k: _as_recorded(v, saved.get(k), default.get(k)) for k, v in current.items()
            if k in saved or k not in default or default[k] != v}


def finished(out: Path, run: ResolvedRun) -> dict[str, Any] | None:
    """The metrics of ``run``'s episode that ``out`` already holds: its metrics.json, when its
    config.yaml is ``run``'s resolved configuration (``ResolvedRun.as_dict``, seed included; a
    field the file lacks matches while ``run`` holds its default: one added since, see
    :func:`_as_recorded`). None when either file, events.json or trajectory.npz is missing or does
    not read, or the folder holds another configuration, another episode's metrics or metrics of
    another ``METRICS_VERSION`` (of other definitions, or older than it). Otherwise the code that ran
    it is not compared: an episode of the same configuration run by other code is read back as it
    is."""
    folder = run_dir(out, run)
    try:
        config = yaml.safe_load((folder / "config.yaml").read_text())
        metrics = json.loads((folder / "metrics.json").read_text())
        json.loads((folder / "events.json").read_text())
        with np.load(folder / "trajectory.npz") as trajectory:  # older code wrote metrics.json first
            curves = {"t", "gt_error"} <= set(trajectory.files) and len(trajectory["t"]) == len(trajectory["gt_error"])
    except (OSError, ValueError, yaml.YAMLError, zipfile.BadZipFile):  # missing, or half a file
        return None
    if not curves:
        return None
    current = yaml.safe_load(yaml.safe_dump(run.as_dict(), sort_keys=False))
    defaults = yaml.safe_load(yaml.safe_dump({k: to_dict(type(v)()) for k, v in run.configs.items()}))
    saved = config.get("config") if isinstance(config, dict) else None
    if isinstance(saved, dict):  # inside each stage's section only: a section missing is another run
        current["config"] = {part: _as_recorded(section, saved.get(part), defaults[part])
                             for part, section in current["config"].items()}
    if config != current or not isinstance(metrics, dict) or metrics.get("metrics_version") != METRICS_VERSION:
        return None  # another configuration, or metrics of other definitions (metrics.METRICS_VERSION)
    method = run.method
    named = (run.task, method.model, method.feature, method.controller, method.tracker, run.seed)
    if tuple(metrics.get(k) for k in ("task", "model", "feature", "controller", "tracker", "seed")) != named:
        return None  # another episode's metrics (a folder copied or edited by hand)
    return metrics


def run_one(run: ResolvedRun, out: Path | None, progress: bool = False, rerun: bool = False,
            record: Path | None = None) -> dict[str, Any]:
    """Build, run and (when ``out`` is given) write one episode; returns its metrics. ``record``:
    a folder that gets the session's bag (``record``/session, ``recording.py``) and copies of
    metrics.json and (with ``out``) trajectory.npz beside it.

    A task that cannot be built (its goal unreachable, its physics diverging, a bug in it) is a
    recorded failure with its reason, as a failing episode is, so a sweep goes on past it (a
    summary lists it as not run, ``configuration_failure``, but for a divergence, a result).
    MissingExtra before any work when ``rerun`` or ``record`` needs a library not installed."""
    if rerun:
        require("--rerun", "rerun")
    if record is not None:
        require("--record", "rosbags")
    c = run.configs
    feature = build(run, "feature")
    wall0 = time.perf_counter()
    try:
        built = call_stage("task", build, run, "task")
    except StageFailed as exc:
        reason = "diverged" if isinstance(exc.error, SimulationDiverged) else f"build/{exc}"
        events = [(0.0, f"build: {exc}"), (0.0, f"traceback:\n{exc.traceback}")]
        recorder = Recorder(feature.dim, 0, feature.point_dim, feature.unit, getattr(feature, "ordered", True))
        log = recorder.log(np.zeros(feature.dim), events, reason,
                           {"success_time_s": None, "wall_time_s": time.perf_counter() - wall0})
        return _finish(run, log, out, None, None, rerun)
    audit = built.robot = LimitAudit(built.robot)  # below Safety: measures what reaches the robot
    recorder = tracker = None
    try:
        if record is not None:
            record.mkdir(parents=True, exist_ok=True)
            recorder = SessionRecorder(record / SESSION, run.as_dict(), built.object_info, built.goal,
                                       built.robot.command_space.labels)
        task = with_faults(built, c["faults"])
        model = build(run, "model")
        tracker = build(run, "tracker")
        log = run_episode(
            task,
            build(run, "perception"),
            feature,
            model,
            build(run, "controller"),
            dataclasses.replace(c["loop"], progress=progress),
            faults=task if isinstance(task, FaultyTask) else None,
            tracker=tracker,
            observer=recorder,
        )
        limits = audit.report()  # before the reset below restores the task's limits
        shapes = _start_and_reached(built)
    finally:
        built.close()
        if recorder is not None:
            recorder.close()
        if tracker is not None and hasattr(tracker, "close"):  # graph-tsdf's worker process ends with the run
            tracker.close()
    injected = task.injected if isinstance(task, FaultyTask) else []
    plan = getattr(model, "last", None)  # a teach-and-transfer plan: 002's figures of it
    transfer = None if plan is None else (plan, model.entries)
    metrics = _finish(run, log, out, task.success.tolerance, task.goal.vertices, rerun, injected, limits, shapes,
                      transfer)
    if record is not None:
        keep_beside_recording(record, metrics, None if out is None else run_dir(out, run))
    return metrics


def keep_beside_recording(record: Path, metrics: dict[str, Any], results: Path | None) -> None:
    """``run --record``'s copies beside its bag in ``record``: the episode's metrics.json and, from
    its ``results`` folder (None: none written), the live trajectory.npz, which ``shapeservo
    replay`` compares its own features with. Nothing where ``record`` is the results folder
    itself: both are there already."""
    if results is not None and results.resolve() == record.resolve():
        return
    (record / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if results is not None:
        shutil.copyfile(results / "trajectory.npz", record / "trajectory.npz")


def _start_and_reached(task: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(start, reached) ground-truth vertices (V, 3) after an episode (the task is reset to read the
    start), or None where the task has no ground truth or cannot give it now."""
    try:
        reached = task.ground_truth()
        task.reset()
        start = task.ground_truth()
    except Exception:  # a diverged or broken world: the episode's failure is already recorded
        return None
    if reached is None or start is None or not (np.isfinite(reached).all() and np.isfinite(start).all()):
        return None
    return np.asarray(start), np.asarray(reached)


def _finish(run: ResolvedRun, log: EpisodeLog, out: Path | None, tolerance: float | None,
            goal_vertices: np.ndarray | None, rerun: bool,
            injected: list[tuple[float, str]] | None = None, limits: dict[str, Any] | None = None,
            shapes: tuple[np.ndarray, np.ndarray] | None = None,
            transfer: tuple[Any, list[Any]] | None = None) -> dict[str, Any]:
    metrics = episode_metrics(log, 1.0 / run.configs["loop"].rate_hz, run.configs["metrics"])
    metrics["limits"] = limits
    metrics.update(task=run.task, model=run.method.model, feature=run.method.feature,
                   controller=run.method.controller, tracker=run.method.tracker, seed=run.seed,
                   faults_injected=len(injected or []))
    if out is not None:
        write_results(run_dir(out, run), run, log, metrics, tolerance, goal_vertices, rerun, injected or [], shapes,
                      transfer)
    return metrics


# every file write_results may write into an episode's folder, metrics.json first: all are removed
# before an episode's results are written, so the folder holds only the latest episode's
RESULT_FILES = ("metrics.json", "events.json", "config.yaml", "errors.png", "shape.png", "funnel.png",
                "keypoints.png", "transfer.png", "trajectory.npz", "episode.rrd")


def clear_results(folder: Path) -> None:
    """Remove an episode's ``RESULT_FILES`` from ``folder``, metrics.json first (it marks the folder
    whole): before an episode runs into it, so an episode that ends in an exception before it
    writes its own leaves no earlier episode's files behind to be read as its own."""
    for name in RESULT_FILES:
        (folder / name).unlink(missing_ok=True)


def write_results(folder: Path, run: ResolvedRun, log: EpisodeLog, metrics: dict[str, Any],
                  tolerance: float | None, goal_vertices: np.ndarray | None, rerun: bool,
                  injected: list[tuple[float, str]], shapes: tuple[np.ndarray, np.ndarray] | None = None,
                  transfer: tuple[Any, list[Any]] | None = None) -> None:
    """``folder``'s files of one episode (``RESULT_FILES``; an earlier episode's are removed first,
    its metrics.json before all: it would mark the folder whole). ``transfer``: a teach-and-transfer
    plan and the taught entries it chose from, drawn as transfer.png."""
    from shapeservo.viz.figures import plot_errors, plot_shapes

    folder.mkdir(parents=True, exist_ok=True)
    clear_results(folder)
    events = {"events": [{"t": _finite(t), "text": text} for t, text in log.events],
              "faults_injected": [{"t": _finite(t), "text": text} for t, text in injected]}
    (folder / "events.json").write_text(json.dumps(events, indent=1) + "\n")
    (folder / "config.yaml").write_text(yaml.safe_dump(run.as_dict(), sort_keys=False))
    title = f"{run.task} {run.method.name} seed {run.seed}"
    plot_errors(log, folder / "errors.png", title=title, tolerance=tolerance)
    if shapes is not None and goal_vertices is not None and shapes[0].shape == goal_vertices.shape:
        plot_shapes(shapes[0], goal_vertices, shapes[1], folder / "shape.png", title, tolerance)
    if log.funnel is not None and log.feature_point_dim == 3 and len(log.t):
        from shapeservo.viz.keypoint_figures import plot_funnel_errors, plot_keypoint_paths

        plot_funnel_errors(log.t, log.s, log.s_goal, log.funnel, folder / "funnel.png", title)
        plot_keypoint_paths(log.t, log.s, log.s_goal, folder / "keypoints.png", title)
    if transfer is not None and len(log.t):
        from shapeservo.viz.transfer_figures import plot_transfer

        plot_transfer(transfer[0], transfer[1], log.s[-1].reshape(-1, 3), folder / "transfer.png", title)
    np.savez_compressed(
        folder / "trajectory.npz",
        t=log.t, s=log.s, s_goal=log.s_goal, q=log.q, u=log.u, gt_error=log.gt_error,
        gt_axis_error=log.gt_axis_error,
        goal_vertices=np.zeros((0, 3)) if goal_vertices is None else goal_vertices,
        **({} if log.funnel is None else {"funnel": log.funnel}),
        **{f"latency_{k}": v for k, v in log.latency_ms.items()},
    )
    if rerun:
        from shapeservo.viz.rerun_log import log_episode

        log_episode(log, folder / "episode.rrd", name=f"{run.task}/{run.method.name}/seed{run.seed}")
    with atomic_path(folder / "metrics.json") as tmp:  # last: the folder is whole once it is there
        tmp.write_text(json.dumps(metrics, indent=2) + "\n")


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
