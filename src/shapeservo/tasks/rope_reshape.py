"""rope-reshape-v0: a rope hangs between two grippers; reach a recorded, reachable shape.

Hanging, the rope's quasi-static shape is a function of the grippers' positions, so a goal
recorded after a seeded random gripper displacement (5-10 cm per axis) is reachable. Success:
the mean distance of the rope's vertices to the goal's below ``success.tolerance`` (1 cm) for
``success.hold_s`` (2 s), on ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.grippers import GRIPPER_NAMES, GrippersConfig
from shapeservo.sim.rope_scene import RopeSceneConfig, build_rope_world, grasp_span, grasp_vertices
from shapeservo.sim.scene import attach_connect
from shapeservo.sim.world import SimWorld
from shapeservo.tasks.dual_gripper import DualGripperTask, DualGripperTaskConfig, GoalConfig, with_separation
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number


@dataclass(frozen=True)
class RopeGoalConfig(GoalConfig):
    """``max_stretch`` bounds the goal's gripper distance as a fraction of the rope between the grasps."""

    max_stretch: float = 0.92

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("goal.max_stretch", self.max_stretch, above=0, at_most=1)  # beyond 1: Safety's bound


@dataclass(frozen=True)
class RopeReshapeConfig(RopeSceneConfig, DualGripperTaskConfig):
    goal: RopeGoalConfig = field(default_factory=RopeGoalConfig)


class RopeReshapeTask(DualGripperTask):
    """The grippers may never be farther apart than the rope between them (``grippers.max_separation``
    defaults to that length), so no command stretches the rope."""

    config_class = RopeReshapeConfig
    default_method = {"model": "broyden", "feature": "rope-curve", "controller": "gain-servo"}  # the spine's
    default_overrides: tuple[str, ...] = ()
    name = "rope-reshape-v0"
    flex = "rope"

    def build_world(self) -> SimWorld:
        return build_rope_world(self.config)

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="rope", label=OBJECT_LABEL, radius=self.config.object.radius)

    def grippers_config(self) -> GrippersConfig:
        return with_separation(self.config.grippers, grasp_span(self.config))

    def start_target(self, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The grippers move in along x until ``grippers.start_separation`` apart."""
        inward = (grasp_span(self.config) - self.config.grippers.start_separation) / 2  # >= 0: the config
        return q + np.array([inward, 0, 0, -inward, 0, 0])

    def feasible(self, target: np.ndarray) -> bool:
        return bool(np.linalg.norm(target[3:] - target[:3]) <= self.config.goal.max_stretch * grasp_span(self.config))

    def slip_grasp(self, gripper: int, distance: float) -> None:
        """Fault: the rope slides ``distance`` m through gripper ``gripper``, towards the rope's
        middle; the separation limit shrinks with the rope left between the grasps."""
        first, last = grasp_vertices(self.config)
        steps = max(1, int(round(distance / self.config.object.spacing)))
        if steps >= last - first:
            raise BadInput(f"faults.slip_distance {distance} m leaves no rope between the grippers")
        vertex = first + steps if gripper == 0 else last - steps
        name = GRIPPER_NAMES[gripper]
        attach_connect(self.world, f"grasp_{name}", f"gripper_{name}", "rope", vertex, pull=True)
        space = self.sim_robot.command_space
        span = (last - first - steps) * self.config.object.spacing
        self.sim_robot.command_space = replace(space, max_separation=min(space.max_separation or span, span))
