"""What the online-trained torch models share: seeded initial weights (dnn, enn) and, for a network
trained by a torch optimiser (enn; dnn writes its steps out and keeps its own), the snapshot of
weights and optimiser state that undoes an update which diverged."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """torch's global generator seeded with ``seed`` inside the block, restored after it."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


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
