"""Shape features s = Q(points) read from a Percept (000 IV, 001 III, 003 III)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from shapeservo.types import Percept


class Feature(Protocol):
    """``fit`` learns from example percepts (a no-op for analytic features); ``__call__`` -> (m,)."""

    dim: int

    def fit(self, percepts: Sequence[Percept]) -> None: ...

    def __call__(self, percept: Percept) -> np.ndarray: ...
