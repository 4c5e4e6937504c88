"""Point-cloud operations shared by every stage, on (N, 3) arrays, through Open3D."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from shapeservo.errors import BadInput


def _o3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.require(points, np.float64, ["C", "W"])))


def remove_statistical_outliers(points: np.ndarray, neighbours: int = 20, std_ratio: float = 3.0) -> np.ndarray:
    """Drop points whose mean distance to ``neighbours`` neighbours exceeds mean + std_ratio * std.

    points: (N, 3) -> (M, 3), M <= N (001 V-C: 20-30 neighbours, 3.0 std).
    """
    if len(points) <= neighbours:
        return points
    _, kept = _o3d_cloud(points).remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    return points[np.asarray(kept, dtype=int)]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) -> (M, 3): the centroid of the points in every occupied ``voxel`` m cell."""
    if not voxel > 0:
        raise BadInput(f"voxel size must be positive, got {voxel}")
    if len(points) == 0:
        return points
    return np.asarray(_o3d_cloud(points).voxel_down_sample(voxel).points)
