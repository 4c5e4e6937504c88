"""Polyline helpers shared by the curve features."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput


def resample_by_arc_length(polyline: np.ndarray, k: int) -> np.ndarray:
    """k points equally spaced in arc length along ``polyline`` (P, 3), both ends included. -> (k, 3)."""
    if len(polyline) < 2:
        raise BadInput(f"arc-length resampling needs at least 2 polyline points, got {len(polyline)}")
    if k < 2:
        raise BadInput(f"arc-length resampling needs k >= 2, got {k}")
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if not 0 < arc[-1] < np.inf:
        raise BadInput(f"arc-length resampling: the polyline's length must be positive and finite, got {arc[-1]}")
    targets = np.linspace(0.0, arc[-1], k)
    return np.stack([np.interp(targets, arc, polyline[:, i]) for i in range(3)], axis=1)


def orient(points: np.ndarray, axis: np.ndarray, previous: np.ndarray | None, ambiguity: float) -> np.ndarray:
    """Return ``points`` (k, 3) or its reverse so the first point has the smaller projection on
    ``axis``; when the two ends project within ``ambiguity`` m of each other, keep the direction
    closest to ``previous`` (k, 3) instead, so the order stays consistent from frame to frame."""
    first, last = points[0] @ axis, points[-1] @ axis
    if abs(first - last) < ambiguity and previous is not None and previous.shape == points.shape:
        keep = np.linalg.norm(points - previous) <= np.linalg.norm(points[::-1] - previous)
        return points if keep else points[::-1].copy()
    return points if first <= last else points[::-1].copy()


def smooth_polyline(polyline: np.ndarray, passes: int) -> np.ndarray:
    """``passes`` of a (1, 2, 1) / 4 filter over the interior vertices of ``polyline`` (P, 3); the
    ends stay. Lateral zig-zag between noisy vertices would otherwise lengthen the arc."""
    out = np.array(polyline, dtype=float)
    for _ in range(passes):
        out[1:-1] = 0.25 * out[:-2] + 0.5 * out[1:-1] + 0.25 * out[2:]
    return out
