"""Distances between point sets (002's measures of how close an achieved shape is to the desired)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from shapeservo.errors import BadInput
from shapeservo.types import as_array

# Coordinates beyond this would overflow the squared distances (and are no shape of this world).
MAX_MAGNITUDE = 1e100


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) the distance from each point of ``a`` (N, D) to its nearest point of ``b`` (M, D);
    BadInput unless both are non-empty sets of real, finite coordinates (at most MAX_MAGNITUDE) of
    the same dimension D >= 1."""
    a, b = (as_array(f"point-set distance: set {k}", v, (None, None), finite=True) for k, v in (("a", a), ("b", b)))
    if a.shape[1] != b.shape[1] or not (len(a) and len(b) and a.shape[1]):
        raise BadInput(f"point-set distance: need two non-empty (N, D) sets, D >= 1, got {a.shape} and {b.shape}")
    if not (np.max(np.abs(a)) <= MAX_MAGNITUDE and np.max(np.abs(b)) <= MAX_MAGNITUDE):
        raise BadInput(f"point-set distance: coordinates beyond {MAX_MAGNITUDE:g}")
    return cKDTree(b).query(a)[0]


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The symmetric Chamfer distance of sets a (N, D) and b (M, D): the mean of the two mean
    nearest-neighbour distances, (mean_a d(a, B) + mean_b d(b, A)) / 2, in the points' unit."""
    return 0.5 * float(np.mean(nearest_distances(a, b)) + np.mean(nearest_distances(b, a)))


def hausdorff_distance(a: np.ndarray, b: np.ndarray) -> float:
    """The Hausdorff distance of sets a (N, D) and b (M, D): max(max_a d(a, B), max_b d(b, A))."""
    return float(max(np.max(nearest_distances(a, b)), np.max(nearest_distances(b, a))))
