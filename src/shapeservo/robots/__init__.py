"""Robots and cameras behind the loop's Protocols; Safety wraps any Robot."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from shapeservo.types import CommandSpace, Frame, RobotState


class Robot(Protocol):
    """``apply(u, dt)`` executes command u (command_space.dim,) for dt seconds and returns after.

    ``state()`` reports q (and q_target / grasped where the robot knows them); ``stop()`` makes
    the robot hold where it is and may be called any number of times, stopped or not.
    """

    command_space: CommandSpace

    def state(self) -> RobotState: ...

    def apply(self, u: np.ndarray, dt: float) -> None: ...

    def stop(self) -> None: ...


class Camera(Protocol):
    def capture(self) -> Frame: ...
