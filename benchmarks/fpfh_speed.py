"""Extended FPFH speed (000 IV-A) on one synthetic bent sheet of 2048 points with Open3D normals,
side by side in one run: ours (``extended_fpfh``, vectorised NumPy) against a plain per-point
Python loop of the same definition (they must give the same count in every bin) and against
Open3D's ``compute_fpfh_feature`` on the same points and normals. Open3D computes a different
thing (one 33-bin FPFH per point, from its neighbours) where ours is one global 135-bin histogram
about the centroid; the ratio says what the global feature costs next to the usual local one. The
normals (Open3D, oriented to the camera), which both need, are timed apart, and so is the whole
fpfh-pca feature (``FpfhPcaFeature()`` on a percept: normals, histogram, PCA projection, fitted on
40 bent and twisted sheets).

The machine is shared and its load changes from second to second, so every function runs in each
of ``--rounds`` rounds, in a new random order each round (after one untimed call, the fast ones 5
times back to back, the slow ones once): all of them see the same load. Reported: median and 95th
percentile per call (ms), ratios of medians, and the loop-to-ours ratio per round (its spread
shows how far the load moved the ratio).

Usage: python benchmarks/fpfh_speed.py [--out results/bench/fpfh_speed.json] [--rounds 60]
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
from shapeservo.features.fpfh_pca import FpfhPcaConfig, FpfhPcaFeature, extended_fpfh
from shapeservo.types import CameraIntrinsics, Frame, Percept, PointCloud

CAMERA = np.array([0.0, -0.6, 1.4])
FAST_CALLS_PER_ROUND = 5
# names of the timed functions, as they appear in the JSON
NORMALS = "normals (open3d, radius 0.02 m, 30 nn, oriented to the camera)"
OURS = "extended_fpfh (ours)"
LOOP = "per-point python loop"
OPEN3D_FPFH = "open3d compute_fpfh_feature (per-point 33-bin, radius 0.1 m, 100 nn)"
OPEN3D_BOTH = "open3d normals + compute_fpfh_feature"
OURS_BOTH = "normals + extended_fpfh (ours)"
FEATURE = "fpfh-pca feature, default config (normals + extended_fpfh + PCA projection)"


def bent_sheet(rng: np.random.Generator, bend: float = 2.0, twist: float = 0.5) -> np.ndarray:
    """(2048, 3): a 0.4 x 0.2 m sheet on a 64 x 32 grid, z = 0.8 + bend x^2 + twist x y, 1 mm jitter."""
    x, y = np.meshgrid(np.linspace(-0.2, 0.2, 64), np.linspace(-0.1, 0.1, 32))
    x, y = x.ravel(), y.ravel()
    pts = np.stack([x, y, 0.8 + bend * x**2 + twist * x * y], axis=1)
    return pts + rng.uniform(-1e-3, 1e-3, pts.shape)


def _cross(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def loop_extended_fpfh(points: np.ndarray, normals: np.ndarray, bins: int = 45) -> np.ndarray:
    """The same definition as ``extended_fpfh``, one point at a time in plain Python (no checks):
    PCL's ``computePairFeatures`` of (centroid, normalised mean normal) and each (p_i, n_i), step by
    step as PCL writes it, binned as its VFH. tests/test_fpfh_pca.py checks ours against it."""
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


def percept_of(points: np.ndarray) -> Percept:
    """``points`` (N, 3) as a percept seen from a camera at CAMERA (the feature orients normals to it)."""
    pose = np.eye(4)
    pose[:3, 3] = CAMERA
    frame = Frame(depth=np.zeros((4, 4)), intrinsics=CameraIntrinsics.from_fovy(4, 4, 45.0), T_world_cam=pose)
    return Percept(frame=frame, cloud=PointCloud(points))


def interleaved_ms(functions: dict[str, tuple[Callable[[], object], int]], rounds: int,
                   rng: np.random.Generator) -> dict[str, list[list[float]]]:
    """Per function, per round, the durations (ms) of its calls: each round runs every function
    (name -> (fn, calls per round)) once in a new random order, each as one untimed call and then its
    timed calls back to back (timing a 0.1 ms function right after a 50 ms Open3D one would time
    the caches that Open3D emptied and its spinning OpenMP threads, not the function)."""
    times: dict[str, list[list[float]]] = {name: [] for name in functions}
    for _ in range(rounds):
        for name in rng.permutation(list(functions)):
            fn, calls = functions[name]
            fn()
            durations = []
            for _ in range(calls):
                start = time.perf_counter()
                fn()
                durations.append((time.perf_counter() - start) * 1e3)
            times[name].append(durations)
    return times


def summary(per_round: list[list[float]]) -> dict[str, float]:
    """Median and 95th percentile (ms) of all calls, and their number."""
    ms = np.concatenate(per_round)
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "calls": int(ms.size)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/bench/fpfh_speed.json"))
    parser.add_argument("--rounds", type=int, default=60)
    args = parser.parse_args()
    load_before = os.getloadavg()
    cfg = FpfhPcaConfig()
    rng = np.random.default_rng(0)
    points = bent_sheet(rng)
    normals = estimate_normals(points, cfg.normal_radius, cfg.normal_max_nn, CAMERA)

    ours = extended_fpfh(points, normals, cfg.bins)
    reference = loop_extended_fpfh(points, normals, cfg.bins)
    difference = float(np.max(np.abs(ours - reference)))
    increment = 100.0 / (len(points) - 1)
    if difference > 1e-9 or not np.array_equal(np.rint(ours / increment), np.rint(reference / increment)):
        raise SystemExit(f"extended_fpfh and the per-point loop disagree by {difference:g}")

    feature = FpfhPcaFeature(cfg)
    feature.fit([percept_of(bent_sheet(rng, rng.uniform(-3.0, 3.0), rng.uniform(-1.0, 1.0))) for _ in range(40)])
    percept = percept_of(points)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    fpfh_search = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * cfg.normal_radius, max_nn=100)

    def ours_both() -> np.ndarray:
        return extended_fpfh(points, estimate_normals(points, cfg.normal_radius, cfg.normal_max_nn, CAMERA), cfg.bins)

    def open3d_both() -> o3d.pipelines.registration.Feature:
        return o3d.pipelines.registration.compute_fpfh_feature(
            with_normals(points, cfg.normal_radius, cfg.normal_max_nn), fpfh_search)

    fast = FAST_CALLS_PER_ROUND
    times = interleaved_ms({
        NORMALS: (lambda: estimate_normals(points, cfg.normal_radius, cfg.normal_max_nn, CAMERA), fast),
        OURS: (lambda: extended_fpfh(points, normals, cfg.bins), fast),
        LOOP: (lambda: loop_extended_fpfh(points, normals, cfg.bins), 1),
        OPEN3D_FPFH: (lambda: o3d.pipelines.registration.compute_fpfh_feature(cloud, fpfh_search), 1),
        OPEN3D_BOTH: (open3d_both, 1),
        OURS_BOTH: (ours_both, fast),
        FEATURE: (lambda: feature(percept), fast),
    }, args.rounds, np.random.default_rng(1))

    stats = {name: summary(per_round) for name, per_round in times.items()}
    per_round_ratio = [loop[0] / float(np.median(o)) for loop, o in zip(times[LOOP], times[OURS])]
    results = {
        "cpu_count": os.cpu_count(),
        "load_average_1min_before_after": [load_before[0], os.getloadavg()[0]],
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS", "unset"),
        "numpy": np.__version__,
        "open3d": o3d.__version__,
        "points": len(points),
        "bins": 3 * cfg.bins,
        "rounds": args.rounds,
        "max_abs_difference_vs_loop": difference,
        **stats,
        "speedup vs loop (median)": stats[LOOP]["median_ms"] / stats[OURS]["median_ms"],
        "speedup vs loop per round (p10, p50, p90)": [float(q) for q in np.percentile(per_round_ratio, [10, 50, 90])],
        "speedup vs open3d normals + fpfh, normals included (median)": (
            stats[OPEN3D_BOTH]["median_ms"] / stats[OURS_BOTH]["median_ms"]),
        "speedup vs open3d fpfh (median)": stats[OPEN3D_FPFH]["median_ms"] / stats[OURS]["median_ms"],
        "fpfh-pca feature p95 <= 5 ms": stats[FEATURE]["p95_ms"] <= 5.0,
    }
    text = json.dumps(results, indent=2)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
