"""The shapeservo command: listings, typed errors, and a tiny bench end to end."""

import contextlib
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from shapeservo.bench.sweep import parse_seeds
from shapeservo.cli import cli
from tests.conftest import SMALL_SIM


def test_listings():
    runner = CliRunner()
    assert "rope-reshape-v0" in runner.invoke(cli, ["tasks"]).output
    assert "[default: broyden+rope-curve+gain-servo]" in runner.invoke(cli, ["tasks"]).output
    out = runner.invoke(cli, ["methods"]).output
    for name in ("rope-curve", "oracle-vertices", "broyden", "linear", "gain-servo", "cpd"):
        assert name in out


def cli_error(args: list[str], capsys, monkeypatch) -> str:
    """The stderr of ``shapeservo ARGS`` run in this process (as its console script runs it), which
    must exit with code 2 and a one-line "error:" message, no traceback."""
    from shapeservo.cli import main

    monkeypatch.setattr(sys, "argv", ["shapeservo", *args])
    with pytest.raises(SystemExit) as stop:
        main()
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.startswith("error:") and "Traceback" not in err, (args, err[-500:])
    return err


def test_unknown_names_and_bad_overrides_are_clear_errors(capsys, monkeypatch):
    assert "did you mean 'broyden'" in cli_error(["run", "rope-reshape-v0", "--model", "brodyen"], capsys, monkeypatch)
    cli_error(["run", "rope-reshape-v0", "--set", "object.stifness=1"], capsys, monkeypatch)
    # and once as its own process, through python -m
    proc = subprocess.run([sys.executable, "-m", "shapeservo.cli", "run", "rope-reshape-v0", "--model", "brodyen"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("error:") and "did you mean 'broyden'" in proc.stderr


def test_import_stays_light():
    code = "import shapeservo, sys; print([m for m in ('mujoco', 'open3d', 'torch') if m in sys.modules])"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "[]"


def test_parse_seeds():
    from shapeservo.errors import ConfigError

    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]
    for bad in ("0..9", "9-0", "", "a", "1,,2", "-3", "1,1", "0-3,2"):  # a seed twice: two episodes, one folder
        with pytest.raises(ConfigError):
            parse_seeds(bad)


def test_bad_seeds_and_stage_configs_are_clear_errors_on_the_command_line(capsys, monkeypatch):
    for args in (["bench", "--task", "rope-reshape-v0", "--seeds", "0..9"],
                 ["bench", "--task", "rope-reshape-v0", "--seeds", "9-0"],
                 ["bench", "--task", "rope-reshape-v0", "--seeds", "0", "--out", __file__],
                 ["run", "rope-reshape-v0", "--set", "feature.neighbours=0"],
                 ["run", "rope-reshape-v0", "--set", "feature.bin_length=0"],
                 ["run", "rope-reshape-v0", "--set", "perception.outlier_neighbours=0"],
                 ["run", "rope-reshape-v0", "--set", "perception.outlier_std=0"],
                 ["run", "rope-reshape-v0", "--set", "camera.position=[0,1]"],
                 ["run", "rope-reshape-v0", "--set", "loop.rate_hz=0"],
                 ["run", "rope-reshape-v0", "--set", "loop.seed=-5"],
                 ["run", "rope-reshape-v0", "--set", "faults.seed=-5", "--set", "faults.drop_prob=0.1"],
                 ["run", "rope-reshape-v0", "--set", "timestep=0"],
                 ["run", "rope-reshape-v0", "--out", __file__]):  # before the episode, not after it
        cli_error(args, capsys, monkeypatch)
    monkeypatch.setattr(sys, "argv", ["shapeservo", "bench", "--task", "rope-reshape-v0", "--workers", "0"])
    with pytest.raises(SystemExit) as stop:  # click's own usage error
        cli(standalone_mode=True)
    assert stop.value.code == 2 and "--workers" in capsys.readouterr().err


def test_bench_exits_2_when_an_episodes_settings_could_not_run(tmp_path, monkeypatch):
    """The report is written and printed, and the command says which settings could not run:
    such an episode is no result (a missing extra, a stage that could not be built)."""
    from shapeservo.bench import sweep

    def not_set_up(jobs, workers, desc):
        return [{**sweep.failed_metrics(job, RuntimeError()), "traceback": None, "ticks": 0,
                 "failure_reason": "setup/feature: MissingExtra: fpfh-pca needs sklearn"} for job in jobs]

    monkeypatch.setattr(sweep, "run_jobs", not_set_up)
    result = CliRunner().invoke(cli, ["bench", "--task", "rope-reshape-v0", "--seeds", "0-1", "--out", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert "| not run |" in result.output and "2 of 2 episodes could not be set up" in result.output
    assert "MissingExtra" in result.output and (tmp_path / "summary.md").exists()


def cli_usage_error(args: list[str], capsys, monkeypatch) -> str:
    """The last stderr line of ``shapeservo ARGS`` run in this process, which must be click's usage
    error (exit code 2, "Error: ..." after the usage lines, no traceback)."""
    from shapeservo.cli import main

    monkeypatch.setattr(sys, "argv", ["shapeservo", *args])
    with pytest.raises(SystemExit) as stop:
        main()
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.startswith("Usage:") and "Traceback" not in err, (args, err[-500:])
    return err.strip().splitlines()[-1]


def test_only_run_drives_real_devices(capsys, monkeypatch):
    """bench, perf and both dataset commands that take a task refuse lab-v0 before any episode (no
    question asked, so no arm may move); the dataset commands before anything is built."""
    from shapeservo.bench import sweep
    from shapeservo.offline import dataset, keypoint_dataset

    def never(*args, **kwargs):
        raise AssertionError("built or recorded a real task")

    for module, name in ((dataset, "collect"), (keypoint_dataset, "record"), (sweep, "run_bench")):
        monkeypatch.setattr(module, name, never)
    prefix = "Error: lab-v0 runs on real devices: one episode at a time, with shapeservo run (which asks first); "
    for args, command in ((["dataset", "collect", "lab-v0", "--out", "unused.h5"], "dataset collect"),
                          (["dataset", "keypoints", "lab-v0", "--out", "unused"], "dataset keypoints"),
                          (["bench", "--task", "rope-reshape-v0,lab-v0"], "bench"),
                          (["perf", "--task", "lab-v0"], "perf")):
        assert cli_usage_error(args, capsys, monkeypatch) == prefix + f"{command} runs simulated tasks only"


def test_bench_checks_each_task_against_the_presets(tmp_path, capsys, monkeypatch):
    from shapeservo.bench import sweep

    ran = []

    def fake_bench(plan, seeds, out, *args):
        ran.append(seeds)
        (out / "summary.md").write_text("fake summary\n")
        return []

    monkeypatch.setattr(sweep, "run_bench", fake_bench)
    preset = tmp_path / "badtask.yaml"
    preset.write_text("task: nosuch-v0\n")
    base = ["--seeds", "0", "--config", str(preset), "--out", str(tmp_path)]
    assert cli_usage_error(["bench", "--task", "rope-reshape-v0", *base], capsys, monkeypatch) == (
        f"Error: --task rope-reshape-v0 and --config {preset}'s task nosuch-v0 differ")
    assert cli_usage_error(["run", "rope-reshape-v0", "--config", str(preset)], capsys, monkeypatch) == (
        f"Error: TASK rope-reshape-v0 and --config {preset}'s task nosuch-v0 differ")
    preset.write_text("task: rope-reshape-v0\n")
    assert cli_usage_error(["bench", "--task", "rope-reshape-v0,sheet-bend-v0", *base], capsys, monkeypatch) == (
        f"Error: --task sheet-bend-v0 and --config {preset}'s task rope-reshape-v0 differ")
    assert cli_usage_error(["perf", "--task", "sheet-bend-v0", "--config", str(preset)], capsys, monkeypatch) == (
        f"Error: --task sheet-bend-v0 and --config {preset}'s task rope-reshape-v0 differ")
    assert ran == []
    monkeypatch.setattr(sys, "argv", ["shapeservo", "bench", "--task", "rope-reshape-v0", *base])
    with pytest.raises(SystemExit) as stop:
        from shapeservo.cli import main

        main()
    assert stop.value.code == 0 and ran == [[0]] and capsys.readouterr().out == "fake summary\n\n"


def test_a_run_whose_task_cannot_be_built_is_an_error_beside_its_results(tmp_path, capsys, monkeypatch):
    """A timestep of whole steps per control tick (0.2 s) but not per the task's own 0.1 s moves
    fails the task's build, before any simulation: run writes the episode's folder as for any
    failure, then says so in one line with exit code 2; perf says so too."""
    why = "build/task: BadInput: duration 0.1 s is not a whole number of 0.008 s physics steps; choose loop.rate_hz"
    folder = tmp_path / "rope-reshape-v0" / "broyden+rope-curve+gain-servo" / "seed0"
    settings = ["--set", "timestep=0.008", "--set", "loop.rate_hz=5"]
    err = cli_error(["run", "rope-reshape-v0", *settings, "--out", str(tmp_path)], capsys, monkeypatch)
    assert err.startswith(f"error: rope-reshape-v0 could not be set up: {why}") and err.count("\n") == 1
    assert err.endswith(f"(results in {folder})\n")
    assert json.loads((folder / "metrics.json").read_text())["failure_reason"].startswith(why)
    err = cli_error(["perf", *settings], capsys, monkeypatch)
    assert err.startswith(f"error: rope-reshape-v0 could not be set up: {why}") and err.count("\n") == 1


def test_perf_takes_a_preset_and_its_task(tmp_path, capsys, monkeypatch):
    """perf applies a --config preset's fields under its --set ones (resolve checks them before any
    episode: broyden with no exploration is refused) and times the preset's task, else rope-reshape-v0."""
    from shapeservo.bench import runner
    from shapeservo.cli import main

    preset = tmp_path / "preset.yaml"
    preset.write_text("loop:\n  explore_samples: 0\n")
    why = "model broyden is fitted on the exploration's samples and loop.explore_samples = 0 explores nothing"
    assert cli_error(["perf", "--config", str(preset)], capsys, monkeypatch).startswith(f"error: {why}")
    timed = []
    monkeypatch.setattr(runner, "run_one", lambda run, out: timed.append(run) or {"ticks": 3, "latency_ms": {}})
    for text, args, task, samples in (("loop:\n  explore_samples: 0\n", ["--set", "loop.explore_samples=4"],
                                       "rope-reshape-v0", 4),
                                      ("task: sheet-bend-v0\nloop:\n  explore_samples: 40\n", [], "sheet-bend-v0", 40)):
        preset.write_text(text)
        monkeypatch.setattr(sys, "argv", ["shapeservo", "perf", "--config", str(preset), *args])
        with pytest.raises(SystemExit) as stop:
            main()
        assert stop.value.code == 0 and json.loads(capsys.readouterr().out)["task"] == task
        loop = timed[-1].configs["loop"]
        assert timed[-1].task == task and loop.explore_samples == samples and loop.min_time_s == 10.0


def _exit_with(metrics: dict, args: list[str], capsys, monkeypatch) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``shapeservo ARGS`` in this process with ``metrics`` as its episode's."""
    from shapeservo.bench import runner
    from shapeservo.cli import main

    metrics = {"ticks": 0, "latency_ms": {"pipeline": {"p50": None, "p95": None}}, **metrics}
    monkeypatch.setattr(runner, "run_one", lambda *args, **kwargs: metrics)
    monkeypatch.setattr(sys, "argv", ["shapeservo", *args])
    with pytest.raises(SystemExit) as stop:
        main()
    captured = capsys.readouterr()
    return stop.value.code, captured.out, captured.err


def test_the_exit_code_tells_a_configuration_that_cannot_run_from_an_episodes_result(tmp_path, capsys,
                                                                                     monkeypatch):
    unfitted = "servo/feature: NotFitted: depth-cnn has no ensemble: train one with `shapeservo train ply`"
    run = ["run", "rope-reshape-v0", "--out", str(tmp_path)]
    for reason, ticks, code in ((unfitted, 0, 2), (unfitted, 7, 0), ("goal/feature: NotFitted: no radius", 0, 2),
                                ("servo/control: StagesMismatch: model 'none' has no model", 0, 2),
                                ("timeout", 50, 0), ("diverged", 0, 0), ("goal/perception: BadInput: 1 point", 0, 0),
                                (None, 50, 0)):
        exit_code, out, err = _exit_with({"failure_reason": reason, "ticks": ticks}, run, capsys, monkeypatch)
        assert exit_code == code, (reason, ticks, out, err)
        assert (err == f"error: rope-reshape-v0 could not be set up: {reason} (results in "
                       f"{tmp_path / 'rope-reshape-v0' / 'broyden+rope-curve+gain-servo' / 'seed0'})\n"
                if code else json.loads(out.splitlines()[0])["failure_reason"] == reason)
    perf = ["perf", "--task", "rope-reshape-v0"]
    exit_code, out, err = _exit_with({"failure_reason": unfitted}, perf, capsys, monkeypatch)
    assert exit_code == 2 and err == f"error: rope-reshape-v0 could not be set up: {unfitted}\n" and out == ""
    exit_code, out, err = _exit_with({"failure_reason": "goal/perception: BadInput: 1 point"}, perf, capsys,
                                     monkeypatch)
    assert exit_code == 1 and out == "" and err == (
        "error: rope-reshape-v0: the episode failed before its first tick: goal/perception: BadInput: 1 point\n")
    for reason in ("timeout", None):
        exit_code, out, err = _exit_with({"failure_reason": reason, "ticks": 9}, perf, capsys, monkeypatch)
        report = json.loads(out)
        assert exit_code == 0 and report["ticks"] == 9 and report.get("failure_reason") == reason, (reason, out, err)
        assert ("failure_reason" in report) == (reason is not None)


def test_an_os_error_is_one_line_and_exit_code_2(monkeypatch, capsys):
    import shapeservo.cli as cli_module

    def refused(**kwargs):
        raise PermissionError(13, "Permission denied", "/results/x.h5")

    monkeypatch.setattr(cli_module, "cli", refused)
    with pytest.raises(SystemExit) as stop:
        cli_module.main()
    assert stop.value.code == 2
    assert capsys.readouterr().err == "error: PermissionError: [Errno 13] Permission denied: '/results/x.h5'\n"


def fake_episode(job):
    """A worker's episode for the sweep tests: seed 1 raises, seed 2 kills its worker process."""
    import os

    if job[2] == 1:
        raise IndexError("a bug in one episode")
    if job[2] == 2:
        os._exit(3)
    method = job[1].for_task(job[0])
    return {"task": job[0], "model": method.model, "feature": method.feature, "controller": method.controller,
            "seed": job[2], "success": True, "failure_reason": None, "latency_ms": {}}


def test_a_dead_worker_is_blamed_alone_and_the_sweep_goes_on():
    from shapeservo.bench.sweep import run_jobs
    from shapeservo.builder import Method

    jobs = [("rope-reshape-v0", Method(), seed, (), "unused") for seed in range(5)]
    results = run_jobs(jobs, workers=2, episode=fake_episode)
    assert [r["seed"] for r in results] == [0, 1, 2, 3, 4]
    assert [r["success"] for r in results] == [True, False, False, True, True]
    assert results[1]["failure_reason"] == "episode: IndexError: a bug in one episode"
    assert results[2]["failure_reason"].startswith("episode: BrokenProcessPool")


def test_a_sweep_writes_every_row_and_the_tracebacks(tmp_path, monkeypatch):
    from shapeservo.bench import sweep
    from shapeservo.builder import Method

    def inline(jobs, workers, desc):
        out = []
        for job in jobs:
            try:
                out.append(fake_episode(job) if job[2] != 2 else sweep.failed_metrics(job, RuntimeError("died")))
            except Exception as exc:
                out.append(sweep.failed_metrics(job, exc))
        return out

    monkeypatch.setattr(sweep, "run_jobs", inline)
    rows = sweep.run_sweep("rope-reshape-v0", [Method()], [0, 1, 2], tmp_path, workers=1)
    assert [r["seed"] for r in rows] == [0, 1, 2]
    assert len(list(csv.DictReader(open(tmp_path / "results.csv")))) == 3
    assert "seed 1: episode: IndexError" in (tmp_path / "summary.md").read_text()
    assert "IndexError: a bug in one episode" in (tmp_path / "failures.txt").read_text()


def test_feature_error_headers_follow_the_metric_names():
    from shapeservo.bench.report import feature_error_header

    assert feature_error_header("steady_state_feature_point_rms_m") == (
        "steady-state feature error, RMS per point [mm]", 1e3)
    assert feature_error_header("steady_state_feature_point_rms_px")[0].endswith("RMS per point [px]")
    assert feature_error_header("steady_state_feature_component_rms") == (
        "steady-state feature error, RMS per component", 1.0)


@pytest.mark.sim
def test_bench_writes_csv_and_summary(tmp_path):
    sets = [a for s in (*SMALL_SIM, "loop.min_time_s=2.0", "loop.explore_samples=8") for a in ("--set", s)]
    result = CliRunner().invoke(cli, ["bench", "--task", "rope-reshape-v0", "--models", "broyden",
                                      "--feature", "oracle-vertices", "--tracker", "none,cpd", "--seeds", "5",
                                      "--workers", "1", "--out", str(tmp_path), *sets])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert len(rows) == 2 and rows[0]["model"] == "broyden" and rows[0]["seed"] == "5"
    assert [r["tracker"] for r in rows] == ["", "cpd"]
    summary = (tmp_path / "summary.md").read_text()
    assert "| broyden | oracle-vertices | gain-servo |" in summary
    assert "| broyden | oracle-vertices (tracker cpd) | gain-servo |" in summary
    tracked = tmp_path / "rope-reshape-v0" / "broyden+oracle-vertices+gain-servo+track-cpd" / "seed5" / "metrics.json"
    assert "tracker" in json.loads(tracked.read_text())["latency_ms"]
    metrics = tmp_path / "rope-reshape-v0" / "broyden+oracle-vertices+gain-servo" / "seed5" / "metrics.json"
    m = json.loads(metrics.read_text())
    assert set(m["latency_ms"]) >= {"perception", "feature", "model", "control"} and "tracker" not in m["latency_ms"]
    assert m["limits"]["within_limits"] and m["limits"]["commands"] > 0
    assert "events" in json.loads((metrics.parent / "events.json").read_text())


def _stat(pid):
    """(state, parent PID) of ``pid`` from /proc, or None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[1])


def _running(pid):
    """Whether ``pid`` still runs (a zombie, dead but not yet reaped, does not)."""
    stat = _stat(pid)
    return stat is not None and stat[0] not in "ZX"


def _children(pid):
    """The PIDs of the processes whose parent is ``pid``."""
    return [int(entry.name) for entry in Path("/proc").glob("[0-9]*")
            if (stat := _stat(entry.name)) is not None and stat[1] == pid]


def _pool_workers(pid):
    """The PIDs of the multiprocessing spawn workers whose parent is ``pid``."""
    out = []
    for entry in Path("/proc").glob("[0-9]*"):
        stat = _stat(entry.name)
        try:
            spawned = stat is not None and stat[1] == pid and "spawn_main" in (entry / "cmdline").read_text()
        except OSError:
            spawned = False
        if spawned:
            out.append(int(entry.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_a_killed_sweep_leaves_no_worker_running():
    """SIGKILL the process running a sweep of two 60 s episodes: its pool's workers end within
    5 s instead of running their episodes on. Each episode runs ``sleep 60`` as a child process, so
    the test sees when a worker is in its episode (its initializer done): on a loaded machine a
    worker may take seconds to import before that."""
    import signal
    import time

    script = ("import subprocess; from shapeservo.bench.sweep import run_jobs; "
              "run_jobs([['sleep', '60'], ['sleep', '60']], 2, episode=subprocess.run)")
    proc = subprocess.Popen([sys.executable, "-c", script])
    episodes = []
    try:
        deadline = time.monotonic() + 120
        workers = []
        while len(episodes) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
            workers = _pool_workers(proc.pid)
            episodes = [c for w in workers for c in _children(w)]
        assert len(workers) == 2 and len(episodes) == 2, "the sweep's two workers never reached their episodes"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 5
        while any(_running(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_running(p) for p in workers)
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in episodes:  # the orphaned sleeps
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_replay_checks_its_bag_then_its_out_folder_before_any_work(tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "afile"
    blocker.write_text("in the way\n")
    bag = tmp_path / "bag"
    bag.mkdir()
    err = cli_error(["replay", str(bag), "--out", str(tmp_path / "new")], capsys, monkeypatch)
    assert err.startswith(f"error: {bag}: no metadata.yaml: not a ROS 2 bag folder") and not (tmp_path / "new").exists()
    (bag / "metadata.yaml").write_text("a bag's, as far as the path goes\n")
    err = cli_error(["replay", str(bag), "--out", str(blocker / "sub")], capsys, monkeypatch)
    assert err.startswith(f"error: replay --out: cannot write into {blocker / 'sub'}"), err


def test_run_refuses_a_lab_file_that_cannot_run_before_its_question_and_its_folders(tmp_path, capsys, monkeypatch):
    import click

    monkeypatch.setattr(click, "confirm", lambda *a, **k: pytest.fail("asked before the lab file was checked"))
    err = cli_error(["run", "lab-v0", "--out", str(tmp_path / "runs")], capsys, monkeypatch)
    assert err.startswith("error: lab-v0: goal is empty") and not (tmp_path / "runs").exists()
    lab = tmp_path / "lab.yaml"
    lab.write_text(f"task: lab-v0\ngoal: {tmp_path / 'missing.npz'}\n")
    err = cli_error(["run", "--config", str(lab), "--out", str(tmp_path / "runs")], capsys, monkeypatch)
    assert err.startswith(f"error: {tmp_path / 'missing.npz'}: not a goal") and not (tmp_path / "runs").exists()
