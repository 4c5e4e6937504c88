"""rope-reshape-v0: a rope hangs between two grippers; reach a recorded, reachable shape.

Hanging, the rope's quasi-static shape is a function of the grippers' positions, so a goal
recorded after a seeded random gripper displacement (5-10 cm per axis) is reachable.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.sim.camera import SimCamera
from shapeservo.sim.grippers import GRIPPER_NAMES, SimGrippers
from shapeservo.sim.rope_scene import (
    RopeSceneConfig,
    attach_connect,
    build_rope_world,
    grasp_span,
    grasp_vertices,
    kick,
    release_connect,
)
from shapeservo.tasks import Goal, SuccessConfig
from shapeservo.types import OBJECT_LABEL, ObjectInfo


@dataclass(frozen=True)
class GoalConfig:
    """Per-axis gripper displacement magnitudes in [displacement_min, displacement_max] m, random
    signs; executed at ``speed`` m/s and left to settle ``settle_s`` s before the goal is recorded.
    ``max_stretch`` bounds the gripper distance as a fraction of the rope between the grasps."""

    displacement_min: float = 0.05
    displacement_max: float = 0.10
    speed: float = 0.05
    settle_s: float = 3.0
    max_stretch: float = 0.92
    workspace_margin: float = 0.02


@dataclass(frozen=True)
class RopeReshapeConfig(RopeSceneConfig):
    goal: GoalConfig = field(default_factory=GoalConfig)
    success: SuccessConfig = field(default_factory=SuccessConfig)
    start_settle_s: float = 3.0


class RopeReshapeTask:
    """Builds the world, moves the grippers in to the start, records a goal, then resets.

    The grippers may never be farther apart than the rope between them (``grippers.max_separation``
    defaults to that length), so no command stretches the rope."""

    config_class = RopeReshapeConfig
    default_method = {"model": "broyden", "feature": "rope-curve", "controller": "gain-servo"}  # the spine's

    def __init__(self, config: RopeReshapeConfig | None = None, seed: int = 0) -> None:
        self.config = config or RopeReshapeConfig()
        self.seed = seed
        self.success = self.config.success
        c = self.config
        self.object_info = ObjectInfo(kind="rope", label=OBJECT_LABEL, radius=c.object.radius)
        self.world = build_rope_world(c)
        grippers = c.grippers if c.grippers.max_separation is not None else \
            replace(c.grippers, max_separation=grasp_span(c))
        self.robot = self._grippers = SimGrippers(self.world, grippers)
        self._grasp_model = (self.world.model.eq_obj2id.copy(), self.world.model.eq_data.copy())
        self._space = self.robot.command_space
        self.camera = SimCamera(self.world, c.camera, robot_bodies=tuple(f"gripper_{g}" for g in GRIPPER_NAMES))
        try:
            self._setup(np.random.default_rng(seed))
        except BaseException:  # a task that cannot be built leaves no GL context behind
            self.camera.close()
            raise

    def _setup(self, rng: np.random.Generator) -> None:
        """Grippers in to the start, settle, record the goal, back to the start; every motion
        through Safety, so the task's own moves keep the limits too."""
        c = self.config
        safe = Safety(self.robot)
        inward = (grasp_span(c) - c.grippers.start_separation) / 2
        if inward < 0:
            raise BadInput(f"grippers.start_separation {c.grippers.start_separation} m exceeds the grasped rope")
        self.start_q = self.robot.state().q + np.array([inward, 0, 0, -inward, 0, 0])
        move_to(safe, self.start_q, c.goal.speed)
        hold(safe, c.start_settle_s)
        self._start_state = self.world.get_state()
        self.goal = self._record_goal(safe, rng)
        self.reset()

    def _goal_target(self, rng: np.random.Generator) -> np.ndarray:
        c = self.config
        span = grasp_span(c)
        space = self.robot.command_space
        lo = space.position_lower + c.goal.workspace_margin
        hi = space.position_upper - c.goal.workspace_margin
        for _ in range(1000):
            magnitude = rng.uniform(c.goal.displacement_min, c.goal.displacement_max, size=6)
            target = self.start_q + magnitude * rng.choice([-1.0, 1.0], size=6)
            apart = np.linalg.norm(target[3:] - target[:3])
            if np.all((target >= lo) & (target <= hi)) and apart <= c.goal.max_stretch * span:
                return target
        raise BadInput("rope-reshape: no goal displacement fits the workspace and the rope length")

    def _record_goal(self, robot: Safety, rng: np.random.Generator) -> Goal:
        target = self._goal_target(rng)
        move_to(robot, target, self.config.goal.speed)
        hold(robot, self.config.goal.settle_s)
        return Goal(frame=self.camera.capture(), vertices=self.ground_truth(), q=self.robot.state().q)

    def ground_truth(self) -> np.ndarray:
        """(V, 3) rope vertices, world frame."""
        return self.world.flex_vertices(0)

    def reset(self) -> None:
        """The start state: grippers at the start, both grasps on their vertices."""
        m = self.world.model
        m.eq_obj2id[:], m.eq_data[:] = self._grasp_model  # a slip fault retargets the grasps
        self._grippers.command_space = self._space
        self.world.set_state(self._start_state)

    def release_grasp(self, gripper: int) -> None:
        """Fault: gripper ``gripper`` (0 left, 1 right) lets go of the rope."""
        release_connect(self.world, f"grasp_{GRIPPER_NAMES[gripper]}")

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
        space = self._grippers.command_space
        span = (last - first - steps) * self.config.object.spacing
        self._grippers.command_space = replace(space, max_separation=min(space.max_separation or span, span))

    def blow_up(self) -> None:
        """Fault: a physics blow-up (every velocity set huge; the next step diverges)."""
        kick(self.world)

    def close(self) -> None:
        self.camera.close()
