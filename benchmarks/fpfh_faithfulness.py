"""How faithfully fpfh-pca's error measures the shape error on paper 000's tasks (issue 6).

A servo that lowers its feature's error reaches the goal only where that error orders shapes as
the ground truth does. Per task and seed: the loop's exploration of that seed fits the feature
(as an episode does), then ``--shapes`` goal-like shapes (the task's own goal rule from its start,
on a stream of their own; a draw blocked on its way, as fabric-peg's strip by its peg, is drawn
again) are settled and read, and ``--lines`` straight lines in q from the start
to such a goal, 7 settled points each (each shape reached from the start, as the task reaches
its goal; a line's points one after the other). Reported:

- Spearman rank correlations over all pairs of shapes (i, j): ``full``, |s_i - s_j| of the whole
  feature against the mean vertex distance (the tasks' success measure); ``histogram``, the PCA
  scores alone against the mean vertex distance after the best rigid alignment of the two vertex
  sets (the extended FPFH cannot see a rigid motion, by design); ``pose``, the pose block alone
  against the mean vertex distance (absent with ``feature.pose=false``);
- ``monotone_lines``: on how many lines the whole feature's error to the line's goal falls at
  every step towards it (a rise is a barrier between a start and its goal); ``_histogram`` and
  ``_pose``: the same for the PCA scores and for the pose block alone.

Ground truth is evaluation only. Results as JSON and one PNG of feature against shape distances.

Usage: python benchmarks/fpfh_faithfulness.py [--tasks sheet-bend-v0,...] [--seeds 0] [--shapes 20]
       [--lines 4] [--set feature.key=value ...] [--out results/bench/fpfh_faithfulness]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.stats import spearmanr
from tqdm import tqdm

from shapeservo.builder import Method, build, resolve
from shapeservo.errors import BadInput
from shapeservo.loop import fit_on_exploration
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.tasks import mean_vertex_error
from shapeservo.types import Percept

TASKS_000 = ("towel-bend-v0", "fabric-peg-v0", "sheet-bend-v0", "towel-fold-v0", "sponge-v0")
SETTLE_S = 1.5  # after each move, before the frame is read
SPEED = 0.05  # m/s of the probe's moves
LINE_POINTS = 7
SHAPE_STREAM = 1000  # the shapes' goal draws: seed + this, apart from the task's own goal
MAX_DRAWS = 3  # draws per wanted shape or line before giving up on more


@dataclass
class Shape:
    """One settled shape: the feature s (m,) and the ground-truth vertices (V, 3)."""

    s: np.ndarray
    vertices: np.ndarray


def sample(task_name: str, seed: int, shapes: int, lines: int,
           overrides: list[str]) -> tuple[list[Shape], list[list[Shape]], int, int]:
    """(the shapes, the lines' shapes, the PCA's component count K, how many draws were blocked on
    their way and drawn again) of ``task_name``'s run with ``seed``."""
    run = resolve(task_name, Method(feature="fpfh-pca"), seed, overrides)
    task = build(run, "task")
    perception, feature = build(run, "perception"), build(run, "feature")
    loop = run.configs["loop"]
    dt = 1.0 / loop.rate_hz
    try:
        robot = Safety(task.robot)
        perception.reset(task.object_info)
        feature.reset(task.object_info)
        fit_on_exploration(task, perception, feature, loop, robot, seed)
        blocked = 0
        task.reset()

        def at(q: np.ndarray) -> Shape:
            move_to(robot, q, SPEED, dt)
            hold(robot, SETTLE_S, dt)
            frame = task.camera.capture()
            return Shape(feature(Percept(frame, perception(frame))), task.ground_truth())

        rng = np.random.default_rng(seed + SHAPE_STREAM)
        drawn: list[Shape] = []
        for _ in range(MAX_DRAWS * shapes):
            if len(drawn) == shapes:
                break
            task.reset()  # as the task records its goal: from the start
            try:
                drawn.append(at(task.goal_target(rng)))
            except BadInput:  # blocked on the way (fabric-peg's strip on its peg): drawn again
                blocked += 1
        if len(drawn) < 3:
            raise BadInput(f"{task_name}: {len(drawn)} of {MAX_DRAWS * shapes} drawn shapes reached; need 3")
        paths = []
        for _ in range(MAX_DRAWS * lines):
            if len(paths) == lines:
                break
            task.reset()
            q0, q1 = task.start_q, task.goal_target(rng)
            try:
                paths.append([at(q0 + f * (q1 - q0)) for f in np.linspace(0.0, 1.0, LINE_POINTS)])
            except BadInput:
                blocked += 1
        return drawn, paths, run.configs["feature"].components, blocked
    finally:
        task.close()


def aligned_error(a: np.ndarray, b: np.ndarray) -> float:
    """Mean vertex distance (m) between (V, 3) ``a`` rigidly aligned onto ``b`` (Open3D's
    point-to-point estimate on corresponding vertices) and ``b``."""
    source, target = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    source.points, target.points = o3d.utility.Vector3dVector(a), o3d.utility.Vector3dVector(b)
    pairs = o3d.utility.Vector2iVector(np.repeat(np.arange(len(a), dtype=np.int32)[:, None], 2, axis=1))
    T = o3d.pipelines.registration.TransformationEstimationPointToPoint().compute_transformation(source, target, pairs)
    return mean_vertex_error(a @ T[:3, :3].T + T[:3, 3], b)


def rank_correlation(x: list[float], y: list[float]) -> float:
    return float(spearmanr(x, y).statistic)


def faithfulness(shapes: list[Shape], paths: list[list[Shape]], components: int) -> dict:
    """The module docstring's measures, plus the pairs' distances for the figure."""
    full, part, pose, shape_m, aligned_m = [], [], [], [], []
    for i, a in enumerate(shapes):
        for b in shapes[i + 1:]:
            d = a.s - b.s
            full.append(float(np.linalg.norm(d)))
            part.append(float(np.linalg.norm(d[:components])))
            pose.append(float(np.linalg.norm(d[components:])))
            shape_m.append(mean_vertex_error(a.vertices, b.vertices))
            aligned_m.append(aligned_error(a.vertices, b.vertices))
    parts = {"": slice(None), "_histogram": slice(0, components), "_pose": slice(components, None)}
    monotone = dict.fromkeys(parts, 0)
    line_errors = []
    for path in paths:
        for key, part_slice in parts.items():
            errors = [float(np.linalg.norm((p.s - path[-1].s)[part_slice])) for p in path]
            monotone[key] += int(all(later < earlier for earlier, later in zip(errors, errors[1:])))
            if not key:
                line_errors.append(errors)
    out = {"spearman_full": rank_correlation(full, shape_m),
           "spearman_histogram": rank_correlation(part, aligned_m),
           "monotone_lines": monotone[""], "monotone_lines_histogram": monotone["_histogram"],
           "lines": len(paths), "pairs": len(full), "line_errors": line_errors,
           "shape_distance_mm": {"median": 1e3 * float(np.median(shape_m)), "max": 1e3 * float(np.max(shape_m))},
           "distances": {"feature": full, "histogram": part, "pose": pose, "shape_m": shape_m,
                         "aligned_m": aligned_m}}
    if len(shapes[0].s) > components:
        out["spearman_pose"] = rank_correlation(pose, shape_m)
        out["monotone_lines_pose"] = monotone["_pose"]
    return out


def figure(results: dict[str, dict], path: Path) -> None:
    fig = Figure(figsize=(3.2 * len(results), 3.0))
    FigureCanvasAgg(fig)
    for k, (name, r) in enumerate(results.items()):
        ax = fig.add_subplot(1, len(results), k + 1)
        ax.scatter(1e3 * np.asarray(r["distances"]["shape_m"]), r["distances"]["feature"], s=4)
        ax.set_title(f"{name}\nSpearman {r['spearman_full']:.2f}", fontsize=8)
        ax.set_xlabel("mean vertex distance [mm]", fontsize=7)
        if k == 0:
            ax.set_ylabel("fpfh-pca distance", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default=",".join(TASKS_000))
    parser.add_argument("--seeds", default="0", help="comma-separated")
    parser.add_argument("--shapes", type=int, default=20)
    parser.add_argument("--lines", type=int, default=4)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="key=value, as shapeservo run's")
    parser.add_argument("--out", type=Path, default=Path("results/bench/fpfh_faithfulness"))
    args = parser.parse_args()
    runs = [(t, int(s)) for t in args.tasks.split(",") for s in args.seeds.split(",")]
    results = {}
    for task_name, seed in tqdm(runs, desc="faithfulness", unit="run"):
        shapes, paths, components, skipped = sample(task_name, seed, args.shapes, args.lines, args.overrides)
        results[f"{task_name} seed {seed}"] = {**faithfulness(shapes, paths, components), "blocked_draws": skipped}
    args.out.mkdir(parents=True, exist_ok=True)
    figure(results, args.out / "fpfh_faithfulness.png")
    bulky = ("distances", "line_errors")
    summary = {name: {k: v for k, v in r.items() if k not in bulky} for name, r in results.items()}
    (args.out / "fpfh_faithfulness.json").write_text(json.dumps({"overrides": args.overrides, "shapes": args.shapes,
                                                                 "runs": results}, indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
