"""shapeservo bench over several tasks and methods: the plan, the summary's numbers, and the same
episode on the process pool and on a local Ray instance."""

import json
import sys
from dataclasses import dataclass

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from shapeservo import builder
from shapeservo.bench import ray_backend, sweep
from shapeservo.bench.report import error_curves, row_of, stats, summary_markdown, write_report
from shapeservo.bench.runner import configuration_failure
from shapeservo.builder import Method
from shapeservo.cli import cli
from shapeservo.errors import ConfigError
from shapeservo.metrics import METRICS_VERSION
from shapeservo.registry import TASKS, Registry
from tests.conftest import SMALL_SIM

ROPE = "rope-reshape-v0"
PAPER = Method("broyden", "rope-curve", "gain-servo")


@dataclass(frozen=True)
class OtherConfig:
    size: float = 1.0


class OtherTask:
    """A second task (never built) whose paper ran another method."""

    config_class = OtherConfig
    default_method = {"model": "linear", "feature": "oracle-vertices", "controller": "gain-servo"}


@pytest.fixture
def two_tasks(monkeypatch):
    tasks = Registry("task")
    tasks.register(ROPE, TASKS.factory(ROPE))
    tasks.register("other-v0", OtherTask)
    monkeypatch.setattr(builder, "TASKS", tasks)


@pytest.fixture
def no_episodes(monkeypatch):
    """Fails the test if any episode would start, on either backend."""
    def refuse(*args, **kwargs):
        raise AssertionError("an episode started")

    monkeypatch.setattr(sweep, "run_jobs", refuse)
    monkeypatch.setattr(ray_backend, "run_jobs_ray", refuse)


def test_the_plan_is_the_cross_product_per_task_with_each_tasks_default(two_tasks):
    plan = sweep.plan_methods([ROPE, "other-v0"], ["broyden", "linear"], ["rope-curve", "oracle-vertices"])
    assert plan == [(task, Method(m, f, "gain-servo")) for task in (ROPE, "other-v0")
                    for m in ("broyden", "linear") for f in ("rope-curve", "oracle-vertices")]
    assert sweep.plan_methods([ROPE, "other-v0"]) == [(ROPE, PAPER), ("other-v0", Method("linear", "oracle-vertices",
                                                                                          "gain-servo"))]
    # the default named explicitly, twice, is one method
    assert sweep.plan_methods([ROPE], ["broyden", "broyden"], ["rope-curve"]) == [(ROPE, PAPER)]
    assert sweep.plan_methods([ROPE, "other-v0"], controllers=["gain-servo"])[1][1].model == "linear"


def test_parse_names():
    assert sweep.parse_names(" broyden, linear ") == ["broyden", "linear"]
    assert sweep.parse_names(None) == []
    for bad in ("", "a,,b", "a,"):
        with pytest.raises(ConfigError):
            sweep.parse_names(bad)


@pytest.mark.parametrize("args, message", [
    (["--task", "rope-reshap-v0"], "did you mean 'rope-reshape-v0'"),
    (["--task", f"{ROPE},nope-v0"], "unknown task 'nope-v0'"),
    (["--task", ROPE, "--models", "broyden,brodyen"], "did you mean 'broyden'"),
    (["--task", ROPE, "--feature", "rope-curv"], "did you mean 'rope-curve'"),
    (["--task", ROPE, "--set", "loop.rate_hz=0"], "loop.rate_hz"),
    (["--task", ROPE, "--models", "broyden,,linear"], "empty"),
    (["--task", ROPE, "--backend", "dask"], "unknown backend 'dask'"),
    (["--task", ROPE, "--address", "127.0.0.1:6379"], "needs --backend ray"),
])
def test_bad_names_fail_before_any_episode(args, message, no_episodes, tmp_path):
    result = CliRunner().invoke(cli, ["bench", *args, "--seeds", "0", "--out", str(tmp_path)])
    assert isinstance(result.exception, ConfigError), result.output
    assert message in str(result.exception)


def test_without_ray_the_error_names_the_extra(monkeypatch):
    for key in ("RAY_USAGE_STATS_ENABLED", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"):
        monkeypatch.delenv(key, raising=False)  # import_ray sets them; undone after the test
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'shapeservo\[ray\]'"):
        ray_backend.import_ray(local=True)


def episode_metrics(task, model, seed, success, success_time, settling_time, gt_error, feature_error):
    """metrics.json of an episode as runner.run_one writes it, reduced to what the report reads."""
    return {"task": task, "model": model, "feature": "rope-curve", "controller": "gain-servo", "seed": seed,
            "success": success, "failure_reason": None if success else "timeout", "success_time_s": success_time,
            "settling_time_s": settling_time, "gt_shape_error_m": gt_error, "feature_error": "feature_point_rms_m",
            "steady_state_feature_point_rms_m": feature_error, "latency_ms": {"pipeline": {"p95": 10.0}}}


def test_the_summary_of_known_episodes(tmp_path):
    rows = [row_of(m) for m in (
        episode_metrics(ROPE, "broyden", 0, True, 1.0, 1.5, 0.001, 0.002),
        episode_metrics(ROPE, "broyden", 1, False, None, 5.0, 0.030, 0.004),  # settled, never succeeded
        episode_metrics(ROPE, "broyden", 2, True, 3.0, 2.5, 0.002, 0.006),
        episode_metrics(ROPE, "linear", 0, False, None, None, None, None),  # nothing measured
        episode_metrics("other-v0", "linear", 0, True, 4.0, 4.0, 0.004, 0.001),
    )]
    for seed, gt in ((0, [0.02, 0.001]), (2, [0.03, 0.02, 0.002])):
        folder = tmp_path / ROPE / "broyden+rope-curve+gain-servo" / f"seed{seed}"
        folder.mkdir(parents=True)
        np.savez(folder / "trajectory.npz", t=np.arange(len(gt)) * 0.1, gt_error=np.array(gt))
    summary = write_report(rows, tmp_path)
    assert list(summary["tasks"]) == [ROPE, "other-v0"]
    broyden, linear = summary["tasks"][ROPE]["methods"]
    assert (broyden["successes"], broyden["episodes"], broyden["seeds"]) == (2, 3, [0, 1, 2])
    # times over the 2 successful seeds only, population std: 1.0 and 3.0 -> 2.0 ± 1.0 (sample std would be 1.41)
    assert broyden["success_time_s"] == {"mean": 2.0, "std": 1.0, "max": 3.0, "n": 2}
    assert broyden["settling_time_s"] == {"mean": 2.0, "std": 0.5, "max": 2.5, "n": 2}
    assert broyden["gt_shape_error_m"]["n"] == 3 and broyden["gt_shape_error_m"]["mean"] == pytest.approx(0.011)
    assert broyden["steady_state_feature_point_rms_m"]["mean"] == pytest.approx(0.004)
    assert broyden["failures"] == [{"seed": 1, "reason": "timeout"}]
    assert (linear["successes"], linear["episodes"]) == (0, 1) and linear["success_time_s"]["n"] == 0
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    md = (tmp_path / "summary.md").read_text()
    assert md == summary_markdown(summary)
    assert md.count("| model | feature | controller | success |") == 2
    assert ("| broyden | rope-curve | gain-servo | 2/3 | 2.00 ± 1.00 (n=2) | 2.00 ± 0.50 (n=2) "
            "| 4.00 ± 1.63 (n=3) | 11.00 ± 13.44 (max 30.00, n=3) | 10.0 ± 0.0 (n=3) | 3 |") in md
    assert "| linear | rope-curve | gain-servo | 0/1 | n/a | n/a | n/a | n/a | 10.0 ± 0.0 (n=1) | 1 |" in md
    assert "steady-state feature error, RMS per point [mm]" in md and "never in the times" in md
    assert "broyden+rope-curve+gain-servo seed 1: timeout" in md
    assert (tmp_path / f"gt_error_{ROPE}.png").stat().st_size > 0 and (tmp_path / "gt_error_other-v0.png").exists()
    assert len(list((tmp_path / "results.csv").read_text().splitlines())) == 6


def test_episodes_whose_settings_could_not_run_are_no_results(tmp_path):
    """A stage that could not be built or an extra not installed says nothing of the method: such
    episodes leave k/n, the seeds and every mean, and are listed as not run; a method with nothing
    else reads "not run"."""
    ran = episode_metrics(ROPE, "broyden", 0, True, 1.0, 1.5, 0.001, 0.002)
    settings = {**episode_metrics(ROPE, "broyden", 1, False, None, None, 0.05, None), "ticks": 0,
                "failure_reason": "build/model: ConfigError: model.step must be > 0"}
    missing = {**episode_metrics(ROPE, "linear", 0, False, None, None, None, None), "ticks": 0,
               "failure_reason": "setup/feature: MissingExtra: fpfh-pca needs sklearn"}
    folder = tmp_path / ROPE / "broyden+rope-curve+gain-servo" / "seed1"
    folder.mkdir(parents=True)  # a trajectory of the episode that could not run: not in the figure
    np.savez(folder / "trajectory.npz", t=np.arange(3) * 0.1, gt_error=np.ones(3))
    assert list(error_curves([row_of(m) for m in (ran, settings)], tmp_path, ROPE)) == ["broyden+rope-curve+gain-servo"]
    assert error_curves([row_of(settings)], tmp_path, ROPE) == {}
    summary = write_report([row_of(m) for m in (ran, settings, missing)], tmp_path)
    broyden, linear = summary["tasks"][ROPE]["methods"]
    assert (broyden["successes"], broyden["episodes"], broyden["seeds"]) == (1, 1, [0])
    assert broyden["gt_shape_error_m"]["n"] == 1 and broyden["failures"] == []
    assert broyden["not_run"] == [{"seed": 1, "reason": "build/model: ConfigError: model.step must be > 0"}]
    assert (linear["episodes"], linear["not_run"][0]["seed"]) == (0, 0)
    assert configuration_failure({"failure_reason": "servo/feature: NotFitted: x", "ticks": "0"})  # csv text
    assert not configuration_failure({"failure_reason": "servo/feature: NotFitted: x", "ticks": "600"})
    md = (tmp_path / "summary.md").read_text()
    assert "| broyden | rope-curve | gain-servo | 1/1 |" in md
    assert "| linear | rope-curve | gain-servo | not run |" in md
    assert "Not run (settings that could not run, not results): broyden+rope-curve+gain-servo seed 1" in md
    assert "Failures:" not in md


def test_a_sweep_refuses_a_seed_or_a_method_twice_and_leaves_no_stale_episode_files(tmp_path, monkeypatch):
    """Seeds [0, 0] or a plan naming one method twice would run and count an episode twice; a job
    that raises before writing its results must not leave an earlier sweep's trajectory for the
    figure (its folder is cleared before the sweep runs it)."""
    method = PAPER.for_task(ROPE)
    with pytest.raises(ConfigError, match="seed 0 comes more than once"):
        sweep.run_bench([(ROPE, method)], [0, 0], tmp_path / "a")
    for twice in ([(ROPE, method), (ROPE, method)], [(ROPE, Method()), (ROPE, method)]):  # the default, named
        with pytest.raises(ConfigError, match="more than once in the plan"):
            sweep.run_bench(twice, [0], tmp_path / "a")
    folder = tmp_path / "b" / ROPE / method.name / "seed0"
    folder.mkdir(parents=True)
    np.savez(folder / "trajectory.npz", t=np.arange(3) * 0.1, gt_error=np.ones(3))  # an earlier sweep's
    crash = RuntimeError("a bug before the results were written")
    monkeypatch.setattr(sweep, "run_jobs", lambda jobs, workers, desc: [sweep.failed_metrics(j, crash) for j in jobs])
    rows = sweep.run_bench([(ROPE, method)], [0], tmp_path / "b")
    assert rows[0]["failure_reason"].startswith("episode: RuntimeError") and not (folder / "trajectory.npz").exists()
    assert "a bug before" in (tmp_path / "b" / "failures.txt").read_text()


def test_keypoint_tasks_get_total_error_funnel_columns_and_a_table_shaped_like_001s(tmp_path):
    """Two ppc episodes on a keypoint task: total errors 4 and 6 mm, violations 0 and 3; settling
    times 20 and 30 s: the task's table gains both columns and the Table I section reads 25 s, 5 mm."""
    metrics = []
    for seed, total, violations, settle in ((0, 0.004, 0, 20.0), (1, 0.006, 3, 30.0)):
        m = episode_metrics("arm-v0", "fuzzy", seed, True, settle, settle, 0.002, 0.002)
        metrics.append({**m, "controller": "ppc", "steady_state_total_point_error_m": total,
                        "funnel_violations": violations})
    summary = write_report([row_of(m) for m in metrics], tmp_path)
    method = summary["tasks"]["arm-v0"]["methods"][0]
    assert method["funnel_violations"] == {"mean": 1.5, "std": 1.5, "max": 3.0, "n": 2}
    md = (tmp_path / "summary.md").read_text()
    assert "| steady-state total point error [mm] | funnel violations [ticks] | seeds |" in md
    assert "| 5.00 ± 1.00 (n=2) | 2 ± 2 (max 3, n=2) | 2 |" in md
    assert "| fuzzy+rope-curve+ppc | 25.00 ± 5.00 (n=2) | 5.00 ± 1.00 (n=2) | " in md
    plain = write_report([row_of(episode_metrics(ROPE, "broyden", 0, True, 1.0, 1.5, 0.001, 0.002))], tmp_path)
    assert "001 Table I" not in summary_markdown(plain) and "total point" not in summary_markdown(plain)


def test_stats_ignore_missing_values():
    assert stats([None, float("nan"), 2.0]) == {"mean": 2.0, "std": 0.0, "max": 2.0, "n": 1}
    assert stats([]) == {"mean": None, "std": None, "max": None, "n": 0}


def test_ray_blames_the_crashed_and_the_raising_episode_alone():
    pytest.importorskip("ray")

    def episode(job):  # defined here, it travels by value: the Ray workers need not import tests/
        import os

        if job[2] == 1:
            raise IndexError("a bug in one episode")
        if job[2] == 2:
            os._exit(3)
        return {"task": job[0], "seed": job[2], "success": True}

    jobs = [(ROPE, PAPER, seed, (), "unused") for seed in range(4)]
    results = ray_backend.run_jobs_ray(jobs, workers=2, episode=episode)
    assert [r["seed"] for r in results] == [0, 1, 2, 3]
    assert [r["success"] for r in results] == [True, False, False, True]
    assert results[1]["failure_reason"] == "episode: IndexError: a bug in one episode"
    assert "IndexError" in results[1]["traceback"]
    assert results[2]["failure_reason"].startswith("episode: WorkerCrashedError")


TIMING_KEYS = ("wall_time_s", "latency_ms")
SHORT = (*SMALL_SIM, "loop.min_time_s=2.0", "loop.explore_samples=8", "success.max_time_s=4.0", "success.hold_s=1.0")


@pytest.mark.sim
def test_the_paper_method_gives_the_same_metrics_on_the_process_pool_and_on_ray(tmp_path):
    pytest.importorskip("ray")
    sets = [a for s in SHORT for a in ("--set", s)]
    for backend in ("process", "ray"):
        result = CliRunner().invoke(cli, ["bench", "--task", ROPE, "--seeds", "0", "--workers", "1", "--backend",
                                          backend, "--out", str(tmp_path / backend), *sets])
        assert result.exit_code == 0, result.output
    metrics = [json.loads((tmp_path / b / ROPE / PAPER.name / "seed0" / "metrics.json").read_text())
               for b in ("process", "ray")]
    assert metrics[0]["ticks"] > 0 and metrics[0]["latency_ms"]
    assert [{k: v for k, v in m.items() if k not in TIMING_KEYS} for m in metrics[1:]] == \
        [{k: v for k, v in metrics[0].items() if k not in TIMING_KEYS}]
    summaries = [json.loads((tmp_path / b / "summary.json").read_text()) for b in ("process", "ray")]
    for s in summaries:
        del s["tasks"][ROPE]["methods"][0]["pipeline_p95_ms"]
    assert summaries[0] == summaries[1] and summaries[0]["tasks"][ROPE]["methods"][0]["episodes"] == 1
    assert (tmp_path / "ray" / f"gt_error_{ROPE}.png").exists() and not (tmp_path / "ray" / "failures.txt").exists()


def test_workers_share_out_the_cores_to_their_thread_pools_and_the_environment_is_restored(monkeypatch):
    monkeypatch.setattr(sweep.os, "cpu_count", lambda: 8)
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's choice stands
    with sweep.threads_per_worker(4):
        assert sweep.os.environ["OPENBLAS_NUM_THREADS"] == "2" and sweep.os.environ["OMP_NUM_THREADS"] == "3"
    assert "OPENBLAS_NUM_THREADS" not in sweep.os.environ and sweep.os.environ["OMP_NUM_THREADS"] == "3"
    with sweep.threads_per_worker(16):
        assert sweep.os.environ["OPENBLAS_NUM_THREADS"] == "1"


@pytest.mark.sim
def test_resume_reads_back_whole_episodes_of_the_same_configuration_and_runs_the_rest(tmp_path, monkeypatch):
    """Two seeds run; seed 1's folder then loses its metrics.json (a sweep stopped while writing it).
    --resume runs seed 1 alone and reports what the whole sweep did; half a metrics.json, or another
    configuration, runs that seed again."""
    ran: list[int] = []

    def in_process(jobs, workers, desc):
        ran.extend(job[2] for job in jobs)
        return [sweep.run_job(job) for job in jobs]

    monkeypatch.setattr(sweep, "run_jobs", in_process)
    plan = [(ROPE, PAPER)]
    first = sweep.run_bench(plan, [0, 1], tmp_path, SHORT, workers=1)
    summary = json.loads((tmp_path / "summary.json").read_text())
    seed1 = tmp_path / ROPE / PAPER.name / "seed1" / "metrics.json"
    seed1.unlink()
    ran.clear()
    again = sweep.run_bench(plan, [0, 1], tmp_path, SHORT, workers=1, resume=True)
    assert ran == [1]
    timing = ("pipeline_p95_ms", "wall_time_s")
    assert again[0] == first[0]  # read back: the same row, timings included
    assert [{k: v for k, v in r.items() if k not in timing} for r in again] == \
        [{k: v for k, v in r.items() if k not in timing} for r in first]
    resumed = json.loads((tmp_path / "summary.json").read_text())
    for s in (summary, resumed):
        for key in timing:
            s["tasks"][ROPE]["methods"][0].pop(key, None)
    assert resumed == summary and seed1.exists()
    ran.clear()
    (tmp_path / ROPE / PAPER.name / "seed0" / "metrics.json").write_text('{"task": ')  # half a file from other code
    sweep.run_bench(plan, [0, 1], tmp_path, SHORT, workers=1, resume=True)
    assert ran == [0]
    ran.clear()
    sweep.run_bench(plan, [1], tmp_path, (*SHORT, "controller.gain=0.5"), workers=1, resume=True)
    assert ran == [1]  # the folder holds another configuration: it runs again
    # folders no report could read, or another episode's: each is not finished (and would run again)
    job = (ROPE, PAPER, 1, (*SHORT, "controller.gain=0.5"), str(tmp_path))
    assert sweep._finished(job) is not None
    trajectory = seed1.parent / "trajectory.npz"
    saved, whole = trajectory.read_bytes(), seed1.read_text()
    trajectory.write_bytes(saved[:1000])  # older code wrote metrics.json first: a sweep killed after it
    assert sweep._finished(job) is None
    trajectory.write_bytes(saved)
    metrics = json.loads(whole)
    for broken in ({}, {**metrics, "latency_ms": []}, {**metrics, "gt_shape_error_m": "abc"}, {**metrics, "seed": 0},
                   {**metrics, "latency_ms": {"pipeline": 3}}):
        seed1.write_text(json.dumps(broken))
        assert sweep._finished(job) is None, broken
    seed1.write_text(whole)
    assert sweep._finished(job) == metrics
    # settings that could not run are no result to keep: an extra installed since, the episode runs again
    missing = {**metrics, "success": False, "ticks": 0, "failure_reason": "setup/feature: MissingExtra: no sklearn"}
    seed1.write_text(json.dumps(missing))
    assert sweep._finished(job) is None


def test_resume_reads_back_a_folder_written_before_a_field_existed_while_the_run_holds_its_default(tmp_path):
    """A config.yaml without a field added since (here loop.learn_min_motion) is the same run while
    the field is at its default, which keeps the old behaviour; set otherwise, it is another run."""
    from shapeservo.bench import runner

    run = builder.resolve(ROPE, PAPER, 0)
    folder = runner.run_dir(tmp_path, run)
    folder.mkdir(parents=True)
    metrics = {"task": ROPE, "model": "broyden", "feature": "rope-curve", "controller": "gain-servo",
               "tracker": None, "seed": 0, "metrics_version": METRICS_VERSION}
    (folder / "events.json").write_text('{"events": []}')
    np.savez(folder / "trajectory.npz", t=np.zeros(2), gt_error=np.zeros(2))
    (folder / "config.yaml").write_text(yaml.safe_dump(run.as_dict(), sort_keys=False))
    for version in (None, METRICS_VERSION - 1, METRICS_VERSION + 1):  # metrics of other definitions: run again
        (folder / "metrics.json").write_text(json.dumps({**metrics, "metrics_version": version}))
        assert runner.finished(tmp_path, run) is None, version
    (folder / "metrics.json").write_text(json.dumps(metrics))
    older = run.as_dict()
    del older["config"]["loop"]["learn_min_motion"]
    (folder / "config.yaml").write_text(yaml.safe_dump(older, sort_keys=False))
    assert runner.finished(tmp_path, run) == metrics
    assert runner.finished(tmp_path, builder.resolve(ROPE, PAPER, 0, ["loop.learn_min_motion=0.001"])) is None
    del older["config"]["loop"]["rate_hz"]  # rope-reshape-v0 runs at its default rate: the same rule
    (folder / "config.yaml").write_text(yaml.safe_dump(older, sort_keys=False))
    assert runner.finished(tmp_path, run) == metrics
    older["config"]["loop"]["surplus"] = 1  # a field the run does not have: another run
    (folder / "config.yaml").write_text(yaml.safe_dump(older, sort_keys=False))
    assert runner.finished(tmp_path, run) is None
    whole = run.as_dict()
    for part in ("loop", "model"):  # a stage's whole section missing, though at its defaults: another run
        partial = {**whole, "config": {k: v for k, v in whole["config"].items() if k != part}}
        (folder / "config.yaml").write_text(yaml.safe_dump(partial, sort_keys=False))
        assert runner.finished(tmp_path, run) is None, part
    for config in ({}, [1, 2], "config"):
        (folder / "config.yaml").write_text(yaml.safe_dump({**whole, "config": config}, sort_keys=False))
        assert runner.finished(tmp_path, run) is None, config


def test_an_episode_folder_has_no_metrics_until_its_other_files_are_written(tmp_path, monkeypatch):
    """A write that fails midway (here the error figure) leaves no metrics.json, old or new, so
    --resume never takes the folder for a whole episode."""
    from shapeservo.bench import runner
    from shapeservo.viz import figures

    run = builder.resolve(ROPE, PAPER, 0)
    folder = runner.run_dir(tmp_path, run)
    folder.mkdir(parents=True)
    earlier = {"task": ROPE, "model": "broyden", "feature": "rope-curve", "controller": "gain-servo",
               "tracker": None, "seed": 0, "metrics_version": METRICS_VERSION}
    (folder / "metrics.json").write_text(json.dumps(earlier))  # an earlier episode's
    (folder / "config.yaml").write_text(yaml.safe_dump(run.as_dict(), sort_keys=False))
    (folder / "events.json").write_text('{"events": []}')
    np.savez(folder / "trajectory.npz", t=np.zeros(2), gt_error=np.zeros(2))
    assert runner.finished(tmp_path, run) == earlier

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(figures, "plot_errors", broken)
    log = runner.Recorder(3, 0).log(np.zeros(3), [], "timeout", {"success_time_s": None, "wall_time_s": 0.0})
    with pytest.raises(OSError, match="disk full"):
        runner.write_results(folder, run, log, {"success": False}, None, None, False, [])
    assert not (folder / "metrics.json").exists() and runner.finished(tmp_path, run) is None


def test_a_rerun_into_an_episode_folder_leaves_none_of_the_earlier_episodes_files(tmp_path, monkeypatch):
    """Every file an earlier episode wrote is removed first: here its optional figures and
    recording, which an episode of no ticks, shapes, funnel, plan or rerun does not write again;
    a plan's transfer.png is drawn after the clean-up."""
    from shapeservo.bench import runner
    from shapeservo.viz import transfer_figures

    run = builder.resolve(ROPE, PAPER, 0)
    folder = runner.run_dir(tmp_path, run)
    folder.mkdir(parents=True)
    stale = ("shape.png", "funnel.png", "keypoints.png", "transfer.png", "episode.rrd")
    assert set(stale) < set(runner.RESULT_FILES)
    for name in (*runner.RESULT_FILES, "notes.txt"):
        (folder / name).write_text("an earlier episode's")
    log = runner.Recorder(3, 0).log(np.zeros(3), [(0.0, "build: failed")], "build/task: BadInput: x",
                                    {"success_time_s": None, "wall_time_s": 0.0})
    runner.write_results(folder, run, log, {"success": False}, None, None, False, [])
    fresh = {"metrics.json", "events.json", "config.yaml", "errors.png", "trajectory.npz"}
    assert {p.name for p in folder.iterdir()} == fresh | {"notes.txt"}  # a file of the user's stays
    assert json.loads((folder / "metrics.json").read_text()) == {"success": False}
    assert json.loads((folder / "events.json").read_text())["events"] == [{"t": 0.0, "text": "build: failed"}]
    assert (folder / "errors.png").read_bytes().startswith(b"\x89PNG")

    drawn = []

    def plot_transfer(plan, entries, achieved, path, title):
        drawn.append((plan, entries, achieved.tolist(), title))
        path.write_text("the plan's")

    monkeypatch.setattr(transfer_figures, "plot_transfer", plot_transfer)
    recorder = runner.Recorder(3, 2)
    recorder.add(0.1, np.array([1.0, 2.0, 3.0]), np.zeros(2), np.zeros(2), 0.01, np.zeros(3), {})
    log = recorder.log(np.zeros(3), [], "timeout", {"success_time_s": None, "wall_time_s": 0.0})
    runner.write_results(folder, run, log, {"success": False}, None, None, False, [], transfer=("plan", ["entry"]))
    assert drawn == [("plan", ["entry"], [[1.0, 2.0, 3.0]], f"{ROPE} {PAPER.name} seed 0")]
    assert (folder / "transfer.png").read_text() == "the plan's" and (folder / "metrics.json").is_file()


def test_run_one_closes_its_tracker_whatever_the_episode_did(monkeypatch):
    """A tracker's worker process (graph-tsdf's fusion) ends with the run, also when the episode
    raises past the loop: run_one builds the tracker, so it closes it."""
    from shapeservo.bench import runner

    closed = []

    class Tracker:
        def close(self):
            closed.append(True)

    real_build = runner.build
    monkeypatch.setattr(runner, "build", lambda run, part: Tracker() if part == "tracker" else real_build(run, part))

    def crash(*args, **kwargs):
        assert isinstance(kwargs["tracker"], Tracker)
        raise RuntimeError("a bug past the loop's own handling")

    monkeypatch.setattr(runner, "run_episode", crash)
    with pytest.raises(RuntimeError, match="a bug"):
        runner.run_one(builder.resolve(ROPE, PAPER, 0, SHORT), None)
    assert closed == [True]
