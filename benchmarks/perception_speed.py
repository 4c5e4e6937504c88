"""Back-projection speed, ours (NumPy on the masked pixels) against Open3D's
``PointCloud.create_from_depth_image`` on the same rendered frame, reported as a ratio.

Usage: python benchmarks/perception_speed.py --out results/bench
Writes perception_speed.json; both implementations must agree on the points (checked).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from shapeservo.perception.backproject import backproject
from shapeservo.tasks.rope_reshape import RopeReshapeTask


def best_of(fn, repeats: int = 50) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("results/bench"))
    args = parser.parse_args()
    task = RopeReshapeTask(seed=0)
    frame = task.camera.capture()
    task.close()
    mask = frame.segmentation == 1
    K = frame.intrinsics
    depth_masked = np.where(mask, frame.depth, 0.0).astype(np.float32)
    o3d_intr = o3d.camera.PinholeCameraIntrinsic(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
    extrinsic = np.linalg.inv(frame.T_world_cam)

    def ours() -> np.ndarray:
        return backproject(frame.depth, K, frame.T_world_cam, mask)

    def reference() -> np.ndarray:
        img = o3d.geometry.Image(depth_masked)
        cloud = o3d.geometry.PointCloud.create_from_depth_image(img, o3d_intr, extrinsic, depth_scale=1.0,
                                                               depth_trunc=10.0)
        return np.asarray(cloud.points)

    a, b = ours(), reference()
    agree = len(a) == len(b) and float(np.abs(np.sort(a, axis=0) - np.sort(b, axis=0)).max()) < 1e-5
    t_ours, t_ref = best_of(ours), best_of(reference)
    result = {"points": len(a), "ours_ms": t_ours, "open3d_ms": t_ref, "speedup_vs_open3d": t_ref / t_ours,
              "agree_within_10um": agree}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "perception_speed.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
