"""The torch state an offline training runs in: the same seed gives the same weights, and the
caller's torch state is left as it was."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def reproducible() -> Iterator[None]:
    """Inside the block, torch's deterministic algorithms are on and its global CPU generator is a
    fork the training may seed and draw from; after it, both are the caller's again."""
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        with torch.random.fork_rng(devices=[]):
            yield
    finally:
        torch.use_deterministic_algorithms(previous)
