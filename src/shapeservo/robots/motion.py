"""Point-to-point motions of any Robot through velocity commands (exploration, resets, goals)."""

from __future__ import annotations

import numpy as np

from shapeservo.control import saturate
from shapeservo.errors import BadInput
from shapeservo.robots import Robot


def move_to(robot: Robot, q_target: np.ndarray, speed: float, dt: float = 0.1, tol: float = 2e-4,
            timeout: float = 30.0) -> None:
    """Drive q to ``q_target`` (n,) with commands of max |u_i| <= ``speed``; raises BadInput when
    the target is not reached within ``timeout`` s (out of the workspace, say)."""
    q_target = np.asarray(q_target, dtype=float)
    for _ in range(int(np.ceil(timeout / dt))):
        error = q_target - robot.state().q
        if np.max(np.abs(error)) < tol:
            return
        robot.apply(saturate(error / dt, speed), dt)
    raise BadInput(f"move_to: target {q_target} not reached within {timeout} s")


def hold(robot: Robot, seconds: float, dt: float = 0.1) -> None:
    """Send zero commands for ``seconds`` (lets a deformable object settle)."""
    zero = np.zeros(robot.command_space.dim)
    for _ in range(int(round(seconds / dt))):
        robot.apply(zero, dt)
