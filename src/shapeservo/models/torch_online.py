"""What the online-trained torch models share: seeded initial weights (dnn, enn), one intra-op
thread for their calls, and, for a network trained by a torch optimiser (enn; dnn writes its steps
out and keeps its own), the snapshot of weights and optimiser state that undoes an update which
diverged."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import ParamSpec, TypeVar

import torch

P = ParamSpec("P")
R = TypeVar("R")


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """torch's global generator seeded with ``seed`` inside the block, restored after it."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def on_one_thread(method: Callable[P, R]) -> Callable[P, R]:
    """``method`` run with torch's intra-op threads set to one, the caller's count restored after.

    The online models' networks are tiny (tens of units, batches of tens): a second thread speeds
    none of their operations, but torch's OpenMP pool, once woken, spins after each call and takes
    a core from the loop's Open3D stages (normals, the outlier filter), whose own pool it is not.
    On sheet-bend-v0 (`shapeservo perf`, 2 cores, four runs beside the code before it) the dnn's
    update + command fell from 2.13 to 1.68 ms p95 and fpfh-pca from 6.11 to 5.66 (means;
    docs/benchmarks.md, "Per-stage latency"). The same operations run, so the results are the same
    bit for bit.
    """

    @functools.wraps(method)
    def wrapped(*args: P.args, **kwargs: P.kwargs) -> R:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return method(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)

    return wrapped


Snapshot = tuple[torch.Tensor, list[dict[str, torch.Tensor]]]


class OnlineNet:
    """A network's parameters ``params`` and optimiser ``optim`` (set by the subclass)."""

    params: list[torch.nn.Parameter]
    optim: torch.optim.Optimizer

    def snapshot(self) -> Snapshot:
        """Copies of the weights (flat) and of the optimiser's per-weight state, for ``restore``."""
        weights = torch.nn.utils.parameters_to_vector(self.params).detach()  # a new tensor
        return weights, [{k: v.clone() for k, v in self.optim.state[p].items()} for p in self.params]

    def restore(self, saved: Snapshot) -> None:
        """Put back a ``snapshot``."""
        weights, states = saved
        with torch.no_grad():
            torch.nn.utils.vector_to_parameters(weights, self.params)
        for p, state in zip(self.params, states):
            self.optim.state[p] = state

    def finite(self) -> bool:
        """Whether every weight is finite."""
        return bool(torch.isfinite(torch.nn.utils.parameters_to_vector(self.params)).all())
