"""Extended FPFH speed (000 IV-A) on one synthetic bent sheet of 2048 points with Open3D normals,
side by side in one run: ours (``extended_fpfh``, vectorised NumPy) against a plain per-point
Python loop of the same definition (they must agree to 1e-9) and against Open3D's
``compute_fpfh_feature`` on the same points and normals. Open3D computes a different thing (one
33-bin FPFH per point, from its neighbours) where ours is one global 135-bin histogram about the
centroid; the ratio says what the global feature costs next to the usual local one. The normals
(Open3D, oriented to the camera), which both need, are timed apart.

Usage: python benchmarks/fpfh_speed.py [--out results/bench/fpfh_speed.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d

from shapeservo.cloud_ops import estimate_normals
from shapeservo.features.fpfh_pca import FpfhPcaConfig, extended_fpfh

CAMERA = np.array([0.0, -0.6, 1.4])


def bent_sheet(rng: np.random.Generator) -> np.ndarray:
    """(2048, 3): a 0.4 x 0.2 m sheet on a 64 x 32 grid, bent z = 0.8 + 2 x^2 and twisted, 1 mm jitter."""
    x, y = np.meshgrid(np.linspace(-0.2, 0.2, 64), np.linspace(-0.1, 0.1, 32))
    x, y = x.ravel(), y.ravel()
    pts = np.stack([x, y, 0.8 + 2.0 * x**2 + 0.5 * x * y], axis=1)
    return pts + rng.uniform(-1e-3, 1e-3, pts.shape)


def _cross(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def loop_extended_fpfh(points: np.ndarray, normals: np.ndarray, bins: int = 45) -> np.ndarray:
    """The same definition as ``extended_fpfh``, one point at a time in plain Python (no checks)."""
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    c = tuple(points.mean(axis=0))
    mean = normals.mean(axis=0)
    n_c = tuple(mean / np.linalg.norm(mean))
    hist = [0.0] * (3 * bins)
    increment = 100.0 / (len(points) - 1)
    for p, n in zip(points.tolist(), normals.tolist()):
        dp = (p[0] - c[0], p[1] - c[1], p[2] - c[2])
        dist = math.sqrt(_dot(dp, dp))
        if dist == 0.0:
            continue
        d = (dp[0] / dist, dp[1] / dist, dp[2] / dist)
        cos_source, cos_target = _dot(n_c, d), _dot(n, d)
        if abs(cos_source) < abs(cos_target):  # the target's normal makes the smaller angle: swap
            u, t, d, phi = n, n_c, (-d[0], -d[1], -d[2]), -cos_target
        else:
            u, t, phi = n_c, n, cos_source
        v = _cross(d, u)
        v_norm = math.sqrt(_dot(v, v))
        if v_norm == 0.0:
            continue
        v = (v[0] / v_norm, v[1] / v_norm, v[2] / v_norm)
        w = _cross(u, v)
        theta, alpha = math.atan2(_dot(w, t), _dot(u, t)), _dot(v, t)
        for part, (value, low, high) in enumerate([(theta, -math.pi, math.pi), (alpha, -1.0, 1.0), (phi, -1.0, 1.0)]):
            index = min(max(math.floor(bins * (value - low) / (high - low)), 0), bins - 1)
            hist[part * bins + index] += increment
    return np.array(hist)


def with_normals(points: np.ndarray, radius: float, max_nn: int) -> o3d.geometry.PointCloud:
    """An Open3D cloud of ``points`` (N, 3) with its normals estimated and oriented to CAMERA."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    cloud.orient_normals_towards_camera_location(CAMERA)
    return cloud


def timings_ms(fn: Callable[[], object], repeats: int) -> dict[str, float]:
    """Median and 95th percentile of ``repeats`` calls, in ms."""
    fn()  # warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    ms = np.array(times) * 1e3
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "repeats": repeats}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/bench/fpfh_speed.json"))
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    cfg = FpfhPcaConfig()
    points = bent_sheet(np.random.default_rng(0))
    normals = estimate_normals(points, cfg.normal_radius, cfg.normal_max_nn, CAMERA)

    ours = extended_fpfh(points, normals, cfg.bins)
    reference = loop_extended_fpfh(points, normals, cfg.bins)
    difference = float(np.max(np.abs(ours - reference)))
    if difference > 1e-9:
        raise SystemExit(f"extended_fpfh and the per-point loop disagree by {difference:g}")

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    fpfh_search = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * cfg.normal_radius, max_nn=100)

    results = {
        "cpu_count": os.cpu_count(),
        "numpy": np.__version__,
        "open3d": o3d.__version__,
        "points": len(points),
        "bins": 3 * cfg.bins,
        "max_abs_difference_vs_loop": difference,
        "normals (open3d, radius 0.02 m, 30 nn, oriented to the camera)": timings_ms(
            lambda: estimate_normals(points, cfg.normal_radius, cfg.normal_max_nn, CAMERA), args.repeats),
        "extended_fpfh (ours)": timings_ms(lambda: extended_fpfh(points, normals, cfg.bins), args.repeats),
        "per-point python loop": timings_ms(lambda: loop_extended_fpfh(points, normals, cfg.bins), 10),
        "open3d compute_fpfh_feature (per-point 33-bin, radius 0.1 m, 100 nn)": timings_ms(
            lambda: o3d.pipelines.registration.compute_fpfh_feature(cloud, fpfh_search), 20),
        "open3d normals + compute_fpfh_feature": timings_ms(
            lambda: o3d.pipelines.registration.compute_fpfh_feature(
                with_normals(points, cfg.normal_radius, cfg.normal_max_nn), fpfh_search), 20),
        "normals + extended_fpfh (ours)": timings_ms(
            lambda: extended_fpfh(points, estimate_normals(points, cfg.normal_radius, cfg.normal_max_nn, CAMERA),
                                  cfg.bins), args.repeats),
    }
    ours_ms = results["extended_fpfh (ours)"]["median_ms"]
    results["speedup vs loop (median)"] = results["per-point python loop"]["median_ms"] / ours_ms
    results["speedup vs open3d normals + fpfh, normals included (median)"] = (
        results["open3d normals + compute_fpfh_feature"]["median_ms"]
        / results["normals + extended_fpfh (ours)"]["median_ms"])
    results["speedup vs open3d fpfh (median)"] = (
        results["open3d compute_fpfh_feature (per-point 33-bin, radius 0.1 m, 100 nn)"]["median_ms"] / ours_ms)
    text = json.dumps(results, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
