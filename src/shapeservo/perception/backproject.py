"""Depth back-projection with pinhole intrinsics and the camera pose, and its inverse, projection."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import CameraIntrinsics


def backproject(
    depth: np.ndarray, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray, mask: np.ndarray
) -> np.ndarray:
    """World points of the masked pixels with a valid depth.

    depth: (H, W) m along the optical axis; mask: (H, W) bool; T_world_cam: (4, 4), OpenCV axes.
    p_cam = d * ((u - cx) / fx, (v - cy) / fy, 1); p_world = R p_cam + t. Returns (N, 3).
    """
    if depth.shape != mask.shape:
        raise BadInput(f"backproject: depth {depth.shape} and mask {mask.shape} differ in shape")
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise BadInput(f"backproject: depth {depth.shape} does not match the intrinsics' image size")
    valid = mask & np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    z = depth[v, u]
    p_cam = np.stack([(u - intrinsics.cx) * z / intrinsics.fx, (v - intrinsics.cy) * z / intrinsics.fy, z], 1)
    return p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def project(points: np.ndarray, intrinsics: CameraIntrinsics,
            T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z), each (N,): where world ``points`` (N, 3) land in the image (pixels, not rounded)
    and their depth along the optical axis (m), OpenCV axes; the inverse of ``backproject``:
    p_cam = R^T (p_world - t), u = fx x / z + cx, v = fy y / z + cy. A point with z <= 0 (behind
    the camera) gets a meaningless u, v: callers that may meet one check z."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise BadInput(f"project: points must be (N, 3), got {points.shape}")
    cam = (points - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return intrinsics.fx * cam[:, 0] / z + intrinsics.cx, intrinsics.fy * cam[:, 1] / z + intrinsics.cy, z
