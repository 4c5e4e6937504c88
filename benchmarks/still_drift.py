"""graph-tsdf on a cloth that does not move while the box sweeps in front of it (issue 9): how far
the tracked reference slides, and how far the completed cloud's centroid moves, against the raw
cloud's.

    python benchmarks/still_drift.py [--seconds 6] [--seed 0] [--out FILE]

cloth-occluded-v0 at its start, held still; the tracker starts on a clean frame of the whole cloth,
then the box (``occluder.kind=body``) hides 30 % of it, sweeping. Every correct answer is the start
itself, so any motion of the tracked reference (``reference_moved_mm``: the warped reference
points' distance from where they started, median and max) is drift, and the completed cloud's
centroid offset from the answer to the clean frame (``centroid_mm``, the largest over the run, per
axis; the clean frame goes through the tracker as the loop's goal does) is what a whole-cloud
feature (fpfh-pca's pose block) sees of it; the raw cloud's centroid offset from the clean frame's
is beside it; ``lost_frames`` counts the clouds on which the tracker lost track. The tracker runs
in each of ``VARIANTS``: ``nearest`` (nearest neighbours alone, the tracker's default),
``projective`` (``--set tracker.projective=true`` in a run: the fit is given the cloud's depth
image and a reference point it does not show is unseen), and both with the answer unthinned
(``tracker.answer_voxel=null``: the live points as the perception gives them, 2048 on the seen
part, and the reference where no live point is within ``gap``). Results as JSON (stdout or
``--out``). Ground truth is not read.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from shapeservo.builder import Method, build, resolve
from shapeservo.errors import TrackLost
from shapeservo.robots.safety import Safety
from shapeservo.tracking.graph_tsdf import GraphTSDFConfig, GraphTSDFTracker

# the tracker's settings run: name -> GraphTSDFConfig fields
VARIANTS: dict[str, dict[str, Any]] = {
    "nearest": {},
    "projective": {"projective": True},
    "nearest, answer unthinned": {"answer_voxel": None},
    "projective, answer unthinned": {"projective": True, "answer_voxel": None},
}


def run(seconds: float, pairing: str, seed: int) -> dict[str, Any]:
    resolved = resolve("cloth-occluded-v0", Method(), seed, ("occluder.kind=body",))
    task, perception = build(resolved, "task"), build(resolved, "perception")
    tracker = GraphTSDFTracker(GraphTSDFConfig(**VARIANTS[pairing]))
    dt = 1.0 / resolved.configs["loop"].rate_hz
    moved, tracked, raw = [], [], []
    lost = 0  # frames whose fit lost track (the last state stands)
    try:
        task.reset()
        perception.reset(task.object_info)
        robot, occluder = Safety(task.robot), task.camera.occluder
        occluder.active = False
        clean = perception(task.camera.capture())
        tracker.reset(clean)
        centre = clean.points.mean(axis=0)
        answered = tracker(clean).points.mean(axis=0)  # the clean frame as a sequence of one (a goal without a path)
        occluder.active = True
        for _ in tqdm(range(round(seconds / dt)), desc=pairing, unit="frame"):
            robot.apply(np.zeros(6), dt)
            cloud = perception(task.camera.capture())
            try:
                completed = tracker(cloud)
            except TrackLost:
                lost += 1
                continue
            reference = tracker.graph_tracker.reference
            moved.append(np.linalg.norm(tracker.graph_tracker.warp(reference) - reference, axis=1))
            tracked.append(completed.points.mean(axis=0) - answered)
            raw.append(cloud.points.mean(axis=0) - centre)
    finally:
        tracker.flush()
        task.close()
    if not moved:
        return {"pairing": pairing, "seconds": seconds, "lost_frames": lost}
    last = moved[-1]
    return {"pairing": pairing, "seconds": seconds, "lost_frames": lost,
            "reference_moved_mm": {"median_at_end": float(np.median(last) * 1e3), "max_at_end": float(last.max() * 1e3),
                                   "median_per_frame": [round(float(np.median(m) * 1e3), 2) for m in moved]},
            "centroid_mm": {"completed_max_abs": (np.abs(tracked).max(axis=0) * 1e3).round(1).tolist(),
                            "raw_max_abs": (np.abs(raw).max(axis=0) * 1e3).round(1).tolist()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    results = [run(args.seconds, pairing, args.seed) for pairing in VARIANTS]
    text = json.dumps(results, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
