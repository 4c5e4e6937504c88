"""Where on the material a point lies: map points near a deformed object back to the object's rest
configuration, to judge whether a keypoint stays on the same part of the object across frames
(001 IV-A, semantic consistency) against the simulator's ground-truth vertices.

Each point is mapped by an affine map deformed -> rest fitted, by weighted least squares, to its
nearest deformed vertices: locally a smooth deformation is affine, so an affine deformation is
inverted exactly and a bend to second order in the neighbourhood's size over the bend radius.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from shapeservo.cloud_ops import MAX_COORDINATE
from shapeservo.errors import BadInput
from shapeservo.types import as_array, check_number

# Singular values of a neighbourhood's spread below this fraction of its largest are treated as
# zero: a rope's vertex chain (1-D) or a cloth's sheet (2-D) says nothing about the map across
# it, and a slightly wrinkled sheet's tiny spread across it would amplify noise into a large,
# wrong slope; the minimum-norm solution leaves those directions out, so only the coordinates
# along the material move with the point.
RCOND = 1e-2


def material_coordinates(points: np.ndarray, deformed: np.ndarray, rest: np.ndarray, neighbours: int = 8) -> np.ndarray:
    """(P, 3) rest-configuration positions (m) of ``points`` (P, 3) near the deformed object.

    deformed: (V, 3) the object's vertices at the frame; rest: (V, 3) the same vertices at rest.
    For each point, its ``neighbours`` nearest deformed vertices x_i (rest positions y_i), weighted
    w_i = exp(-(d_i / h)^2) by their distance d_i with h the distance to the farthest of them
    (the local spacing), give the least-squares affine map y = ybar + A (x - xbar) about the
    weighted means; the point's material position is that map applied to it.
    """
    check_number("material: neighbours", neighbours, integer=True, at_least=1)
    pts = as_array("material: points", points, (None, 3), finite=True)
    deformed = as_array("material: deformed", deformed, (None, 3), finite=True)
    rest = as_array("material: rest", rest, (None, 3), finite=True)
    for name, arr in (("points", pts), ("deformed", deformed), ("rest", rest)):
        if arr.size and not np.max(np.abs(arr)) <= MAX_COORDINATE:  # the tree's squared distances would overflow
            raise BadInput(f"material: {name}: coordinates beyond {MAX_COORDINATE:g} m")
    if len(rest) != len(deformed):
        raise BadInput(f"material: rest has {len(rest)} vertices, expected the {len(deformed)} of deformed")
    if neighbours > len(deformed):
        raise BadInput(f"material: neighbours must be at most the {len(deformed)} vertices, got {neighbours}")
    if len(pts) == 0:
        return np.zeros((0, 3))
    dist, idx = cKDTree(deformed).query(pts, k=[*range(1, neighbours + 1)])
    spacing = dist[:, -1:]
    # all neighbours on the point itself: nothing to tell them apart, weigh them alike
    w = np.exp(-np.divide(dist, spacing, out=np.zeros_like(dist), where=spacing > 0) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    x, y = deformed[idx], rest[idx]  # (P, k, 3)
    x_mean = np.einsum("pk,pkc->pc", w, x)
    y_mean = np.einsum("pk,pkc->pc", w, y)
    root = np.sqrt(w)[:, :, None]
    # batched lstsq: rows sqrt(w_i) (x_i - xbar) A^T = sqrt(w_i) (y_i - ybar), minimum norm past RCOND
    slope_t = np.linalg.pinv(root * (x - x_mean[:, None]), rtol=RCOND) @ (root * (y - y_mean[:, None]))
    return y_mean + np.einsum("pc,pcd->pd", pts - x_mean, slope_t)


def drift(material: np.ndarray) -> np.ndarray:
    """(K,) drift (m) of K keypoints on the material over T frames, material (T, K, 3) their material
    coordinates: the mean over t of ||m_k(t) - mean_t m_k(t)||, zero for a keypoint that stays put."""
    m = as_array("drift: material", material, (None, None, 3), finite=True)
    if len(m) == 0:
        raise BadInput("drift: material has no frames (T = 0), expected at least one")
    return np.linalg.norm(m - m.mean(axis=0), axis=2).mean(axis=0)
