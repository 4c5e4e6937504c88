"""Point-to-point motions of any Robot through velocity commands (exploration, resets, goals)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from shapeservo.control import saturate
from shapeservo.errors import BadInput
from shapeservo.robots import Robot

MOVE_TOL = 2e-4  # how close (in q's unit) move_to comes to its target
MOVE_TIMEOUT_S = 30.0


def move_to(robot: Robot, q_target: np.ndarray, speed: float, dt: float = 0.1, tol: float = MOVE_TOL,
            timeout: float = MOVE_TIMEOUT_S, until: str = "measured", each: Callable[[], None] | None = None) -> None:
    """Drive q to ``q_target`` (n,) with commands of max |u_i| <= ``speed``; raises BadInput when
    the target is not reached within ``timeout`` s (out of the workspace, say). ``each()`` runs
    before every command (a tracker following the object through the motion).

    until: "measured", done when the measured q is within ``tol`` (the actuators' targets lead it
    past ``q_target`` by their tracking lag, which a limit of the command space may cut short);
    "target", done when the actuators' target is (the measured q where the robot reports none)."""
    if until not in ("measured", "target"):
        raise BadInput(f"move_to: until must be 'measured' or 'target', got {until!r}")
    q_target = np.asarray(q_target, dtype=float)
    for _ in range(int(np.ceil(timeout / dt))):
        state = robot.state()
        at = state.q_target if until == "target" and state.q_target is not None else state.q
        error = q_target - at
        if np.max(np.abs(error)) < tol:
            return
        if each is not None:
            each()
        robot.apply(saturate(error / dt, speed), dt)
    raise BadInput(f"move_to: target {q_target} not reached within {timeout} s")


def hold(robot: Robot, seconds: float, dt: float = 0.1, each: Callable[[], None] | None = None) -> None:
    """Send zero commands for ``seconds`` (lets a deformable object settle); ``each()`` runs before
    every one."""
    zero = np.zeros(robot.command_space.dim)
    for _ in range(int(round(seconds / dt))):
        if each is not None:
            each()
        robot.apply(zero, dt)
