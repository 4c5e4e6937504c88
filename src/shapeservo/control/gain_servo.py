"""Gain servo: u = -lambda J^+ (s - s*), the servo law of paper 000 III (dp^m = Z(eta dx)), with an
optional dither: a seeded uniform excitation added to every command, so that an online-learned
model keeps receiving motions along every axis (persistent excitation) instead of only along the
servo's own path."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.control import saturate
from shapeservo.errors import BadInput, NotFitted
from shapeservo.models import DeformationModel
from shapeservo.types import as_array, check_number


@dataclass(frozen=True)
class GainServoConfig:
    """gain: lambda (1/s); max_speed: the saturation of max |u_i| (m/s or rad/s); dither: the
    half-width of a uniform excitation added to each axis of every command before the saturation
    (u's unit; 0: none, 000's law); seed: the dither's stream, restarted by every reset."""

    gain: float = 1.0
    max_speed: float = 0.05
    dither: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_number("gain-servo.gain", self.gain, above=0)
        check_number("gain-servo.max_speed", self.max_speed, above=0)
        check_number("gain-servo.dither", self.dither, at_least=0)
        check_number("gain-servo.seed", self.seed, integer=True, at_least=0, at_most=2**63 - 1)


class GainServo:
    """Controller: asks the model for the motion that shrinks the error at rate lambda."""

    config_class = GainServoConfig

    def __init__(self, cfg: GainServoConfig | None = None) -> None:
        self.cfg = cfg or GainServoConfig()
        self._goal: np.ndarray | None = None
        self._rng = np.random.default_rng(self.cfg.seed)

    def reset(self, s0: np.ndarray, s_goal: np.ndarray, t0: float) -> None:
        """s0, s_goal: (m,) finite, m >= 1."""
        goal = as_array("s_goal", s_goal, (None,), finite=True)
        if len(goal) == 0:
            raise BadInput("gain-servo: s_goal has no components")
        as_array("s0", s0, goal.shape, finite=True)
        self._goal = goal
        self._rng = np.random.default_rng(self.cfg.seed)

    def __call__(self, s: np.ndarray, q: np.ndarray, t: float, model: DeformationModel) -> np.ndarray:
        """u (n,) for s (m,) and q (n,): the model's answer plus the dither, saturated to max_speed."""
        if self._goal is None:
            raise NotFitted("gain-servo: call reset(s0, s_goal, t0) first")
        s = as_array("s", s, self._goal.shape, finite=True)
        q = as_array("q", q, (None,), finite=True)
        with np.errstate(over="ignore", invalid="ignore"):
            ds_wanted = -self.cfg.gain * (s - self._goal)
        u = as_array("u (the model's command)", model.command(s, q, ds_wanted), q.shape, finite=True)
        if self.cfg.dither > 0:
            u = u + self._rng.uniform(-self.cfg.dither, self.cfg.dither, size=u.shape)
        return saturate(np.array(u), self.cfg.max_speed)
