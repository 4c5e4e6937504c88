"""Controllers: the servo law that turns feature error into a robot command."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from shapeservo.models import DeformationModel


class Controller(Protocol):
    """``reset`` once per episode; ``__call__`` -> u (n,) in the robot's command space.

    A controller that bounds the error s - s_goal (ppc's funnels) also has ``funnel(t) ->
    (lower (m,), upper (m,))``; the loop records it every tick (EpisodeLog.funnel)."""

    def reset(self, s0: np.ndarray, s_goal: np.ndarray, t0: float) -> None: ...

    def __call__(self, s: np.ndarray, q: np.ndarray, t: float, model: DeformationModel) -> np.ndarray: ...


def saturate(u: np.ndarray, limit: float) -> np.ndarray:
    """Scale ``u`` (n,) down uniformly so that max |u_i| <= limit, keeping its direction."""
    peak = float(np.max(np.abs(u))) if u.size else 0.0
    return u * (limit / peak) if peak > limit else u
