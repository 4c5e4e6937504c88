"""Resampling a cloud to exactly N points (001 V-C)."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput


def resample(points: np.ndarray, n: int, rng: np.random.Generator, jitter: float = 5e-4) -> np.ndarray:
    """Exactly ``n`` points: a random subset when there are more, else all of them plus random
    duplicates moved by Gaussian noise of ``jitter`` m (001 V-C: 0.5 mm). (M, 3) -> (n, 3)."""
    m = len(points)
    if m == 0:
        raise BadInput("resample: the cloud is empty")
    if m >= n:
        return points[np.sort(rng.choice(m, size=n, replace=False))]
    extra = points[rng.integers(0, m, size=n - m)] + rng.normal(0.0, jitter, size=(n - m, 3))
    return np.concatenate([points, extra])
