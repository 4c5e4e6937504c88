"""Saturated proportional twist: u = clip(gain (d - d_ref), -max_speed, max_speed) per axis, the tool
velocity law of paper 003 III-D (a CNN's estimate d of the human-robot displacement, 5 cm/s, 7 Hz)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput, NotFitted, StagesMismatch
from shapeservo.models import DeformationModel
from shapeservo.types import as_array, check_number


@dataclass(frozen=True)
class TwistServoConfig:
    """gain: the proportional gain (1/s); max_speed: the saturation of every |u_i| (m/s; 003 III-D: 0.05)."""

    gain: float = 1.0
    max_speed: float = 0.05

    def __post_init__(self) -> None:
        check_number("twist-servo.gain", self.gain, above=0)
        check_number("twist-servo.max_speed", self.max_speed, above=0)


class TwistServo:
    """Controller of 003 III-D: the tool twist in the tool frame from the displacement error alone.

    s: the estimated displacement d (m,) from the tool to the human's hands, in the tool frame;
    s_goal: the reference d_ref (m,). u (n,) = clip(gain (d - d_ref), -max_speed, max_speed), n = m:
    when d is longer than d_ref the tool moves along +d, towards the human, which shortens d. It
    needs no deformation model (the ``model`` argument is ignored; pair it with model "none"); the
    robot turns the tool-frame twist into its base frame (003's R_tool^base).
    """

    config_class = TwistServoConfig
    uses_command = False  # never asks the model for a command: runs with model "none"

    def __init__(self, cfg: TwistServoConfig | None = None) -> None:
        self.cfg = cfg or TwistServoConfig()
        self._goal: np.ndarray | None = None

    def reset(self, s0: np.ndarray, s_goal: np.ndarray, t0: float) -> None:
        """s0, s_goal: (m,) finite, m >= 1."""
        goal = as_array("s_goal", s_goal, (None,), finite=True)
        if len(goal) == 0:
            raise BadInput("twist-servo: s_goal has no components")
        as_array("s0", s0, goal.shape, finite=True)
        self._goal = goal

    def __call__(self, s: np.ndarray, q: np.ndarray, t: float, model: DeformationModel) -> np.ndarray:
        """u (n,) for s (m,) finite and q (n,) with n = m (only q's length is read); ``model`` is ignored."""
        if self._goal is None:
            raise NotFitted("twist-servo: call reset(s0, s_goal, t0) first")
        s = as_array("s", s, self._goal.shape, finite=True)
        q = as_array("q", q, (None,))
        if q.shape != self._goal.shape:
            raise StagesMismatch(f"twist-servo answers one twist component per displacement axis: the feature has "
                                 f"{len(self._goal)}, the robot's command {len(q)} (pair it with a displacement "
                                 "feature of the command's length, as ply-comanip-v0's)")
        limit = self.cfg.max_speed
        with np.errstate(over="ignore"):  # an error too large for floats is inf, which the clip bounds
            error_rate = self.cfg.gain * (s - self._goal)
        # per axis, not control.saturate's uniform scaling: 003 III-D saturates "in every direction",
        # so an axis far from its reference does not slow the others down
        return np.clip(error_rate, -limit, limit)
