"""Resampling a cloud to exactly N points (001 V-C)."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput

SAMPLINGS = ("random", "stride")


def resample(points: np.ndarray, n: int, rng: np.random.Generator, jitter: float = 5e-4,
             sampling: str = "random") -> np.ndarray:
    """Exactly ``n`` points. "random": a random subset when there are more, else all of them plus
    random duplicates moved by Gaussian noise of ``jitter`` m (001 V-C: 0.5 mm). "stride": the
    points in lexicographic (x, y, z) order taken at evenly spaced ranks (a subset, or duplicates
    when there are fewer), no jitter: the same cloud gives the same points, so a histogram
    feature carries the camera's noise only, not the sampler's. (M, 3) -> (n, 3)."""
    m = len(points)
    if m == 0:
        raise BadInput("resample: the cloud is empty")
    if sampling not in SAMPLINGS:
        raise BadInput(f"resample: sampling must be one of {SAMPLINGS}, got {sampling!r}")
    if sampling == "stride":
        ordered = points[np.lexsort((points[:, 2], points[:, 1], points[:, 0]))]
        return ordered[np.round(np.linspace(0, m - 1, n)).astype(int)]
    if m >= n:
        return points[np.sort(rng.choice(m, size=n, replace=False))]
    extra = points[rng.integers(0, m, size=n - m)] + rng.normal(0.0, jitter, size=(n - m, 3))
    return np.concatenate([points, extra])
