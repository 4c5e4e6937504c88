"""Broyden Jacobian: a least-squares start from exploration, then rank-1 secant updates.

J <- J + alpha (ds - J du) du^T / (du^T du)   (Broyden's "good" update, 001's baseline [26])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.errors import NotFitted
from shapeservo.models.jacobian import JacobianModel, least_squares_jacobian
from shapeservo.types import as_array


@dataclass(frozen=True)
class BroydenConfig:
    """step: alpha; updates skip motions shorter than ``min_motion`` m (feature noise dominates them)."""

    step: float = 0.1
    min_motion: float = 1e-3
    damping: float = 1e-2


class BroydenJacobian(JacobianModel):
    """DeformationModel with a constant-rank-1-updated Jacobian J (m, n)."""

    config_class = BroydenConfig

    def __init__(self, cfg: BroydenConfig | None = None) -> None:
        self.cfg = cfg or BroydenConfig()
        super().__init__(self.cfg.damping)

    def fit(self, ds: np.ndarray, du: np.ndarray) -> None:
        ds, du = self._samples(ds, du)
        self.J = least_squares_jacobian(ds, du)

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        if self.J is None:
            raise NotFitted("BroydenJacobian: fit it on exploration samples first")
        ds = as_array("ds", ds, (self.J.shape[0],), finite=True)
        du = as_array("du", du, (self.J.shape[1],), finite=True)
        norm2 = float(du @ du)
        if norm2 < self.cfg.min_motion**2:
            return
        self.J = self.J + self.cfg.step * np.outer(ds - self.J @ du, du) / norm2
