"""Durations as whole numbers of physics steps (no mujoco import: ``builder`` checks a run's control
rate against its task's timestep with it before anything is built)."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput


def whole_steps(seconds: float, timestep: float) -> int:
    """Number of ``timestep`` s physics steps in ``seconds``, which must be a whole multiple of it
    (a control tick of 1 ms on a 2 ms step would silently last 2 ms and double every time)."""
    if not np.isfinite(seconds) or seconds <= 0:
        raise BadInput(f"duration must be a positive number of seconds, got {seconds}")
    n = int(round(seconds / timestep))
    if n < 1 or abs(n * timestep - seconds) > 1e-6 * max(seconds, timestep):
        raise BadInput(f"duration {seconds:g} s is not a whole number of {timestep:g} s physics steps; "
                       f"choose loop.rate_hz so that 1/rate_hz is a multiple of the timestep")
    return n
