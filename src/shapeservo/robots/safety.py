"""Safety: wraps any Robot; per-axis velocity saturation, a workspace box, zero on bad input.

The command actually sent satisfies |u_i| <= velocity_limit_i and keeps q + u dt inside
[position_lower, position_upper]; a non-finite or mis-shaped command becomes zero and an event.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots import Robot
from shapeservo.types import CommandSpace, RobotState


@dataclass(frozen=True)
class SafetyEvent:
    time: float
    kind: str
    detail: str


def safe_command(u: np.ndarray, q: np.ndarray, dt: float, space: CommandSpace) -> tuple[np.ndarray, list[str]]:
    """The command Safety sends for ``u`` at ``q`` over ``dt`` s, and what it changed (kinds).

    u: (n,) any values (NaN included); q: (n,) current coordinates. Returns u_safe (n,) finite.
    """
    notes: list[str] = []
    u = np.asarray(u, dtype=float)
    if u.shape != (space.dim,) or not np.all(np.isfinite(u)):
        return np.zeros(space.dim), ["non_finite_or_bad_shape"]
    limit = space.velocity_limit
    clipped = np.clip(u, -limit, limit)
    if np.any(clipped != u):
        notes.append("velocity_saturated")
    # stay inside the box: q + u dt in [lower, upper]; outside already, only motions back in pass
    lo = np.minimum((space.position_lower - q) / dt, 0.0)
    hi = np.maximum((space.position_upper - q) / dt, 0.0)
    boxed = np.clip(clipped, lo, hi)
    if np.any(boxed != clipped):
        notes.append("workspace_limited")
    return boxed, notes


@dataclass
class Safety:
    """A Robot that forwards to ``robot`` only commands within its command space's limits."""

    robot: Robot
    events: list[SafetyEvent] = field(default_factory=list)

    @property
    def command_space(self) -> CommandSpace:
        return self.robot.command_space

    def state(self) -> RobotState:
        return self.robot.state()

    def apply(self, u: np.ndarray, dt: float) -> np.ndarray:
        """Send the safe version of ``u`` for ``dt`` s; returns what was sent (n,)."""
        if not (np.isfinite(dt) and dt > 0):
            raise BadInput(f"Safety.apply: dt must be a positive number of seconds, got {dt}")
        state = self.robot.state()
        sent, notes = safe_command(u, state.q, dt, self.command_space)
        self.events.extend(SafetyEvent(state.stamp, n, f"requested {np.asarray(u).tolist()}") for n in notes)
        self.robot.apply(sent, dt)
        return sent

    def stop(self) -> None:
        self.robot.stop()
