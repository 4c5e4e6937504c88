"""Sliding-window linear model: J re-fitted by least squares on the last ``window`` samples
(the "linear model" paper 000 compares its DNN against)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from shapeservo.models.jacobian import JacobianModel, least_squares_jacobian


@dataclass(frozen=True)
class SlidingWindowConfig:
    window: int = 60
    min_motion: float = 1e-3
    ridge: float = 1e-6
    damping: float = 1e-2


class SlidingWindowLinear(JacobianModel):
    """DeformationModel ds = J du with J the ridge least-squares fit to the recent samples."""

    config_class = SlidingWindowConfig

    def __init__(self, cfg: SlidingWindowConfig | None = None) -> None:
        self.cfg = cfg or SlidingWindowConfig()
        super().__init__(self.cfg.damping)
        self._ds: deque[np.ndarray] = deque(maxlen=self.cfg.window)
        self._du: deque[np.ndarray] = deque(maxlen=self.cfg.window)

    def fit(self, ds: np.ndarray, du: np.ndarray) -> None:
        ds, du = self._samples(ds, du)
        self._ds.clear()
        self._du.clear()
        self._ds.extend(ds)
        self._du.extend(du)
        self._refit()

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        ds, du = self._samples(np.atleast_2d(ds), np.atleast_2d(du))
        if float(du[0] @ du[0]) < self.cfg.min_motion**2:
            return
        self._ds.append(ds[0])
        self._du.append(du[0])
        self._refit()

    def _refit(self) -> None:
        self.J = least_squares_jacobian(np.array(self._ds), np.array(self._du), self.cfg.ridge)
