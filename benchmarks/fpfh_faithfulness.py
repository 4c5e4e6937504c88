"""How faithfully fpfh-pca's error measures the shape error on paper 000's tasks (issue 6).

A servo that lowers its feature's error reaches the goal only where that error orders shapes as
the ground truth does. Per task and seed: the loop's exploration of that seed fits the feature
(as an episode does); then ``--shapes`` goal-like shapes are settled and read, each reached from
the start at the task's goal speed and settled as long as its goal: targets drawn by the tasks'
shared random-displacement rule (``goal_target``, which fabric-peg's own goal, a fixed insertion
onto its peg, does not use), on a stream of their own, checked as the task checks its goal
(``reachable_target``); a target refused there, or one whose move is blocked on its way
(fabric-peg's strip on its peg), is drawn again. Then ``--lines`` straight lines in q from the
start to such a target, 7 settled points each, one after the other. Reported:

- Spearman rank correlations over all pairs of shapes (i, j): ``full``, |s_i - s_j| of the whole
  feature against the mean vertex distance (the tasks' success measure); ``histogram``, the PCA
  scores alone against the vertices' RMS distance after their least-squares rigid alignment
  (Kabsch; the extended FPFH cannot see a rigid motion, by design); ``pose``, the pose block alone
  against the mean vertex distance (absent with ``feature.pose=false``);
- ``monotone_lines``: on how many lines the whole feature's error to the line's end falls at
  every step towards it (a rise or a flat step is a barrier between a start and its goal);
  ``_histogram`` and ``_pose``: the same for the PCA scores and for the pose block alone;
  ``_centroid_cloud`` / ``_centroid_vertices`` and ``_covariance_cloud`` / ``_covariance_vertices``:
  the same for the unscaled pose moments (:func:`pose_moments`, centroid in m and covariance in
  m^2) of the feature's cloud (the visible one; with ``--tracker``, the tracker's completed one)
  and of all the ground-truth vertices. Where the visible cloud's moments rise and the vertices'
  fall, the barrier is what the camera cannot see (a self-occlusion), not the shape: a diagnosis,
  ground truth used to explain, never to servo.

A run that fails (a diverging simulation, fewer than 3 shapes reached) is recorded with its
reason and the sweep goes on; the JSON is written after every run. Ground truth is evaluation only.

With ``--tracker graph-tsdf`` (000 VI's occlusion removal as the feature's front end) every cloud
is the tracker's answer: the exploration's, as in an episode, and each shape's and line's, tracked
as a sequence of its own from the start through every tick of its motion.

Usage: python benchmarks/fpfh_faithfulness.py [--tasks sheet-bend-v0,...] [--seeds 0] [--shapes 20]
       [--lines 4] [--tracker graph-tsdf] [--set feature.key=value ...] [--out results/bench/fpfh_faithfulness]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.stats import spearmanr
from tqdm import tqdm

from shapeservo.builder import Method, build, resolve
from shapeservo.errors import BadInput, ShapeServoError
from shapeservo.features.fpfh_pca import pose_moments
from shapeservo.loop import TrackerStage, fit_on_exploration
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.tasks import mean_vertex_error
from shapeservo.types import Percept

TASKS_000 = ("towel-bend-v0", "fabric-peg-v0", "sheet-bend-v0", "towel-fold-v0", "sponge-v0")
LINE_POINTS = 7
SHAPE_STREAM = 1000  # the shapes' target draws: seed + this, apart from the task's own goal
MAX_DRAWS = 3  # draws per wanted shape or line before giving up on more
FIGURE_COLUMNS = 4  # panels a row; two seeds of a task side by side


@dataclass(frozen=True)
class Shape:
    """One settled shape: the feature s (m,), the ground-truth vertices (V, 3) and the unscaled
    pose moments (9,) (:func:`pose_moments`) of the cloud the feature read."""

    s: np.ndarray
    vertices: np.ndarray
    cloud_moments: np.ndarray


@dataclass(frozen=True)
class Sampled:
    """A run's shapes, its lines (each LINE_POINTS shapes), the PCA's K, the resolved run (JSON),
    how many draws were refused by the task's goal check or blocked on their way, and how many
    frames after the exploration were bad or lost the track (the exploration's own are not
    counted; a bad shape's frame drops the shape or ends its line)."""

    shapes: list[Shape]
    lines: list[list[Shape]]
    components: int
    run: dict[str, Any]
    refused: int
    blocked: int
    missed: int


def sample(task_name: str, seed: int, shapes: int, lines: int, overrides: list[str],
           tracker: str | None = None) -> Sampled:
    """The shapes and lines of ``task_name``'s run with ``seed`` (the module docstring); with a
    ``tracker`` (a registered name) every cloud is its answer, each shape's and each line's
    clouds a sequence of their own from the start, every tick on the way followed (a track lost on
    the way starts over there; counted in ``missed``)."""
    run = resolve(task_name, Method(feature="fpfh-pca", tracker=tracker), seed, overrides)
    task = build(run, "task")
    perception, feature = build(run, "perception"), build(run, "feature")
    stage = None if tracker is None else TrackerStage(build(run, "tracker"))
    loop = run.configs["loop"]
    dt = 1.0 / loop.rate_hz
    speed, settle = task.config.goal.speed, task.config.goal.settle_s
    robot = Safety(task.robot)
    refused = blocked = 0

    def percept() -> Percept:
        frame = task.camera.capture()
        cloud = perception(frame)
        return Percept(frame, cloud if stage is None else stage(cloud))

    missed = 0

    def seen() -> Percept | None:
        """This tick's percept; None, counted, on a bad frame or a lost track (not a blocked move)."""
        nonlocal missed
        try:
            return percept()
        except BadInput:
            missed += 1
            return None

    def read() -> Shape | None:
        """The settled shape here; None where its frame was bad or lost the track."""
        now = seen()
        return None if now is None else Shape(feature(now), task.ground_truth(), pose_moments(now.cloud.points))

    def follow() -> None:
        """A tick's frame, tracked and dropped."""
        seen()

    def start() -> None:
        """Back to the start; a tracker's next sequence begins there."""
        task.reset()
        if stage is not None:
            stage.start()

    def moved(q: np.ndarray) -> bool:
        """Move to ``q`` and settle (a tracker following every tick); False when the move is
        blocked on its way."""
        nonlocal blocked
        try:
            move_to(robot, q, speed, dt, each=None if stage is None else follow)
        except BadInput:
            blocked += 1
            return False
        hold(robot, settle, dt, each=None if stage is None else follow)
        return True

    def target(rng: np.random.Generator) -> np.ndarray | None:
        """A goal-like target from the start that the task's goal check accepts, or None."""
        nonlocal refused
        try:
            return task.reachable_target(task.goal_target(rng))
        except BadInput:
            refused += 1
            return None

    try:
        perception.reset(task.object_info)
        feature.reset(task.object_info)
        fit_on_exploration(task, perception, feature, loop, robot, seed, stage)
        rng = np.random.default_rng(seed + SHAPE_STREAM)
        drawn: list[Shape] = []
        for _ in range(MAX_DRAWS * shapes):
            if len(drawn) == shapes:
                break
            start()  # as the task records its goal: from the start
            q = target(rng)
            if q is not None and moved(q) and (shape := read()) is not None:
                drawn.append(shape)
        if len(drawn) < 3:
            raise BadInput(f"{task_name}: {len(drawn)} shapes reached in {MAX_DRAWS * shapes} draws; need 3")
        paths: list[list[Shape]] = []
        for _ in range(MAX_DRAWS * lines):
            if len(paths) == lines:
                break
            start()
            q0, q1 = task.start_q, target(rng)
            if q1 is None:
                continue
            path = []
            for f in np.linspace(0.0, 1.0, LINE_POINTS):
                if not moved(q0 + f * (q1 - q0)) or (shape := read()) is None:
                    break
                path.append(shape)
            if len(path) == LINE_POINTS:
                paths.append(path)
        return Sampled(drawn, paths, run.configs["feature"].components, run.as_dict(), refused, blocked, missed)
    finally:
        robot.close()
        task.close()


def aligned_rms(a: np.ndarray, b: np.ndarray) -> float:
    """RMS distance (m) between corresponding vertices of (V, 3) ``a`` and ``b`` after the rigid
    motion of ``a`` onto ``b`` that minimises it (Open3D's point-to-point estimate, Kabsch)."""
    source, target = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    source.points, target.points = o3d.utility.Vector3dVector(a), o3d.utility.Vector3dVector(b)
    pairs = o3d.utility.Vector2iVector(np.repeat(np.arange(len(a), dtype=np.int32)[:, None], 2, axis=1))
    T = o3d.pipelines.registration.TransformationEstimationPointToPoint().compute_transformation(source, target, pairs)
    return float(np.sqrt(np.mean(np.sum((a @ T[:3, :3].T + T[:3, 3] - b) ** 2, axis=1))))


def rank_correlation(x: list[float], y: list[float]) -> float | None:
    """Spearman's rho of ``x`` and ``y``; None where it is undefined (a constant list)."""
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(spearmanr(x, y).statistic)


def faithfulness(shapes: list[Shape], paths: list[list[Shape]], components: int) -> dict[str, Any]:
    """The module docstring's measures of shapes whose s holds K = ``components`` PCA scores (and,
    when longer, the pose block after them), plus the pairs' distances and each line's errors."""
    pose = len(shapes[0].s) > components
    parts = {"": slice(None), "_histogram": slice(0, components)}
    if pose:
        parts["_pose"] = slice(components, None)
    names = {"": "feature", "_histogram": "histogram", "_pose": "pose"}
    distances: dict[str, list[float]] = {names[key]: [] for key in parts} | {"shape_m": [], "aligned_m": []}
    for i, a in enumerate(shapes):
        for b in shapes[i + 1:]:
            d = a.s - b.s
            for key, part in parts.items():
                distances[names[key]].append(float(np.linalg.norm(d[part])))
            distances["shape_m"].append(mean_vertex_error(a.vertices, b.vertices))
            distances["aligned_m"].append(aligned_rms(a.vertices, b.vertices))
    along: dict[str, Callable[[Shape], np.ndarray]] = {
        key: (lambda p, part=part: p.s[part]) for key, part in parts.items()}
    for block, part in (("centroid", slice(0, 3)), ("covariance", slice(3, 9))):
        along[f"_{block}_cloud"] = lambda p, part=part: p.cloud_moments[part]
        along[f"_{block}_vertices"] = lambda p, part=part: pose_moments(p.vertices)[part]
    monotone = dict.fromkeys(along, 0)
    line_errors: dict[str, list[list[float]]] = {key: [] for key in along}
    for path in paths:
        for key, of in along.items():
            end = of(path[-1])
            errors = [float(np.linalg.norm(of(p) - end)) for p in path]
            monotone[key] += int(all(later < earlier for earlier, later in zip(errors, errors[1:])))
            line_errors[key].append(errors)
    out: dict[str, Any] = {
        "spearman_full": rank_correlation(distances["feature"], distances["shape_m"]),
        "spearman_histogram": rank_correlation(distances["histogram"], distances["aligned_m"]),
        "lines": len(paths), "pairs": len(distances["feature"]),
        "shape_distance_mm": {"median": 1e3 * float(np.median(distances["shape_m"])),
                              "max": 1e3 * float(np.max(distances["shape_m"]))},
        **{f"monotone_lines{key}": count for key, count in monotone.items()},
        "distances": distances, "line_errors": line_errors}
    if pose:
        out["spearman_pose"] = rank_correlation(distances["pose"], distances["shape_m"])
    return out


def figure(results: dict[str, dict[str, Any]], path: Path) -> None:
    """One panel per run that has shapes: the whole feature's distance against the mean vertex distance."""
    done = {name: r for name, r in results.items() if "distances" in r}
    if not done:
        return
    columns = min(len(done), FIGURE_COLUMNS)
    rows = -(-len(done) // columns)
    fig = Figure(figsize=(3.2 * columns, 3.0 * rows))
    FigureCanvasAgg(fig)
    for k, (name, r) in enumerate(done.items()):
        ax = fig.add_subplot(rows, columns, k + 1)
        ax.scatter(1e3 * np.asarray(r["distances"]["shape_m"]), r["distances"]["feature"], s=4)
        rho = r["spearman_full"]
        ax.set_title(f"{name}\nSpearman {'n/a' if rho is None else f'{rho:.2f}'}", fontsize=8)
        ax.set_xlabel("mean vertex distance [mm]", fontsize=7)
        if k % columns == 0:
            ax.set_ylabel("fpfh-pca distance", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def at_least(minimum: int) -> Any:
    """An argparse type: an integer >= ``minimum``."""
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value
    return parse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default=",".join(TASKS_000))
    parser.add_argument("--seeds", default="0", help="comma-separated")
    parser.add_argument("--shapes", type=at_least(3), default=20)
    parser.add_argument("--lines", type=at_least(0), default=4)
    parser.add_argument("--tracker", default="none", help="a registered tracker (graph-tsdf, cpd) or none")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="key=value, as shapeservo run's")
    parser.add_argument("--out", type=Path, default=Path("results/bench/fpfh_faithfulness"))
    args = parser.parse_args()
    runs = [(t, int(s)) for t in args.tasks.split(",") for s in args.seeds.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    for task_name, seed in tqdm(runs, desc="faithfulness", unit="run"):
        name = f"{task_name} seed {seed}"
        try:
            got = sample(task_name, seed, args.shapes, args.lines, args.overrides,
                         None if args.tracker == "none" else args.tracker)
        except ShapeServoError as exc:
            results[name] = {"failure": f"{type(exc).__name__}: {exc}"}
        else:
            results[name] = {**faithfulness(got.shapes, got.lines, got.components), "refused_draws": got.refused,
                             "blocked_draws": got.blocked, "missed_frames": got.missed, "run": got.run}
        (args.out / "fpfh_faithfulness.json").write_text(json.dumps(
            {"tasks": args.tasks, "seeds": args.seeds, "shapes": args.shapes, "lines": args.lines,
             "tracker": args.tracker, "overrides": args.overrides, "runs": results}, indent=1))
    figure(results, args.out / "fpfh_faithfulness.png")
    bulky = ("distances", "line_errors", "run")
    print(json.dumps({name: {k: v for k, v in r.items() if k not in bulky} for name, r in results.items()}, indent=1))


if __name__ == "__main__":
    main()
