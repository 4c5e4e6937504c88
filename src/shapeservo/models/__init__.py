"""Deformation models: how a motion du of the robot changes the feature s (000 III, 001 IV)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from shapeservo.types import ExplorationBatch


class DeformationModel(Protocol):
    """Learns ds = f(s, q, du) online and inverts it.

    fit: the exploration's settled states (``batch.s`` (M+1, m), ``batch.q`` (M+1, n); their
    differences ``batch.ds``, ``batch.du``). observe: one sample per control tick.
    command: the motion du (n,) expected to produce ``ds_wanted`` (m,) from state (s, q).
    """

    def fit(self, batch: ExplorationBatch) -> None: ...

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None: ...

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray: ...


class JacobianDeformationModel(DeformationModel, Protocol):
    """A model linear in du around the current state: ds = J(s, q) du."""

    def jacobian(self, s: np.ndarray, q: np.ndarray) -> np.ndarray: ...
