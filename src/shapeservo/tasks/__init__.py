"""Tasks: a simulated world (object + robot + camera), a reachable goal, success from ground truth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots import Camera, Robot
from shapeservo.types import Frame, ObjectInfo


@dataclass(frozen=True)
class SuccessConfig:
    """Success: ground-truth mean vertex distance below ``tolerance`` m for ``hold_s`` s,
    within ``max_time_s`` s of simulated servo time."""

    tolerance: float = 0.01
    hold_s: float = 2.0
    max_time_s: float = 60.0

    def __post_init__(self) -> None:
        for name in ("tolerance", "max_time_s"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise BadInput(f"success.{name} must be a positive number, got {getattr(self, name)}")
        if not (np.isfinite(self.hold_s) and 0 <= self.hold_s < self.max_time_s):
            raise BadInput(f"success.hold_s must lie in [0, max_time_s), got {self.hold_s}")


@dataclass(frozen=True)
class Goal:
    """What the servo must reach: the goal frame and, in simulation, the goal vertices (V, 3);
    or (a real task's feature file) the goal feature s (m,) itself, for the feature it was read
    with, and no frame. ``path``: the frames the camera saw while the goal was reached from the
    start, oldest first, before ``frame`` (a task keeps them when ``goal.keep_path``): a tracker
    follows them, so that what the goal hides at its end (a fold's under-layer) is completed as
    in the episode's clouds; empty, the goal's frame is a sequence of its own."""

    frame: Frame | None
    vertices: np.ndarray | None
    q: np.ndarray | None = None
    s: np.ndarray | None = None
    path: tuple[Frame, ...] = ()

    def __post_init__(self) -> None:
        if (self.frame is None) == (self.s is None):
            raise BadInput("Goal: give the goal's frame or its feature s, one of them")
        if self.path and self.frame is None:
            raise BadInput("Goal: a path of frames leads to a goal frame; a goal given as its feature has none")
        stamps = [f.stamp for f in self.path] + ([self.frame.stamp] if self.path else [])
        if any(not later > earlier for earlier, later in zip(stamps, stamps[1:])):
            raise BadInput("Goal: the path's frames and then the goal's must be in time order (stamps rising)")


class Task(Protocol):
    """A built episode world. ``reset`` puts it back to its start state; ``object_info`` holds the
    object's facts the stages receive in their ``reset(info)``. A task class also names
    ``default_method`` ({"model", "feature", "controller"} -> name): its paper's method, which
    ``shapeservo run TASK`` runs when no stage is named, and ``default_overrides`` (``key=value``
    strings applied before the user's): the settings that method runs with on this task. A task
    may add ``after_success(robot) -> dict``: what it does once the servo has succeeded (001's scarf
    is laid on the mannequin); its facts land in metrics.json's ``after_success``. A task may hold
    ``teaching`` (TeachRecords: known forces and the frames before and after, 002 III), which the
    loop perceives and hands to a model with ``teach``; and ``final_metrics() -> dict``, its own
    measures of the final shape (002's Chamfer and Hausdorff distances), merged into metrics.json."""

    config: Any
    robot: Robot
    camera: Camera
    goal: Goal
    success: SuccessConfig
    object_info: ObjectInfo

    def ground_truth(self) -> np.ndarray | None: ...

    def reset(self) -> None: ...

    def close(self) -> None: ...


def mean_vertex_error(vertices: np.ndarray, goal: np.ndarray) -> float:
    """Mean Euclidean distance between corresponding vertices (V, 3) and (V, 3), in m."""
    return float(np.mean(np.linalg.norm(vertices - goal, axis=1)))
