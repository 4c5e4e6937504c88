"""How wide the extended FPFH's basin around a goal is, and how rough the histogram is along a
small motion, for the task's perception and for denser clouds (issue 6: why the servo stalls a
few millimetres from the sponge's goal).

For one task and seed (the task's default method, its perception settings):

- **roughness**: from the start, ``--steps`` settled steps of ``--step`` m (6-D norm) along one
  seeded direction of +-1 per axis; per perception, the histogram h and the pose block's centroid
  (mm) at each step. A cubic in the step index is fitted per component; noise = the RMS norm of
  the residuals, signal = |h_end - h_start|. A servo that follows h meets the noise as local
  minima on its way.
- **basin**: ``--points`` settled points on the straight line in q from the start to the goal's q;
  per perception, |h - h_goal| and |c - c_goal| as fractions of their value at the start, beside the
  ground-truth mean vertex distance (mm, evaluation only). A faithful feature falls in proportion
  to the ground truth; one that stays near 1 until the last millimetres has a narrow basin.

Perceptions: "task" (what fpfh-pca reads in an episode: the task's voxel grid, then exactly
num_points by its resampling), "voxel-2mm" (the same with a 2 mm grid, 4096 points) and "pixels"
(every masked pixel that survives the outlier filter: a 0.1 mm grid, resampled by the stride to
the camera's pixel count and its duplicates removed again). Normals and histogram as
fpfh-pca computes them (its normal radius, neighbours and bins).

Usage: python benchmarks/fpfh_basin.py --task sponge-v0 --seed 0 --out results/bench/fpfh_basin/sponge-v0.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shapeservo.builder import Method, build, resolve
from shapeservo.cloud_ops import estimate_normals
from shapeservo.errors import BadInput
from shapeservo.features.fpfh_pca import extended_fpfh
from shapeservo.perception.depth_pipeline import DepthPerception
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.tasks import mean_vertex_error
from shapeservo.types import Frame

SPEED = 0.05  # m/s of the probe's moves


def perceptions(run: object, pixels: int) -> dict[str, Callable[[Frame], np.ndarray]]:
    """name -> frame -> (N, 3) cloud, for the three perceptions of the module's docstring; ``pixels``
    the camera's pixel count."""
    base = run.configs["perception"]  # type: ignore[attr-defined]
    task = DepthPerception(base)
    dense = DepthPerception(dataclasses.replace(base, voxel=0.002, num_points=4096))
    every = DepthPerception(dataclasses.replace(base, voxel=1e-4, num_points=pixels, sampling="stride"))
    return {"task": lambda f: task(f).points, "voxel-2mm": lambda f: dense(f).points,
            "pixels": lambda f: np.unique(every(f).points, axis=0)}


def readings(frame: Frame, clouds: dict[str, Callable[[Frame], np.ndarray]], feature_cfg: object) -> dict[str, tuple]:
    """name -> (histogram (3 bins,), centroid (3,) in mm) of the frame under each perception."""
    out = {}
    for name, cloud in clouds.items():
        points = cloud(frame)
        normals = estimate_normals(points, feature_cfg.normal_radius, feature_cfg.normal_max_nn,  # type: ignore[attr-defined]
                                   frame.camera_position)
        out[name] = (extended_fpfh(points, normals, feature_cfg.bins), 1e3 * points.mean(axis=0))  # type: ignore[attr-defined]
    return out


def roughness(series: list[np.ndarray]) -> dict[str, float]:
    """Noise (RMS norm of the residuals of a cubic per component), signal |end - start| and their ratio."""
    values = np.asarray(series)
    design = np.vander(np.arange(len(values)), 4)
    coef, *_ = np.linalg.lstsq(design, values, rcond=None)
    noise = float(np.sqrt(np.mean(np.sum((values - design @ coef) ** 2, axis=1))))
    signal = float(np.linalg.norm(values[-1] - values[0]))
    return {"noise": noise, "signal": signal, "snr": signal / noise if noise > 0 else float("inf")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="sponge-v0")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--step", type=float, default=0.0012)
    parser.add_argument("--points", type=int, default=11)
    parser.add_argument("--out", type=Path, default=Path("results/bench/fpfh_basin/sponge-v0.json"))
    args = parser.parse_args()
    run = resolve(args.task, Method(), args.seed, ())
    task = build(run, "task")
    try:
        camera = run.configs["task"].camera
        clouds = perceptions(run, camera.width * camera.height)
        feature_cfg = run.configs["feature"]
        robot = Safety(task.robot)
        goal = task.goal
        if goal.q is None or goal.frame is None:
            raise BadInput(f"fpfh_basin: {args.task}'s goal has no robot coordinate or frame to draw the line to")
        at_goal = readings(goal.frame, clouds, feature_cfg)
        direction = np.random.default_rng(args.seed).choice([-1.0, 1.0], size=robot.command_space.dim)
        direction /= np.linalg.norm(direction)
        start = np.array(task.start_q, dtype=float)
        path: list[dict[str, tuple]] = []
        for k in tqdm(range(args.steps + 1), desc="roughness"):
            move_to(robot, start + args.step * k * direction, SPEED)
            hold(robot, 0.5)
            path.append(readings(task.camera.capture(), clouds, feature_cfg))
        line = []
        for fraction in tqdm(np.linspace(0.0, 1.0, args.points), desc="basin"):
            move_to(robot, start + fraction * (np.asarray(goal.q, dtype=float) - start), SPEED)
            hold(robot, 1.5)
            here = readings(task.camera.capture(), clouds, feature_cfg)
            line.append({"fraction": float(fraction),
                         "gt_mm": 1e3 * mean_vertex_error(task.ground_truth(), goal.vertices),
                         **{name: [float(np.linalg.norm(here[name][i] - at_goal[name][i])) for i in (0, 1)]
                            for name in clouds}})
    finally:
        task.close()
    result = {"task": args.task, "seed": args.seed, "step_m": args.step,
              "roughness": {name: {part: roughness([p[name][i] for p in path]) for i, part in
                                   enumerate(("histogram", "centroid_mm"))} for name in clouds},
              "basin": line}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    for name, parts in result["roughness"].items():
        print(f"{args.task} seed {args.seed} {name:9s} " + "  ".join(
            f"{part}: noise {r['noise']:.2f} signal {r['signal']:.2f} SNR {r['snr']:.1f}" for part, r in parts.items()))
    print("basin, |h - h_goal| / at the start (centroid's in brackets), against the ground truth:")
    print("gt mm   " + "  ".join(f"{name:>15s}" for name in clouds))
    for row in line:
        print(f"{row['gt_mm']:6.2f}  " + "  ".join(
            f"{row[name][0] / line[0][name][0]:7.2f} ({row[name][1] / line[0][name][1]:4.2f})" for name in clouds))


if __name__ == "__main__":
    main()
