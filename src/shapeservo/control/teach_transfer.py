"""002's teach-and-transfer controller: plan the forces once from the start and desired clouds
with the teach-and-transfer model, then execute them with the hand (002 III-C)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shapeservo.errors import BadInput, NotFitted, PlanFailed, ShapeServoError
from shapeservo.robots.press import PressConfig, PressExecutor
from shapeservo.types import Force, as_array, check_number


@dataclass(frozen=True)
class TeachTransferConfig:
    """press: how each planned force is executed (``robots/press.py``). lowest: the lowest press
    height above the start cloud's bottom (m): the fingertips (18 mm spheres on the default
    hand) must close above the table, not on it (a transfer 5 mm low once ground finger 3 into
    the table at 18 N). clip_height: keep each press within the start cloud's heights and
    ``lowest`` above its bottom (off where a fixture hides the side, so the cloud shows only the
    top and its bottom is not the table's: dough-square-v0's mould; the taught heights stand)."""

    press: PressConfig = field(default_factory=PressConfig)
    lowest: float = 0.02
    clip_height: bool = True

    def __post_init__(self) -> None:
        check_number("controller.lowest", self.lowest, at_least=0)


def within_height(force: Force, cloud: np.ndarray, lowest: float = 0.0) -> Force:
    """``force`` with its point's height clipped into the height range of ``cloud`` (N, 3), at
    least ``lowest`` m above its bottom (at most its top): a press above or below the object
    would close the fingers on nothing (or on each other), one too low on the table."""
    top = float(cloud[:, 2].max())
    z = float(np.clip(force.point[2], min(float(cloud[:, 2].min()) + lowest, top), top))
    return Force(np.array([force.point[0], force.point[1], z]), force.direction, force.magnitude)


class TeachTransfer:
    """Controller protocol for a hand (command space "force") and a cloud feature (s: stacked
    points). At the first tick it asks ``model.plan(start cloud, desired cloud)`` for the forces
    (a model without ``plan``, or a plan that fails, is PlanFailed: the episode ends saying so;
    each force's height is kept within the start cloud's, ``lowest`` above its bottom, unless
    ``clip_height`` is off),
    then each tick returns the press executor's command for the measured q; once every press is
    done, zero (hand still, fingers open). ``forces``: the plan, once made."""

    config_class = TeachTransferConfig
    plans_with = ("teach-library",)  # the models that can plan its forces (any other: PlanFailed)
    uses_command = False  # plans with model.plan, never asks for a velocity command

    def __init__(self, cfg: TeachTransferConfig | None = None) -> None:
        self.cfg = cfg or TeachTransferConfig()
        self.forces: list[Force] | None = None
        self._start: np.ndarray | None = None
        self._executor: PressExecutor | None = None  # started on the plan, once made

    def reset(self, s0: np.ndarray, s_goal: np.ndarray, t0: float) -> None:
        s0 = as_array("teach-transfer s0", s0, (None,), finite=True)
        s_goal = as_array("teach-transfer s_goal", s_goal, (None,), finite=True)
        if len(s0) % 3 or len(s_goal) % 3 or not len(s0) or not len(s_goal):
            raise BadInput("teach-transfer: s must stack 3-d points (a cloud feature)")
        check_number("teach-transfer t0", t0)
        self._start, self._goal = s0.reshape(-1, 3), s_goal.reshape(-1, 3)
        self._last_t = float(t0)
        self.forces, self._executor = None, None

    def __call__(self, s: np.ndarray, q: np.ndarray, t: float, model: Any) -> np.ndarray:
        q = as_array("teach-transfer q (a hand's TCP x, y, z, yaw and 3 finger forces)", q, (7,), finite=True)
        check_number("teach-transfer t", t)
        if self._start is None:
            raise NotFitted("teach-transfer: reset(s0, s_goal, t0) first")
        if self._executor is None:
            self._plan(model)
        dt, self._last_t = max(t - self._last_t, 0.0), t
        return self._executor(q, dt)

    def _plan(self, model: Any) -> None:
        """Plan the forces with ``model`` and start the press executor on them; PlanFailed, nothing
        kept, when the model cannot plan, its plan fails, or the hand cannot press a planned force
        (the same clouds would fail again on every tick)."""
        if not hasattr(model, "plan"):
            raise PlanFailed(f"teach-transfer: model {type(model).__name__} cannot plan forces (use teach-library)")
        try:
            planned = model.plan(self._start, self._goal)
        except ShapeServoError as exc:
            raise PlanFailed(f"teach-transfer: no plan: {type(exc).__name__}: {exc}") from exc
        forces = [within_height(f, self._start, self.cfg.lowest) for f in planned] if self.cfg.clip_height \
            else list(planned)
        executor = PressExecutor(self.cfg.press)
        try:
            executor.start(forces, self._start.mean(axis=0), float(self._start[:, 2].max()))
        except BadInput as exc:
            raise PlanFailed(f"teach-transfer: the plan cannot be pressed: {exc}") from exc
        self._executor, self.forces = executor, forces
