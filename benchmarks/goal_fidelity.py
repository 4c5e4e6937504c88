"""How close a task's goal cloud is to the goal's true surface, as the loop reads it: raw (no
tracker), tracked alone (the goal's frame a sequence of one) and tracked along the goal's path
(``Goal.path``: every frame from the start to the goal, ``goal.keep_path``). Issue 9.

    python benchmarks/goal_fidelity.py [--task cloth-occluded-v0] [--tracker graph-tsdf]
        [--seeds 0-9] [--out FILE]

Per seed and cloud: ``points``; ``mean_mm`` and ``p90_mm``, the distance of the cloud's points to
the goal's ground-truth surface (the flex's triangles moved by its radius toward the camera,
``occlusion_tracking.surface_samples``); ``beyond_1cm``, the share of points farther than 1 cm
(phantom surface); ``coverage``, the share of the true surface with a cloud point within 5 mm;
``centroid_mm``, the cloud's centroid from the centroid of the true surface the raw cloud covers
(what fpfh-pca's pose block reads).
The goal is recorded once per seed with its path kept; the three clouds are perceived by copies of
the same perception, as ``loop.perceive_goal`` does (``events``: what the tracker met, frames of the
path passed over or a lost track). Ground truth is read for evaluation only.
Results as JSON lines (stdout, and ``--out``).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
import occlusion_tracking as ot  # noqa: E402

from shapeservo.bench.sweep import parse_seeds  # noqa: E402
from shapeservo.builder import Method, build, resolve  # noqa: E402
from shapeservo.loop import TrackerStage, perceive_goal  # noqa: E402

COVERED_M = ot.COVERED_M  # a true surface point with a cloud point this near is covered (as there)
PHANTOM_M = 0.01  # a cloud point this far from the true surface is not on it


def cloud_errors(points: np.ndarray, truth: np.ndarray, seen_centre: np.ndarray) -> dict[str, Any]:
    """Errors of ``points`` (N, 3) against ``truth`` (S, 3) surface samples; ``seen_centre`` (3,)."""
    d = cKDTree(truth).query(points)[0]
    reach = cKDTree(points).query(truth)[0]
    return {"points": len(points), "mean_mm": round(float(d.mean()) * 1e3, 2),
            "p90_mm": round(float(np.percentile(d, 90)) * 1e3, 2),
            "beyond_1cm": round(float((d > PHANTOM_M).mean()), 4),
            "coverage": round(float((reach < COVERED_M).mean()), 3),
            "centroid_mm": round(float(np.linalg.norm(points.mean(axis=0) - seen_centre)) * 1e3, 2)}


def close(tracker: Any) -> None:
    """End ``tracker``'s worker where it has one (graph-tsdf's fusion process)."""
    if hasattr(tracker, "close"):
        tracker.close()


def covered_centre(truth: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """(3,) the centroid of the ``truth`` (S, 3) samples with a ``cloud`` (N, 3) point within COVERED_M."""
    return truth[cKDTree(cloud).query(truth)[0] < COVERED_M].mean(axis=0)


def run(task_name: str, tracker_name: str, seed: int) -> dict[str, Any]:
    resolved = resolve(task_name, Method(tracker=tracker_name), seed, ("goal.keep_path=true",))
    task, perception, tracker = (build(resolved, part) for part in ("task", "perception", "tracker"))
    try:
        task.reset()
        perception.reset(task.object_info)
        goal = task.goal
        truth = ot.surface_samples(goal.vertices, task.world.flex_triangles(0), task.config.object.radius,
                                   goal.frame.camera_position)
        raw = copy.deepcopy(perception)(goal.frame).points
        clouds, notes = {"raw": raw}, {}
        for name, path in (("alone", ()), ("along_path", goal.path)):
            stage = TrackerStage(copy.deepcopy(tracker))
            try:
                percept, notes[name] = perceive_goal(copy.deepcopy(perception), goal.frame, goal.vertices, stage, path)
                clouds[name] = percept.cloud.points
            finally:
                close(stage.tracker)
        seen_centre = covered_centre(truth, raw)
        return {"task": task_name, "tracker": tracker_name, "seed": seed, "path_frames": len(goal.path),
                "events": notes, **{name: cloud_errors(points, truth, seen_centre) for name, points in clouds.items()}}
    finally:
        close(tracker)
        task.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="cloth-occluded-v0")
    parser.add_argument("--tracker", default="graph-tsdf")
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    lines = []
    for seed in parse_seeds(args.seeds):
        lines.append(json.dumps(run(args.task, args.tracker, seed)))
        print(lines[-1], flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
