"""Point-cloud operations shared by every stage, on (N, 3) arrays, through Open3D.

Inputs are checked before Open3D sees them, so a bad cloud raises BadInput instead of a bare
Open3D RuntimeError: coordinates must be finite and within MAX_COORDINATE m of the origin.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from shapeservo.errors import BadInput
from shapeservo.types import check_number

# No camera or workspace reaches a kilometre, let alone this; beyond it the cloud is garbage.
MAX_COORDINATE = 1e6
# Open3D indexes voxels with int32 and refuses a grid wider than 2^31 cells; keep a margin.
MAX_VOXELS_PER_AXIS = 2**30


def checked_points(points: np.ndarray, op: str, minimum: int = 0) -> np.ndarray:
    """``points`` as a float64 (N, 3) array; BadInput naming ``op`` unless N >= ``minimum`` and
    every coordinate is finite with |x| <= MAX_COORDINATE m. Complex values are refused (numpy would
    drop the imaginary part with a warning), bools read as 0 and 1, as ``types.as_array``."""
    try:
        pts = np.asarray(points)
        if pts.dtype.kind == "c":
            raise TypeError("complex values")
        pts = pts.astype(np.float64, copy=False)
    except (TypeError, ValueError) as exc:
        raise BadInput(f"{op}: points cannot be read as a float array ({exc})") from exc
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise BadInput(f"{op}: points must have shape (N, 3), got {pts.shape}")
    if len(pts) < minimum:
        raise BadInput(f"{op}: {len(pts)} points, need at least {minimum}")
    if pts.size and not np.all(np.abs(pts) <= MAX_COORDINATE):
        bad = pts[~np.all(np.abs(pts) <= MAX_COORDINATE, axis=1)][0]
        raise BadInput(f"{op}: coordinates must be finite and within {MAX_COORDINATE:g} m, got a point {bad}")
    return pts


def _o3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.require(points, np.float64, ["C", "W"])))


def remove_statistical_outliers(points: np.ndarray, neighbours: int = 20, std_ratio: float = 3.0) -> np.ndarray:
    """Drop points whose mean distance to ``neighbours`` neighbours exceeds mean + std_ratio * std.

    points: (N, 3) -> (M, 3), M <= N (001 V-C: 20-30 neighbours, 3.0 std).
    """
    check_number("outlier filter: neighbours", neighbours, integer=True, at_least=1)
    check_number("outlier filter: std_ratio", std_ratio, above=0)
    points = checked_points(points, "outlier filter")
    if len(points) <= neighbours:
        return points
    _, kept = _o3d_cloud(points).remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    return points[np.asarray(kept, dtype=int)]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) -> (M, 3): the centroid of the points in every occupied ``voxel`` m cell."""
    check_number("voxel size", voxel, above=0)
    points = checked_points(points, "voxel grid")
    if len(points) == 0:
        return points
    extent = float(np.max(np.ptp(points, axis=0)))
    if extent / voxel > MAX_VOXELS_PER_AXIS:
        raise BadInput(f"voxel grid: a {voxel:g} m voxel is too small for a cloud {extent:g} m wide "
                       f"(more than {MAX_VOXELS_PER_AXIS} cells along an axis)")
    return np.asarray(_o3d_cloud(points).voxel_down_sample(voxel).points)


def estimate_normals(points: np.ndarray, radius: float, max_nn: int, towards: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals of ``points`` (N, 3): Open3D's PCA of each point's neighbourhood (at most
    ``max_nn`` neighbours within ``radius`` m), each flipped to face the position ``towards`` (3,)
    (the camera's optical centre), as a depth sensor sees the surface. A point with fewer than
    three neighbours gets Open3D's default (0, 0, 1), flipped likewise."""
    check_number("normals: radius", radius, above=0)
    check_number("normals: max_nn", max_nn, integer=True, at_least=3)
    points = checked_points(points, "normals")
    camera = checked_points(np.atleast_2d(towards), "normals: towards")
    if camera.shape != (1, 3):
        raise BadInput(f"normals: towards must be one position (3,), got shape {np.shape(towards)}")
    if len(points) == 0:
        return np.zeros((0, 3))
    cloud = _o3d_cloud(points)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    cloud.orient_normals_towards_camera_location(camera[0])
    return np.asarray(cloud.normals)


def _check_count(op: str, count: int) -> None:
    """BadInput naming ``op`` unless ``count``, the points to sample, is an integer >= 1."""
    check_number(f"{op}: count", count, integer=True, at_least=1)


def farthest_point_indices(points: np.ndarray, count: int) -> np.ndarray:
    """(count,) indices into ``points`` (N, 3) by farthest-point sampling, starting from the point
    farthest from the centroid (no randomness: the same cloud gives the same choice). BadInput
    unless ``points`` is as :func:`checked_points` accepts and ``count`` an integer >= 1, or when the
    cloud has fewer than ``count`` distinct points."""
    _check_count("farthest_point_indices", count)
    points = checked_points(points, "farthest_point_indices", minimum=count)
    first = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    chosen = [first]
    nearest = np.linalg.norm(points - points[first], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(nearest))
        if not nearest[nxt] > 0:
            raise BadInput(f"farthest_point_indices: fewer than {count} distinct points")
        chosen.append(nxt)
        nearest = np.minimum(nearest, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen)


def farthest_point_subset(points: np.ndarray, count: int) -> np.ndarray:
    """(count, 3) points of ``points`` (N, 3) chosen by farthest-point sampling (Open3D's, 25x the
    speed of ``farthest_point_indices`` on 2048 points), from the point farthest from the
    centroid as ``farthest_point_indices``; BadInput as ``farthest_point_indices``."""
    _check_count("farthest_point_subset", count)
    pts = checked_points(points, "farthest_point_subset", minimum=count)
    if len(np.unique(pts, axis=0)) < count:
        raise BadInput(f"farthest_point_subset: fewer than {count} distinct points")
    first = int(np.argmax(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    return np.asarray(_o3d_cloud(pts).farthest_point_down_sample(int(count), start_index=first).points)
