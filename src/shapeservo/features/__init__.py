"""Shape features s = Q(points) read from a Percept (000 IV, 001 III, 003 III)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from shapeservo.types import ObjectInfo, Percept


class Feature(Protocol):
    """``fit`` learns from example percepts (a no-op for analytic features); ``__call__`` -> (m,).

    dim: m. point_dim / unit: s stacks m / point_dim points of point_dim components in ``unit``
    (3, "m" for 3-d points; 1, "" for a dimensionless vector), which the metrics read to report a
    per-point error. ``reset(info)`` starts an episode: it forgets every frame-to-frame state and
    takes the object's facts (radius, label) from the task. learned: whether ``fit`` learns from
    data (then a user of the feature outside the loop, the env or ``dataset collect``, fits it on an
    exploration before reading any feature). A feature may set ``ordered = False`` when s stacks
    an unordered set of points (a cloud, 002): the loop then measures its error as a Chamfer
    distance and checks no per-point jump.
    """

    dim: int
    learned: bool
    point_dim: int
    unit: str

    def reset(self, info: ObjectInfo) -> None: ...

    def fit(self, percepts: Sequence[Percept]) -> None: ...

    def __call__(self, percept: Percept) -> np.ndarray: ...
