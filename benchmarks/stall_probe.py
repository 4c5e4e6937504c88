"""Where a servo stopped short: a minimum of its feature's error, or a model that maps the error wrong?

    python benchmarks/stall_probe.py EPISODE_DIR [--step 0.005] [--cap 0.02] [--iterations 0] [--out FILE]

EPISODE_DIR is a bench episode's folder (config.yaml, trajectory.npz) of a dual-gripper task. The
probe rebuilds its task, perception and feature from config.yaml (the same seed, so the same goal
and the same exploration to fit a learned feature), takes the grippers to the episode's last q and
lets the object settle, and there measures:

- e = s - s* and the ground-truth error (mm);
- J, the feature's central-difference Jacobian (m, 6) (``--step`` m per axis, settled), and the
  first-order test of a minimum, |J^T e| / (|J| |e|) (0 at a minimum of |e|^2);
- the Gauss-Newton step dq = -J^+ e (capped at ``--cap`` m per axis), its predicted |e + J dq| and
  the measured |e| and ground-truth error after fractions 0.25, 0.5 and 1 of it;
- |e| and the ground-truth error at six points of the straight line from the last q to the
  goal's q (a rise along it is a barrier of the feature between them);
- with ``--iterations K``, K Gauss-Newton iterations from there, each on a fresh J: what a servo
  whose model were exact at every step would reach.

A stall where -J^+ e lowers |e| is not a minimum of the feature: the servo's model (learned
elsewhere) mapped e to a motion that does not lower it. Results as JSON (stdout or ``--out``).
Ground truth here is evaluation only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from shapeservo.config import from_dict, from_saved
from shapeservo.loop import LoopConfig, fit_on_exploration, observe
from shapeservo.registry import FEATURES, PERCEPTIONS, TASKS
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.tasks import mean_vertex_error
from shapeservo.types import Percept

SETTLE_S = 1.5  # after each move, before the frame is read
SPEED = 0.05  # m/s of the probe's moves


class Probe:
    """The episode's task, perception and fitted feature; ``at(q)`` settles there and reads (s, gt)."""

    def __init__(self, folder: Path) -> None:
        run = yaml.safe_load((folder / "config.yaml").read_text())
        saved, seed = run["config"], int(run["seed"])
        task_class = TASKS.factory(run["task"])
        self.task = task_class(from_saved(task_class.config_class, saved["task"], path="task"), seed=seed)
        perception_class = PERCEPTIONS.factory(run["perception"])
        self.perception = perception_class(from_saved(perception_class.config_class, saved["perception"],
                                                      path="perception"))
        feature_class = FEATURES.factory(run["feature"])
        self.feature = feature_class(from_saved(feature_class.config_class, saved["feature"], path="feature"))
        loop = from_dict(LoopConfig, saved["loop"], path="loop")  # a run before learn_min_motion: 0, as it ran
        self.robot = Safety(self.task.robot)
        self.perception.reset(self.task.object_info)
        self.feature.reset(self.task.object_info)
        if self.feature.learned:  # the loop's exploration, from the episode's own seed
            fit_on_exploration(self.task, self.perception, self.feature, loop, self.robot, seed)
            self.task.reset()
        goal = self.task.goal
        self.goal_s = self.feature(Percept(goal.frame, self.perception(goal.frame), goal.vertices))
        self.goal_q = np.asarray(goal.q, float)
        self.dt = 1.0 / loop.rate_hz

    def at(self, q: np.ndarray) -> tuple[np.ndarray, float]:
        """(e (m,), ground-truth error m) after moving to ``q`` (6,) and settling."""
        move_to(self.robot, q, SPEED, self.dt)
        hold(self.robot, SETTLE_S, self.dt)
        s, _ = observe(self.task, self.perception, self.feature, {})
        return s - self.goal_s, mean_vertex_error(self.task.ground_truth(), self.task.goal.vertices)

    def jacobian(self, q: np.ndarray, step: float) -> np.ndarray:
        """(m, 6) central differences of the settled feature at ``q``."""
        columns = []
        for k in range(len(q)):
            d = np.zeros(len(q))
            d[k] = step
            columns.append((self.at(q + d)[0] - self.at(q - d)[0]) / (2 * step))
        return np.stack(columns, axis=1)


def capped(dq: np.ndarray, cap: float) -> np.ndarray:
    """dq scaled down so that no axis moves more than ``cap``."""
    largest = float(np.abs(dq).max())
    return dq if largest <= cap else dq * (cap / largest)


def reading(e: np.ndarray, gt: float, **extra: float) -> dict[str, float]:
    """One measurement for the JSON: |e| and the ground-truth error in mm (and ``extra``)."""
    return {**extra, "feature_error": float(np.linalg.norm(e)), "gt_mm": gt * 1e3}


def probe(folder: Path, step: float, cap: float, iterations: int) -> dict[str, Any]:
    """Every measurement of the module docstring on the episode in ``folder``, as a JSON-able dict."""
    trajectory = np.load(folder / "trajectory.npz")
    p = Probe(folder)
    try:
        q = np.asarray(trajectory["q"][-1], float)
        e, gt = p.at(q)
        J = p.jacobian(q, step)
        dq = capped(-np.linalg.lstsq(J, e, rcond=None)[0], cap)
        out: dict[str, Any] = {
            "episode": str(folder), "last_q": q.tolist(), "goal_q": p.goal_q.tolist(),
            "at_stall": reading(e, gt, episode_feature_error=float(np.linalg.norm(trajectory["s"][-1]
                                                                                 - trajectory["s_goal"]))),
            "goal_feature_difference": float(np.abs(p.goal_s - trajectory["s_goal"]).max()),  # 0: the same fit
            "jacobian_singular_values": np.linalg.svd(J, compute_uv=False).tolist(),
            "first_order_test": float(np.linalg.norm(J.T @ e) / (np.linalg.norm(J, 2) * np.linalg.norm(e))),
            "gauss_newton": {"step_m": dq.tolist(), "predicted_feature_error": float(np.linalg.norm(e + J @ dq)),
                             "measured": []},
            "line_to_goal": [],
            "iterations": [],
        }
        for fraction in (0.25, 0.5, 1.0):
            out["gauss_newton"]["measured"].append(reading(*p.at(q + fraction * dq), fraction=fraction))
        for fraction in np.linspace(0.0, 1.0, 6):
            out["line_to_goal"].append(reading(*p.at(q + fraction * (p.goal_q - q)), fraction=float(fraction)))
        if iterations:
            e, _ = p.at(q)  # the line's moves left the grippers at the goal: start again from the stall
        for i in range(iterations):
            q = q + capped(-np.linalg.lstsq(J if i == 0 else p.jacobian(q, step), e, rcond=None)[0], cap)
            e, gt = p.at(q)
            out["iterations"].append(reading(e, gt))
        return out
    finally:
        p.robot.close()
        p.task.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("episode", type=Path)
    parser.add_argument("--step", type=float, default=0.005, help="m per axis of the central differences")
    parser.add_argument("--cap", type=float, default=0.02, help="m, the largest Gauss-Newton move per axis")
    parser.add_argument("--iterations", type=int, default=0, help="Gauss-Newton iterations on a fresh J each")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    result = probe(args.episode, args.step, args.cap, args.iterations)
    text = json.dumps(result, indent=2)
    if args.out is None:
        print(text)
    else:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
