"""An independent check of the hard limits: wraps the real robot, below Safety, and measures every
command that reaches it once the task is built (exploration, returns, holds and servo alike; the
task's own start and goal motions at build time go through Safety but before the audit)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.robots import Robot
from shapeservo.robots.safety import angular_velocity, reached
from shapeservo.types import CommandSpace, RobotState


@dataclass
class LimitAudit:
    """Robot protocol over ``robot`` that forwards everything and records, over every ``apply``:
    the largest |u_i| / velocity_limit_i, the largest distance (m) by which the actuator target
    after the command (q_target + u dt, or q + u dt; over dt + coast_s and with a rotation vector
    turned exactly: :func:`~shapeservo.robots.safety.reached`) or the measured q lay outside the
    workspace box, and the largest separation (m) of the two target points against ``max_separation``. On
    a hand's force axes (CommandSpace.force_axes) the command is a setpoint: its rate is its
    change per second, and how far (N) it lay beyond the fingertip force limit is kept apart. On a
    rotation vector's (CommandSpace.rotation_axes) the rate is the angular velocity the robot
    turns at, and the exact turn's midpoint counts too. A non-finite target or rate counts as a
    non-finite command."""

    robot: Robot
    commands: int = 0
    max_velocity_ratio: float = 0.0
    max_target_excess_m: float = 0.0
    max_measured_excess_m: float = 0.0
    max_separation_m: float = 0.0
    max_force_excess_n: float = 0.0
    non_finite: int = 0

    @property
    def command_space(self) -> CommandSpace:
        return self.robot.command_space

    def state(self) -> RobotState:
        return self.robot.state()

    def apply(self, u: np.ndarray, dt: float) -> None:
        space = self.robot.command_space
        state = self.robot.state()
        u = np.asarray(u, dtype=float)
        self.commands += 1
        if not np.all(np.isfinite(u)):
            self.non_finite += 1
        else:
            base = state.q_target if state.q_target is not None else state.q
            target, rate, moved = reached(space, base, u, dt), u.copy(), space.velocity_axes
            forces, turn = list(space.force_axes), list(space.rotation_axes)
            target[forces], rate[forces] = u[forces], (u[forces] - base[forces]) / dt  # setpoints: their change
            if turn:  # what the robot turns at, and the exact turn's midpoint too (its path bends)
                rate[turn] = angular_velocity(base[turn], u[turn])
                midway = reached(space, base, u, dt, share=0.5)
                self.max_target_excess_m = max(self.max_target_excess_m, _box_excess(midway, space, moved))
            if not (np.all(np.isfinite(target)) and np.all(np.isfinite(rate))):
                self.non_finite += 1
            self.max_velocity_ratio = max(self.max_velocity_ratio, float(np.max(np.abs(rate) / space.velocity_limit)))
            self.max_target_excess_m = max(self.max_target_excess_m, _box_excess(target, space, moved))
            self.max_measured_excess_m = max(self.max_measured_excess_m, _box_excess(state.q, space, moved))
            if forces:
                self.max_force_excess_n = max(self.max_force_excess_n, _box_excess(target, space, ~moved))
            if space.max_separation is not None:
                self.max_separation_m = max(self.max_separation_m, float(np.linalg.norm(target[:3] - target[3:])))
        self.robot.apply(u, dt)

    def stop(self) -> None:
        self.robot.stop()

    def report(self) -> dict[str, float | int | None]:
        """The measured maxima, with the limits they are held against and whether they held."""
        space = self.robot.command_space
        return {
            "commands": self.commands,
            "non_finite_commands": self.non_finite,
            "max_velocity_ratio": self.max_velocity_ratio,
            "max_target_workspace_excess_m": self.max_target_excess_m,
            "max_measured_workspace_excess_m": self.max_measured_excess_m,
            "max_separation_m": self.max_separation_m if space.max_separation is not None else None,
            "separation_limit_m": space.max_separation,
            "max_force_excess_n": self.max_force_excess_n if space.force_axes else None,
            "within_limits": self.within_limits,
        }

    @property
    def within_limits(self) -> bool:
        """No non-finite command, no |u_i| above its limit (1e-9 relative), no target outside the
        box or beyond the separation limit by more than 1 µm, no force setpoint beyond its limit."""
        space = self.robot.command_space
        over = [self.non_finite > 0, self.max_velocity_ratio > 1 + 1e-9, self.max_target_excess_m > 1e-6,
                self.max_force_excess_n > 1e-9]
        if space.max_separation is not None:
            over.append(self.max_separation_m > space.max_separation + 1e-6)
        return not any(over)


def _box_excess(q: np.ndarray, space: CommandSpace, axes: np.ndarray) -> float:
    """How far ``q`` (n,) lies outside the box of ``space`` on the ``axes`` (n,) bool; 0 inside."""
    if not axes.any():
        return 0.0
    return float(max(np.max((q - space.position_upper)[axes]), np.max((space.position_lower - q)[axes]), 0.0))
