"""Sweeps of tasks x methods x seeds on a local process pool, or on Ray (``bench/ray_backend.py``).

``plan_methods`` turns stage names into (task, method) pairs and resolves every one before any
episode starts; ``run_bench`` runs each pair over the seeds and writes the report folder
(``bench/report.py``).
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import re
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from tqdm import tqdm

from shapeservo.bench.report import method_name, readable, row_of, write_report
from shapeservo.bench.runner import clear_results, configuration_failure, finished, run_dir, run_one
from shapeservo.builder import Method, ResolvedRun, resolve
from shapeservo.errors import ConfigError, ShapeServoError, UnknownName
from shapeservo.offline.files import output_folder

BACKENDS = ("process", "ray")
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")

Job = tuple[str, Method, int, tuple[str, ...], str]
Plan = list[tuple[str, Method]]


def parse_seeds(text: str) -> list[int]:
    """"0-9" -> [0..9]; "1,3,5" -> [1, 3, 5]; "0-2,7" -> [0, 1, 2, 7]. Anything else, an empty or
    descending range or a seed named twice included, raises ConfigError."""
    seeds: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if match is None:
            raise ConfigError(f"seeds {text!r}: expected numbers and ranges such as 0-9 or 1,3,5, got {part!r}")
        lo, hi = int(match[1]), int(match[2] if match[2] is not None else match[1])
        if hi < lo:
            raise ConfigError(f"seeds {text!r}: range {part.strip()!r} runs backwards; did you mean {hi}-{lo}?")
        seeds.extend(range(lo, hi + 1))
    _refuse_repeats(f"seeds {text!r}", seeds)
    return seeds


def _refuse_repeats(what: str, seeds: Sequence[int]) -> None:
    """ConfigError naming ``what`` when a seed comes more than once in ``seeds``."""
    twice = sorted(s for s, n in Counter(seeds).items() if n > 1)
    if twice:
        raise ConfigError(f"{what}: seed {', '.join(map(str, twice))} comes more than once (an episode "
                          "per seed: its folder and its row would be written twice)")


def parse_names(text: str | None) -> list[str]:
    """"a, b" -> ["a", "b"]; None -> [] (the task's default). An empty name ("a,,b", "a,") raises ConfigError."""
    if text is None:
        return []
    names = [part.strip() for part in text.split(",")]
    if not all(names):
        raise ConfigError(f"names {text!r}: expected comma-separated names such as broyden,linear, got an empty one")
    return names


def plan_methods(tasks: Sequence[str], models: Sequence[str] = (), features: Sequence[str] = (),
                 controllers: Sequence[str] = (), overrides: Sequence[str] = (),
                 trackers: Sequence[str | None] = ()) -> Plan:
    """(task, method) for every task and every combination of the named stages, in the order given;
    an empty stage list is each task's own default (its paper's method), an empty tracker list (or
    a None in it) no tracker. Duplicates are dropped.

    Every pair is resolved with ``overrides`` here, so a bad name or override raises ConfigError
    before any episode starts."""
    if not tasks:
        raise ConfigError("bench: no task named")
    plan: Plan = []
    for task in tasks:
        for model, feature, controller, tracker in itertools.product(models or [None], features or [None],
                                                                     controllers or [None], trackers or [None]):
            try:
                method = Method(model, feature, controller, tracker=tracker).for_task(task)
            except UnknownName as exc:  # the task itself
                raise ConfigError(f"bench: {exc}") from exc
            if (task, method) in plan:
                continue
            try:
                resolve(task, method, 0, tuple(overrides))
            except ShapeServoError as exc:
                raise ConfigError(f"bench: {task} with {method.name}: {exc}") from exc
            plan.append((task, method))
    return plan


def run_job(job: Job) -> dict[str, Any]:
    """One episode in a worker; an exception that escapes it (a bug) becomes a failed result."""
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
            "tracker": method.tracker, "seed": seed, "success": False,
            "failure_reason": f"episode: {type(exc).__name__}: {exc}",
            "traceback": "".join(traceback.format_exception(exc)), "latency_ms": {}}


@contextmanager
def threads_per_worker(workers: int) -> Iterator[None]:
    """While it lasts, spawned workers start their BLAS and OpenMP pools with the machine's cores
    shared out among ``workers`` (a variable the user set is kept). Two workers with a pool of two
    threads each on two cores spin against each other: CPD's and the DNN's small products then
    run several times slower than on one thread."""
    share = str(max(1, (os.cpu_count() or 1) // max(1, workers)))
    saved = {key: os.environ.get(key) for key in THREAD_VARIABLES}
    for key in THREAD_VARIABLES:
        os.environ.setdefault(key, share)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def exit_with(parent: int, poll_s: float = 0.5) -> None:
    """A pool worker's initializer: a daemon thread ends this process once its parent is no longer
    ``parent`` (the sweep was killed: SIGTERM or SIGKILL leave a process pool's workers running,
    each through its episode and on to write its results, on the cores of whatever runs next)."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit with the sweep", daemon=True).start()


def run_jobs(jobs: Sequence[Job], workers: int, episode: Callable[[Job], dict[str, Any]] = run_job,
             desc: str = "bench") -> list[dict[str, Any]]:
    """``episode(job)`` for every job on a spawn process pool, results in job order.

    An episode that raises is a failed result (``run_job`` already turns its exceptions into
    one). A worker that dies breaks the pool for every job in flight; those jobs run again one at
    a time, each in a pool of its own, so only the job that kills its worker is blamed. Workers
    end with the sweep (``exit_with``)."""
    ctx = multiprocessing.get_context("spawn")  # EGL contexts and MuJoCo do not survive fork
    results: dict[int, dict[str, Any]] = {}
    again: list[int] = []
    watch = {"initializer": exit_with, "initargs": (os.getpid(),)}
    with threads_per_worker(workers), ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx, **watch) as pool:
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
        with ProcessPoolExecutor(max_workers=1, mp_context=ctx, **watch) as pool:
            try:
                results[i] = pool.submit(episode, jobs[i]).result()
            except Exception as exc:  # BrokenProcessPool again: this job kills its worker
                results[i] = failed_metrics(jobs[i], exc)
    return [results[i] for i in range(len(jobs))]


def run_bench(plan: Sequence[tuple[str, Method]], seeds: Sequence[int], out: Path, overrides: Sequence[str] = (),
              workers: int = 2, backend: str = "process", address: str | None = None,
              resume: bool = False) -> list[dict[str, Any]]:
    """Every (task, method, seed) episode of ``plan`` on ``backend`` ("process": a local pool of
    ``workers``; "ray": Ray tasks on ``address``, or on a local instance of ``workers`` CPUs).
    ``resume``: an episode whose folder in ``out`` is whole and of the same resolved configuration
    (``runner.finished``) is read back instead of run, so a sweep that was stopped goes on where it
    was; episodes that raised outside the loop (no metrics.json) or whose settings could not run
    run again. A seed or a (task, method) given twice is a ConfigError.

    Rows come in plan order, then seed order. ``out`` receives the episode folders
    (``runner.run_dir``), results.csv, summary.md, summary.json, a figure per task and
    failures.txt with the traceback of every episode that raised or whose worker died (on a Ray
    cluster, ``out`` must be a filesystem the workers share for the episode folders and figures).
    An episode that fails is a failed row with its reason; the sweep goes on."""
    if not seeds:
        raise ConfigError("bench: no seeds to run")
    _refuse_repeats("bench", seeds)
    repeated = [f"{task} {method.name}" for (task, method), n in
                Counter((task, method.for_task(task)) for task, method in plan).items() if n > 1]
    if repeated:
        raise ConfigError(f"bench: {', '.join(repeated)} comes more than once in the plan (its episodes would "
                          "be run and counted twice)")
    if backend not in BACKENDS:
        raise ConfigError(f"bench: unknown backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ConfigError(f"bench: --address {address!r} names a Ray cluster; it needs --backend ray")
    out = output_folder(Path(out).absolute(), "bench")  # before the sweep; Ray workers start elsewhere
    jobs: list[Job] = [(task, m, s, tuple(overrides), str(out)) for task, m in plan for s in seeds]
    done = {i: m for i, job in enumerate(jobs) if resume and (m := _finished(job)) is not None}
    todo = [job for i, job in enumerate(jobs) if i not in done]
    for task, method, seed, _, _ in todo:  # an episode that raises before writing leaves nothing stale
        clear_results(run_dir(out, ResolvedRun(task, method.for_task(task), seed, {})))
    desc = "bench " + ",".join(dict.fromkeys(task for task, _ in plan))
    if done:
        tqdm.write(f"{desc}: {len(done)} of {len(jobs)} episodes read back from {out} (--resume)")
    if not todo:
        ran = []
    elif backend == "ray":
        from shapeservo.bench.ray_backend import run_jobs_ray

        ran = run_jobs_ray(todo, workers, address=address, desc=desc)
    else:
        ran = run_jobs(todo, workers, desc=desc)
    fresh = iter(ran)
    results = [done[i] if i in done else next(fresh) for i in range(len(jobs))]
    crashed = [m for m in results if "traceback" in m]
    failures = out / "failures.txt"
    if crashed:
        failures.write_text("".join(
            f"== {m['task']} {method_name(m)} seed {m['seed']}: {m['failure_reason']}\n"
            f"{m['traceback']}\n" for m in crashed))
    else:
        failures.unlink(missing_ok=True)  # a stale one from an earlier sweep into the same folder
    rows = [row_of(m) for m in results]
    write_report(rows, out, overrides)
    return rows


def _finished(job: Job) -> dict[str, Any] | None:
    """``runner.finished`` of the job's episode, when its metrics give a report row (``readable``)
    and are a result: an episode whose settings could not run (``configuration_failure``: an extra
    since installed, a detector since trained) runs again."""
    task, method, seed, overrides, out = job
    metrics = finished(Path(out), resolve(task, method, seed, overrides))
    if metrics is None or not readable(metrics) or configuration_failure(metrics):
        return None
    return metrics


def run_sweep(task: str, methods: Sequence[Method], seeds: Sequence[int], out: Path,
              overrides: Sequence[str] = (), workers: int = 2) -> list[dict[str, Any]]:
    """One task's ``methods`` (unnamed stages: the task's default) over ``seeds`` on the process
    pool: ``run_bench`` of that plan."""
    plan = list(dict.fromkeys((task, m.for_task(task)) for m in methods))
    return run_bench(plan, seeds, out, overrides, workers)
