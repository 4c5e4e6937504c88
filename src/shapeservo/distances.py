"""Distances between point sets (002's measures of how close an achieved shape is to the desired)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from shapeservo.errors import BadInput


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) the distance from each point of ``a`` (N, D) to its nearest point of ``b`` (M, D);
    BadInput unless both are non-empty finite sets of the same dimension."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or not len(a) or not len(b):
        raise BadInput(f"point-set distance: need two non-empty (N, D) sets, got {a.shape} and {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise BadInput("point-set distance: the sets must be finite")
    return cKDTree(b).query(a)[0]


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The symmetric Chamfer distance of sets a (N, D) and b (M, D): the mean of the two mean
    nearest-neighbour distances, (mean_a d(a, B) + mean_b d(b, A)) / 2, in the points' unit."""
    return 0.5 * float(np.mean(nearest_distances(a, b)) + np.mean(nearest_distances(b, a)))


def hausdorff_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The Hausdorff distance of sets a (N, D) and b (M, D): max(max_a d(a, B), max_b d(b, A))."""
    return float(max(np.max(nearest_distances(a, b)), np.max(nearest_distances(b, a))))
