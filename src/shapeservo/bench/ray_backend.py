"""The sweep's jobs as Ray tasks (``shapeservo bench --backend ray``; ``pip install 'shapeservo[ray]'``).

Each job runs the same ``sweep.run_job`` as the process pool does, one CPU per task, writing the
same episode folders; the driver gathers the metrics. Without an address a local Ray instance is
started that talks over loopback only (no dashboard, no usage stats) and is shut down afterwards.
On a cluster, every node needs shapeservo installed, and the output folder should be a shared
filesystem for the episode folders to land in one place.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import ModuleType
from typing import Any

from tqdm import tqdm

from shapeservo.bench.sweep import Job, failed_metrics, run_job
from shapeservo.extras import require

# read by ray when it is imported, so set before: no usage report; a local instance on loopback
# (Ray binds to the host's address unless told it is not part of a cluster)
_RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0"}
_LOCAL_RAY_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
_ANSI = re.compile(r"\x1b\[[0-9;]*m")  # Ray colours the task name in a task's error text


def import_ray(local: bool) -> ModuleType:
    """The ray module, imported with the environment above (``local``: for a local instance);
    ConfigError naming the extra when ray is not installed."""
    for key, value in {**_RAY_ENV, **(_LOCAL_RAY_ENV if local else {})}.items():
        os.environ.setdefault(key, value)
    require("bench --backend ray", "ray")
    import ray

    return ray


@contextmanager
def ray_instance(workers: int, address: str | None = None) -> Iterator[ModuleType]:
    """Ray, initialised for the block: the instance this process already holds (it wins over
    ``address``), the cluster at ``address``, or a new local instance of ``workers`` CPUs, which
    is shut down afterwards as a cluster connection is."""
    ray = import_ray(local=address is None)
    if ray.is_initialized():
        yield ray
        return
    if address is None:
        ray.init(address="local", num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING)
    else:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    try:
        yield ray
    finally:
        ray.shutdown()


def run_jobs_ray(jobs: Sequence[Job], workers: int, episode: Callable[[Job], dict[str, Any]] = run_job,
                 desc: str = "bench", address: str | None = None) -> list[dict[str, Any]]:
    """``episode(job)`` for every job as a Ray task, results in job order.

    A task is never retried: one whose worker dies (WorkerCrashedError, OutOfMemoryError) or that
    raises is a failed result naming the error, with its traceback for failures.txt."""
    with ray_instance(workers, address) as ray:
        remote = ray.remote(num_cpus=1, max_retries=0)(episode)
        index = {remote.remote(job): i for i, job in enumerate(jobs)}
        results: dict[int, dict[str, Any]] = {}
        pending = list(index)
        with tqdm(total=len(jobs), desc=desc, unit="episode") as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = index[ref]
                    try:
                        results[i] = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # the episode raised: its error, the remote traceback
                        results[i] = {**failed_metrics(jobs[i], exc.cause), "traceback": _ANSI.sub("", str(exc))}
                    except ray.exceptions.RayError as exc:
                        results[i] = failed_metrics(jobs[i], exc)
                    bar.update()
    return [results[i] for i in range(len(jobs))]
