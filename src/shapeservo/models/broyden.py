"""Broyden Jacobian: a least-squares start from exploration, then rank-1 secant updates.

J <- J + alpha (ds - J du) du^T / (du^T du)   (Broyden's "good" update, 001's baseline [26])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.models.jacobian import JacobianModel, least_squares_jacobian
from shapeservo.types import ExplorationBatch, check_number


@dataclass(frozen=True)
class BroydenConfig:
    """step: alpha in (0, 1]; updates skip motions shorter than ``min_motion`` m (feature noise
    dominates them); ``damping`` of the inversion."""

    step: float = 0.1
    min_motion: float = 1e-3
    damping: float = 1e-2

    def __post_init__(self) -> None:
        check_number("broyden.step", self.step, above=0, at_most=1)
        check_number("broyden.min_motion", self.min_motion, at_least=0)
        check_number("broyden.damping", self.damping, at_least=0)


class BroydenJacobian(JacobianModel):
    """DeformationModel with a constant-rank-1-updated Jacobian J (m, n)."""

    config_class = BroydenConfig

    def __init__(self, cfg: BroydenConfig | None = None) -> None:
        self.cfg = cfg or BroydenConfig()
        super().__init__(self.cfg.damping)

    def fit(self, batch: ExplorationBatch) -> None:
        """J from the exploration's differences ds (M, m), du (M, n), M >= n."""
        ds, du = self._samples(batch)
        self.J = least_squares_jacobian(ds, du)

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """One secant update from ds (m,) and du (n,); a motion too large to update J finitely is
        rejected with BadInput and J stays."""
        ds, du = self._motion(ds, du)
        with np.errstate(over="ignore", invalid="ignore"):
            norm2 = float(du @ du)
            if norm2 < self.cfg.min_motion**2:
                return
            J = self.J + self.cfg.step * np.outer(ds - self.J @ du, du) / norm2
        if not np.all(np.isfinite(J)):
            raise BadInput(f"broyden: the update from |du| up to {np.abs(du).max():.3g}, "
                           f"|ds| up to {np.abs(ds).max():.3g} overflows the Jacobian")
        self.J = J
