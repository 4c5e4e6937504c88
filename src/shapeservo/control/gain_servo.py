"""Gain servo: u = -lambda J^+ (s - s*), the servo law of paper 000 III (dp^m = Z(eta dx))."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.control import saturate
from shapeservo.errors import BadInput, NotFitted
from shapeservo.models import DeformationModel
from shapeservo.types import as_array


@dataclass(frozen=True)
class GainServoConfig:
    """gain: lambda (1/s); max_speed: the saturation of max |u_i| (m/s or rad/s)."""

    gain: float = 1.0
    max_speed: float = 0.05

    def __post_init__(self) -> None:
        if not (self.gain > 0 and self.max_speed > 0):
            raise BadInput("gain-servo: gain and max_speed must be positive")


class GainServo:
    """Controller: asks the model for the motion that shrinks the error at rate lambda."""

    config_class = GainServoConfig

    def __init__(self, cfg: GainServoConfig | None = None) -> None:
        self.cfg = cfg or GainServoConfig()
        self._goal: np.ndarray | None = None

    def reset(self, s0: np.ndarray, s_goal: np.ndarray, t0: float) -> None:
        self._goal = as_array("s_goal", s_goal, (None,), finite=True)
        as_array("s0", s0, self._goal.shape, finite=True)

    def __call__(self, s: np.ndarray, q: np.ndarray, t: float, model: DeformationModel) -> np.ndarray:
        if self._goal is None:
            raise NotFitted("gain-servo: call reset(s0, s_goal, t0) first")
        s = as_array("s", s, self._goal.shape, finite=True)
        u = model.command(s, q, -self.cfg.gain * (s - self._goal))
        return saturate(np.asarray(u, dtype=float), self.cfg.max_speed)
