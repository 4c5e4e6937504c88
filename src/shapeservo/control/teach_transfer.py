"""002's teach-and-transfer controller: plan the forces once from the start and desired clouds
with the teach-and-transfer model, then execute them with the hand (002 III-C)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots.press import PressConfig, PressExecutor
from shapeservo.types import Force


@dataclass(frozen=True)
class TeachTransferConfig:
    """press: how each planned force is executed (``robots/press.py``)."""

    press: PressConfig = field(default_factory=PressConfig)


class TeachTransfer:
    """Controller protocol for a hand (command space "force") and a cloud feature (s: stacked
    points). At the first tick it asks ``model.plan(start cloud, desired cloud)`` for the forces
    (a model without ``plan`` is a BadInput), then each tick returns the press executor's command
    for the measured q; once every press is done, zero (hand still, fingers open). ``forces``:
    the plan, once made."""

    config_class = TeachTransferConfig

    def __init__(self, cfg: TeachTransferConfig | None = None) -> None:
        self.cfg = cfg or TeachTransferConfig()
        self.forces: list[Force] | None = None

    def reset(self, s0: np.ndarray, s_goal: np.ndarray, t0: float) -> None:
        if len(s0) % 3 or len(s_goal) % 3:
            raise BadInput("teach-transfer: s must stack 3-d points (a cloud feature)")
        self._start, self._goal = np.reshape(s0, (-1, 3)), np.reshape(s_goal, (-1, 3))
        self._last_t = t0
        self.forces = None
        self._executor = PressExecutor(self.cfg.press)

    def __call__(self, s: np.ndarray, q: np.ndarray, t: float, model: Any) -> np.ndarray:
        if len(q) != 7:
            raise BadInput(f"teach-transfer: needs a hand's 7-component state (TCP, yaw, 3 forces), got {len(q)}")
        if self.forces is None:
            if not hasattr(model, "plan"):
                raise BadInput(f"teach-transfer: model {type(model).__name__} cannot plan forces (use teach-library)")
            self.forces = list(model.plan(self._start, self._goal))
            self._executor.start(self.forces, self._start.mean(axis=0), float(self._start[:, 2].max()))
        dt, self._last_t = max(t - self._last_t, 0.0), t
        return self._executor(q, dt)
