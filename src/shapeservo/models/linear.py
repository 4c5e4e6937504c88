"""Sliding-window linear model: J re-fitted by least squares on the last ``window`` samples
(the "linear model" paper 000 compares its DNN against)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from shapeservo.models.jacobian import JacobianModel, least_squares_jacobian
from shapeservo.types import ExplorationBatch, check_number


@dataclass(frozen=True)
class SlidingWindowConfig:
    """The last ``window`` samples; motions shorter than ``min_motion`` m are skipped; ``ridge``
    regularises the fit, ``damping`` the inversion."""

    window: int = 60
    min_motion: float = 1e-3
    ridge: float = 1e-6
    damping: float = 1e-2

    def __post_init__(self) -> None:
        check_number("linear.window", self.window, integer=True, at_least=2)
        check_number("linear.min_motion", self.min_motion, at_least=0)
        check_number("linear.ridge", self.ridge, at_least=0)
        check_number("linear.damping", self.damping, at_least=0)


class SlidingWindowLinear(JacobianModel):
    """DeformationModel ds = J du with J the ridge least-squares fit to the recent samples."""

    config_class = SlidingWindowConfig

    def __init__(self, cfg: SlidingWindowConfig | None = None) -> None:
        self.cfg = cfg or SlidingWindowConfig()
        super().__init__(self.cfg.damping)
        self._ds: deque[np.ndarray] = deque(maxlen=self.cfg.window)
        self._du: deque[np.ndarray] = deque(maxlen=self.cfg.window)

    def fit(self, batch: ExplorationBatch) -> None:
        """J from the last ``window`` of the exploration's differences ds (M, m), du (M, n)."""
        ds, du = self._samples(batch)
        w = self.cfg.window
        self.J = least_squares_jacobian(ds[-w:], du[-w:], self.cfg.ridge)
        self._ds = deque(ds[-w:], maxlen=w)
        self._du = deque(du[-w:], maxlen=w)

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """Add the sample ds (m,), du (n,) and re-fit; on BadInput the window and J stay."""
        ds, du = self._motion(ds, du)
        if float(du @ du) < self.cfg.min_motion**2:
            return
        w = self.cfg.window
        self.J = least_squares_jacobian(np.array([*self._ds, ds][-w:]), np.array([*self._du, du][-w:]), self.cfg.ridge)
        self._ds.append(ds)
        self._du.append(du)
