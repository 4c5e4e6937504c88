"""Sampling and grouping of PointNet++ set abstraction (the encoder of 001 IV-A, eq. 2), done
outside the network on NumPy arrays so the indices of a cloud can be computed once and cached.

Each level samples centres among the previous level's points by farthest-point sampling and
groups, around every centre, its k nearest points within a radius (a ball query). The network
(:mod:`shapeservo.features.keypoint_net`) only gathers by these indices.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from shapeservo.cloud_ops import checked_points
from shapeservo.errors import BadInput
from shapeservo.types import as_array, check_number


def farthest_point_sample(points: np.ndarray, count: int, ordered: bool = True) -> np.ndarray:
    """(count,) int64 indices into ``points`` (N, 3) by farthest-point sampling from the point
    farthest from the centroid, in the order chosen (``ordered``; else sorted by index, which is
    all a set-abstraction level needs, its result being the same for any order of its centres):
    the result of ``cloud_ops.farthest_point_indices``, through Open3D's sampler. Where two points are equally far
    but for rounding (a regular lattice) the two may take different ones: Open3D compares squared
    distances, the reference their roots. BadInput for a wrong shape, non-finite values or fewer
    than ``count`` distinct points."""
    check_number("farthest-point sampling: count", count, integer=True, at_least=1)
    pts = checked_points(points, "farthest-point sampling", minimum=count)
    unique, first_of_unique = _distinct_rows(pts)
    if len(unique) < count:
        raise BadInput(f"farthest-point sampling: {len(unique)} distinct points, need at least {count}")
    first = int(np.argmax(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    chosen = np.asarray(cloud.farthest_point_down_sample(int(count), start_index=first).points)
    # Open3D returns the chosen points as copies, sorted by index: find their indices exactly, the
    # first of equal points as the reference's argmax picks, then recover the order of choice.
    _, row = cKDTree(unique, balanced_tree=False).query(chosen, k=1)  # unbalanced: as exact, a fifth faster to build
    indices = first_of_unique[row]
    if not ordered:
        return np.sort(indices)
    return indices[_order_of_choice(pts[indices], int(np.flatnonzero(indices == first)[0]))]


def _distinct_rows(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows (U, 3) of ``points`` (N, 3) and (U,) the lowest index of each; a stable
    lexicographic sort, a quarter of the time of ``np.unique(axis=0)``."""
    order = np.lexsort(points.T[::-1])
    ordered = points[order]
    starts = np.ones(len(points), dtype=bool)
    starts[1:] = np.any(ordered[1:] != ordered[:-1], axis=1)
    return ordered[starts], order[starts]


def _order_of_choice(subset: np.ndarray, start: int) -> np.ndarray:
    """(S,) the order in which farthest-point sampling from ``start`` picks the points of ``subset``
    (S, 3), sorted by index in the cloud. Each pick of FPS on the whole cloud is its farthest point,
    the first of equals, so also the first farthest of the subset: FPS on the subset alone repeats
    the picks in their order. Squared distances summed x, y, z as Open3D's, so ties fall alike."""
    x, y, z = subset.T
    distances, dy, dz = x[:, None] - x, y[:, None] - y, z[:, None] - z
    distances *= distances  # in place, axis by axis: a seventh of the time of an (S, S, 3) array
    distances += dy * dy
    distances += dz * dz
    order = np.empty(len(subset), dtype=np.int64)
    order[0] = start
    nearest = distances[start].copy()
    for i in range(1, len(subset)):
        order[i] = nearest.argmax()
        np.minimum(nearest, distances[order[i]], out=nearest)
    return order


def ball_query(points: np.ndarray, centres: np.ndarray, radius: float, k: int) -> np.ndarray:
    """(M, k) int64: for each of ``centres`` (M, 3), the indices of its k nearest ``points`` (P, 3)
    within ``radius``, nearest first. A centre with fewer than k in range is padded with its nearest
    point (PointNet++'s padding), so one with none in range gets its nearest point k times."""
    check_number("ball query: radius", radius, above=0)
    check_number("ball query: k", k, integer=True, at_least=1)
    pts = checked_points(points, "ball query: points", minimum=1)
    ctr = checked_points(centres, "ball query: centres")
    found = min(k, len(pts))
    dist, idx = cKDTree(pts, balanced_tree=False).query(ctr, k=found)
    dist, idx = dist.reshape(len(ctr), found), idx.reshape(len(ctr), found)  # k = 1 gives (M,)
    idx = np.where(dist <= radius, idx, idx[:, :1]).astype(np.int64)
    return np.concatenate([idx, np.repeat(idx[:, :1], k - found, axis=1)], axis=1)


@dataclass(frozen=True)
class Level:
    """One set-abstraction level: centres (M,) int64 indices into the previous level's points (the
    input cloud for level 0); neighbours (M, k) int64 indices into the same points."""

    centres: np.ndarray
    neighbours: np.ndarray

    def __post_init__(self) -> None:
        centres = as_array("Level.centres", self.centres, (None,), np.int64)
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "neighbours", as_array("Level.neighbours", self.neighbours, (len(centres), None),
                                                        np.int64))


def hierarchy(
    points: np.ndarray,
    counts: Sequence[int] = (256, 64, 16),
    radii: Sequence[float] = (0.15, 0.3, 0.6),
    k: int = 16,
) -> tuple[Level, ...]:
    """The set-abstraction levels of ``points`` (N, 3): level 0 samples ``counts[0]`` centres among
    ``points`` and groups k neighbours within ``radii[0]`` among them; level i does the same among
    level i-1's centre points. ``counts`` must strictly decrease, with counts[0] <= N."""
    try:
        counts, radii = tuple(counts), tuple(radii)
    except TypeError as exc:
        raise BadInput(f"hierarchy: counts and radii must be sequences, got {counts!r}, {radii!r}") from exc
    if not counts or len(counts) != len(radii):
        raise BadInput(f"hierarchy: counts {counts} and radii {radii} must be non-empty and of equal length")
    for i, (count, radius) in enumerate(zip(counts, radii)):
        check_number(f"hierarchy: counts[{i}]", count, integer=True, at_least=1)
        check_number(f"hierarchy: radii[{i}]", radius, above=0)
    if any(a <= b for a, b in zip(counts, counts[1:])):
        raise BadInput(f"hierarchy: counts must strictly decrease, got {counts}")
    check_number("hierarchy: k", k, integer=True, at_least=1)
    level_points = checked_points(points, "hierarchy", minimum=counts[0])
    levels = []
    for count, radius in zip(counts, radii):
        centres = farthest_point_sample(level_points, count, ordered=False)  # the network ignores their order
        levels.append(Level(centres, ball_query(level_points, level_points[centres], radius, k)))
        level_points = level_points[centres]
    return tuple(levels)
