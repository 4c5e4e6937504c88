"""The ``shapeservo`` command: list tasks and methods, run an episode, sweep seeds, time the stages."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import IO, Any

import click

from shapeservo.builder import NO_TRACKER, tracker_name
from shapeservo.errors import ShapeServoError
from shapeservo.extras import require
from shapeservo.offline.commands import dataset, eval_keypoints, eval_models, simulated_only, train
from shapeservo.registry import CONTROLLERS, FEATURES, MODELS, TASKS, TRACKERS, real_task


def _set_option(example: str) -> Any:
    """The --set option, its help showing ``example`` (fields that command reads)."""
    return click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                        help=f"override a config field, e.g. {example}")


_set = _set_option("object.stiffness_scale=0.5 or model.step=0.2")
PERF_TASK = "rope-reshape-v0"  # what perf times when neither --task nor --config names a task
_preset = click.option("--config", "preset", type=click.Path(exists=True, dir_okay=False), default=None,
                       help="a YAML preset of config fields (see configs/); --set overrides it")
_DEFAULT = "the task's paper method"
_feature = click.option("--feature", default=None, help=f"feature name [default: {_DEFAULT}]")
_controller = click.option("--controller", default=None, help=f"controller name [default: {_DEFAULT}]")
_tracker = click.option("--tracker", default=None,
                        help="tracker between perception and feature, e.g. cpd or graph-tsdf [default: none]")


@click.group()
def cli() -> None:
    """Data-driven shape servoing of deformable objects, simulated in MuJoCo."""


cli.add_command(dataset)  # shapeservo dataset collect TASK ... (000 VII-B's offline data)
cli.add_command(eval_models)  # shapeservo eval-models FILE.h5 ... (000 Table I, Fig. 9)
cli.add_command(train)  # shapeservo train keypoints --data DIR --out DIR (001 IV-A)
cli.add_command(eval_keypoints)  # shapeservo eval-keypoints --weights W --data DIR --out DIR


@cli.command()
def tasks() -> None:
    """One line per task."""
    for name in TASKS:
        default = TASKS.factory(name).default_method
        method = "+".join(default[k] for k in ("model", "feature", "controller"))
        click.echo(f"{name:20s} {TASKS.summary(name)} [default: {method}]")


@cli.command()
def methods() -> None:
    """One line per tracker, feature, model and controller."""
    for kind, reg in (("tracker", TRACKERS), ("feature", FEATURES), ("model", MODELS), ("controller", CONTROLLERS)):
        for name in reg:
            click.echo(f"{kind:10s} {name:18s} {reg.summary(name)}")


@cli.command()
@click.argument("task", required=False)
@click.option("--model", default=None, help=f"model name [default: {_DEFAULT}]")
@_feature
@_controller
@_tracker
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--out", default="runs", show_default=True, type=click.Path(path_type=Path))
@click.option("--yes", is_flag=True, help="real devices: do not ask before the robot's first motion")
@click.option("--rerun", is_flag=True, help="also write episode.rrd (needs rerun-sdk)")
@click.option("--record", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="also record the session (every frame, robot state and command) as a ROS 2 bag "
                   "in RECORD/session, metrics.json beside it (shapeservo replay RECORD)")
@_preset
@_set
def run(task: str | None, model: str, feature: str, controller: str, tracker: str | None, seed: int, out: Path,
        yes: bool, rerun: bool, record: Path | None, preset: str | None, overrides: tuple[str, ...]) -> None:
    """Run one episode and write its results folder. TASK may be left to the --config file's
    ``task:`` (a lab file: the loop on real devices, docs/hardware.md)."""
    from shapeservo.bench.runner import configuration_failure, run_dir, run_one
    from shapeservo.builder import Method, resolve
    from shapeservo.offline.files import output_folder
    from shapeservo.recording import SESSION

    if rerun:  # an extra a flag needs is asked for before any folder (run_one asks again)
        require("run --rerun", "rerun")
    if record is not None:
        require("run --record", "rosbags")
    task = _task(task, preset)
    overrides = _with_preset(preset, overrides)
    resolved = resolve(task, Method(model, feature, controller, tracker=tracker_name(tracker)), seed, overrides)
    real = real_task(task)
    if real:  # a lab file that cannot run is refused before the folders and the question, not after them
        check_ready = getattr(TASKS.factory(task), "check_ready", None)
        if check_ready is not None:
            check_ready(resolved.configs["task"])
    output_folder(run_dir(out, resolved), "run --out")  # before the episode, whose results it would lose
    if record is not None:
        output_folder(record, "run --record")
    if real and not yes:
        robot = resolved.configs["task"].robot
        click.confirm(f"{task} moves the {robot.kind} robot at {robot.host} (dry run: {robot.dry_run}) within "
                      f"velocity limits {robot.command_space().velocity_limit.tolist()}; go on?", abort=True)
    metrics = run_one(resolved, out, progress=True, rerun=rerun, record=record)
    if configuration_failure(metrics):  # not an episode's result: the run's settings
        devices = real and str(metrics["failure_reason"]).startswith("build/")
        what = f"{task}: the devices could not be set up" if devices else f"{task} could not be set up"
        raise EpisodeError(f"{what}: {metrics['failure_reason']} (results in {run_dir(out, resolved)})")
    keys = ("success", "failure_reason", "success_time_s", "settling_time_s",
            f"steady_state_{metrics.get('feature_error')}", "gt_shape_error_m")
    click.echo(json.dumps({k: metrics.get(k) for k in keys}))
    recorded = record is not None and (record / SESSION).is_dir()
    click.echo(f"results in {run_dir(out, resolved)}" + (f"; session recorded in {record}" if recorded else ""))


@cli.command()
@click.argument("recording", type=click.Path(exists=True, path_type=Path))
@click.option("--model", default=None, help="model name [default: the recorded one]")
@click.option("--feature", default=None, help="feature name [default: the recorded one]")
@click.option("--tracker", default=None, help="tracker name, none for none [default: the recorded one]")
@click.option("--out", default=None, type=click.Path(file_okay=False, path_type=Path),
              help="[default: replay beside the bag: RECORD/replay for run --record's folder RECORD]")
@_set_option("feature.components=10 or model.step=0.2 (the perception's, tracker's, feature's and model's "
             "fields only)")
def replay(recording: Path, model: str | None, feature: str | None, tracker: str | None, out: Path | None,
           overrides: tuple[str, ...]) -> None:
    """Run perception, tracker, feature and model open loop over a recorded session (the folder
    of ``run --record``, or its bag); write trajectory.npz, replay.json and features.png."""
    from shapeservo.builder import Method
    from shapeservo.offline.files import output_folder
    from shapeservo.recording import SESSION
    from shapeservo.replay import max_abs_difference, summary, write
    from shapeservo.replay import replay as replay_session
    from shapeservo.robots.rosbag import check_bag_path

    require("replay", "rosbags")
    bag = recording / SESSION if (recording / SESSION).is_dir() else recording
    if bag.is_file() and bag.suffix == ".mcap":  # the bag's own file: its folder is the bag
        bag = bag.parent
    check_bag_path(bag)  # then --out, before the replay (and nothing made for a bag that is none)
    out = output_folder(out or (bag.parent / "replay"), "replay --out")
    result = replay_session(bag, Method(model, feature, tracker=tracker), overrides, progress=True)
    folder = write(result, out)
    brief = {k: v for k, v in summary(result).items() if k != "events"}
    live = bag.parent / "trajectory.npz"  # run --record's copy of the live features
    if live.is_file():
        brief["max_abs_diff_to_live_s"] = max_abs_difference(result, live)
    click.echo(json.dumps(brief))
    click.echo(f"replay in {folder}")


@cli.command()
@click.option("--task", "tasks", required=True, help="comma-separated task names")
@click.option("--models", default=None, help=f"comma-separated model names [default: {_DEFAULT}]")
@click.option("--feature", "features", default=None, help=f"comma-separated feature names [default: {_DEFAULT}]")
@click.option("--controller", "controllers", default=None,
              help=f"comma-separated controller names [default: {_DEFAULT}]")
@click.option("--tracker", "trackers", default=None,
              help=f"comma-separated tracker names, {NO_TRACKER} for none (e.g. {NO_TRACKER},graph-tsdf) "
                   "[default: none]")
@click.option("--seeds", default="0-9", show_default=True, help="e.g. 0-9 or 1,3,5")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=1),
              help="episodes at once: pool processes, or the CPUs of the local Ray instance")
@click.option("--backend", default="process", show_default=True,
              help="process (a local process pool) or ray (Ray tasks; pip install 'shapeservo[ray]')")
@click.option("--address", default=None,
              help="the Ray cluster of --backend ray [default: a local instance of --workers CPUs]")
@click.option("--out", default="bench", show_default=True, type=click.Path(path_type=Path))
@click.option("--resume", is_flag=True,
              help="read back the episodes OUT already holds whole with the same configuration; run the rest")
@_preset
@_set
def bench(tasks: str, models: str | None, features: str | None, controllers: str | None, trackers: str | None,
          seeds: str, workers: int, backend: str, address: str | None, out: Path, resume: bool, preset: str | None,
          overrides: tuple[str, ...]) -> None:
    """Episodes over tasks x models x features x controllers x seeds; an unnamed stage is each task's
    paper method. OUT gets results.csv, summary.md, summary.json and a figure per task. Exit code 2
    when an episode's settings could not run (not a result: summary.md lists it as not run)."""
    from shapeservo.bench.report import method_name
    from shapeservo.bench.runner import configuration_failure
    from shapeservo.bench.sweep import parse_names, parse_seeds, plan_methods, run_bench

    for task in parse_names(tasks):  # before the preset's fields are applied to a task it is not for
        _task(task, preset, "--task")
    overrides = _with_preset(preset, overrides)
    seed_list = parse_seeds(seeds)
    plan = plan_methods(*map(parse_names, (tasks, models, features, controllers)), overrides,  # fails fast
                        trackers=[tracker_name(t) for t in parse_names(trackers)])
    for task in parse_names(tasks):
        simulated_only(task, "bench")
    rows = run_bench(plan, seed_list, out, overrides, workers, backend, address, resume)
    click.echo((out / "summary.md").read_text())
    not_run = [r for r in rows if configuration_failure(r)]
    if not_run:  # the sweep's other episodes are in the report; these settings need fixing
        first = not_run[0]
        raise EpisodeError(f"{len(not_run)} of {len(rows)} episodes could not be set up, so they are no results "
                           f"(summary.md lists them under Not run); the first, {first['task']} "
                           f"{method_name(first)} seed {first['seed']}: {first['failure_reason']}")


@cli.command()
@click.option("--task", default=None, help=f"task name [default: the --config file's, else {PERF_TASK}]")
@click.option("--model", default=None, help=f"model name [default: {_DEFAULT}]")
@_feature
@_controller
@_tracker
@click.option("--seed", default=0, show_default=True, type=int)
@_preset
@_set
def perf(task: str | None, model: str, feature: str, controller: str, tracker: str | None, seed: int,
         preset: str | None, overrides: tuple[str, ...]) -> None:
    """Per-stage latency (ms, p50/p95) of a short episode, as JSON (with its failure_reason when it
    failed). An episode that could not be set up, or failed before its first tick, is an error."""
    from shapeservo.bench.runner import configuration_failure, run_one
    from shapeservo.builder import Method, resolve
    from shapeservo.config import preset_task

    if task is None and not (preset and preset_task(preset)):
        task = PERF_TASK
    task = _task(task, preset, "--task")
    simulated_only(task, "perf")
    resolved = resolve(task, Method(model, feature, controller, tracker=tracker_name(tracker)), seed,
                       ("loop.min_time_s=10.0", *_with_preset(preset, overrides)))
    metrics = run_one(resolved, None)
    reason = metrics.get("failure_reason")
    if configuration_failure(metrics):
        raise EpisodeError(f"{task} could not be set up: {reason}")
    if reason and not metrics["ticks"]:  # nothing timed
        raise EpisodeError(f"{task}: the episode failed before its first tick: {reason}", exit_code=1)
    click.echo(json.dumps({"task": task, "method": resolved.method.name, "ticks": metrics["ticks"],
                           "latency_ms": metrics["latency_ms"], **({"failure_reason": reason} if reason else {})},
                          indent=2))


class EpisodeError(click.ClickException):
    """An episode that says the command's settings cannot run (exit code 2, as for any input
    error) or gave nothing to report: one ``error: ...`` line, as ``main`` writes a
    ShapeServoError; a click exception, so click's own runner shows it too."""

    def __init__(self, message: str, exit_code: int = 2) -> None:
        super().__init__(message)
        self.exit_code = exit_code

    def show(self, file: IO[Any] | None = None) -> None:
        click.echo(f"error: {self.format_message()}", file=file, err=True)


def _task(task: str | None, preset: str | None, option: str = "TASK") -> str:
    """TASK, else the one the --config file names; a usage error when both are named and differ
    (``option``: how the command takes the task)."""
    from shapeservo.config import preset_task

    named = preset_task(preset) if preset else None
    if task is None and named is None:
        raise click.UsageError("name a TASK, or a --config file with a task: line (a lab file)")
    if task is not None and named is not None and task != named:
        raise click.UsageError(f"{option} {task} and --config {preset}'s task {named} differ")
    return task or named


@cli.group()
def goal() -> None:
    """Goals on real devices."""


@goal.command("capture")
@click.option("--config", "preset", type=click.Path(exists=True, dir_okay=False), required=True,
              help="the lab file (its camera)")
@click.option("--out", default="goal.npz", show_default=True, type=click.Path(dir_okay=False, path_type=Path))
@_set_option("camera.realsense.fps=15 or camera.kind=rosbag (the lab file's camera)")
def goal_capture(preset: str, out: Path, overrides: tuple[str, ...]) -> None:
    """Capture the goal's frame from the lab's camera into OUT, an .npz (the lab file's goal: names it)."""
    from shapeservo.builder import Method, resolve
    from shapeservo.tasks.lab import capture_goal, save_frame

    if out.suffix != ".npz" or not out.parent.is_dir():
        raise click.UsageError(f"--out {out}: name an .npz file in an existing folder")
    from shapeservo.builder import SECTIONS
    from shapeservo.config import parse_overrides

    task = _task(None, preset)
    if not real_task(task):
        raise click.UsageError(f"--config {preset}: goal capture reads a lab file's camera (task: lab-v0), "
                               f"not {task}'s")
    staged = sorted(parse_overrides(overrides).keys() & set(SECTIONS))  # the lab file's own are for its runs
    if staged:
        raise click.UsageError(f"--set {staged[0]}.*: goal capture reads the lab file's camera (and the arm's "
                               f"pose for a camera on it) and builds no {staged[0]} stage; set it on the run")
    frame = capture_goal(resolve(task, Method(), 0, _with_preset(preset, overrides), explores=False).configs["task"])
    click.echo(f"goal frame ({frame.intrinsics.width}x{frame.intrinsics.height}, stamp {frame.stamp:.3f} s) "
               f"in {save_frame(out, frame)}")


def _with_preset(preset: str | None, overrides: tuple[str, ...]) -> tuple[str, ...]:
    from shapeservo.config import preset_overrides

    return (*(preset_overrides(preset) if preset else ()), *overrides)


def main() -> None:
    try:
        cli(standalone_mode=True)
    except ShapeServoError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except OSError as exc:  # a file or folder the command could not read or write, said without a traceback
        click.echo(f"error: {type(exc).__name__}: {exc}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
