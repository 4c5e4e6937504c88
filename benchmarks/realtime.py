"""Real-time factor of every simulated task's physics: simulated seconds per wall second while the
robot moves (0.02 m/s on every gripper axis, the servo's typical speed; 0.02 rad/s on every arm
joint, half the arm's limit; each axis at most at its velocity limit; a force axis, as the dough
hand's, holds its lowest setpoint) for ``--seconds`` s from the start, one thread, no rendering.
Tasks are timed one after the other (never two at once); real tasks (lab-v0) are left out.

Usage: python benchmarks/realtime.py --out results/bench/realtime.json [--seconds 5] [--tasks a,b]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shapeservo.builder import Method, build, resolve
from shapeservo.registry import TASKS, real_task
from shapeservo.types import CommandSpace


def strokes(space: CommandSpace) -> tuple[np.ndarray, np.ndarray]:
    """The commands (n,) of the forward and the backward stroke on ``space``: 0.02 per velocity axis
    (the two grippers apart and together along x, an arm's joints alike), within its limit, the
    sign flipped on the way back; a force axis at its lowest setpoint both ways."""
    n = len(space.labels)
    forward = np.minimum(0.02, space.velocity_limit) * np.resize([1.0, 1.0, 1.0, -1.0, 1.0, 1.0], n)
    backward = -forward
    force = list(space.force_axes)
    forward[force] = backward[force] = space.position_lower[force]
    return forward, backward


def realtime_factor(task_name: str, seconds: float) -> dict[str, float]:
    task = build(resolve(task_name, Method(), 0, ()), "task")
    try:
        robot, dt = task.robot, 0.1
        forward, backward = strokes(robot.command_space)
        t = time.perf_counter()
        for k in range(int(round(seconds / dt))):
            robot.apply(forward if (k // 10) % 2 == 0 else backward, dt)  # back and forth, 1 s each way
        wall = time.perf_counter() - t
        return {"sim_s": seconds, "wall_s": wall, "realtime_factor": seconds / wall,
                "vertices": int(len(task.ground_truth())), "dofs": int(task.world.model.nv)}
    finally:
        task.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("results/bench/realtime.json"))
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--tasks", default=",".join(n for n in TASKS.names() if not real_task(n)),
                        help="comma-separated task names [every simulated task]")
    args = parser.parse_args()
    names = [n for n in args.tasks.split(",") if n]
    results = {name: realtime_factor(name, args.seconds) for name in tqdm(names, desc="tasks")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    for name, r in results.items():
        print(f"{name:18s} {r['realtime_factor']:6.2f}x real time  ({r['vertices']} vertices, {r['dofs']} dofs)")


if __name__ == "__main__":
    main()
