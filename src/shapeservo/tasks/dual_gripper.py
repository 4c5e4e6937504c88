"""What every dual-gripper task shares: build the world, move to the start and settle, record a
reachable goal after a seeded gripper displacement, reset, and the injectable faults.

A task family subclasses ``DualGripperTask`` and supplies ``build_world`` (a scene composed from
``sim/``), the object's facts, and optionally its start and its goal displacement. Quasi-statically
the object's shape is a function of the grippers' positions (wherever friction does not remember a
path), so a goal recorded after a displacement from the start is reachable by the servo.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.sim.camera import SimCamera
from shapeservo.sim.grippers import GRIPPER_NAMES, GrippersConfig, SimGrippers, pad_equalities
from shapeservo.sim.objects import nearest_vertices, sheet_xml
from shapeservo.sim.scene import Grasp, SceneConfig, build_world, kick, release_gripper, scene_xml
from shapeservo.sim.world import SimWorld
from shapeservo.tasks import Goal, SuccessConfig
from shapeservo.types import ObjectInfo, check_number

DEFAULT_000_METHOD = {"model": "dnn", "feature": "fpfh-pca", "controller": "gain-servo"}  # paper 000's
# the settings 000's method runs with on every task: a deterministic resampling, so the histogram
# feature carries the camera's noise and not the sampler's (SIM_NOTES: the sampler's noise swamps it),
# and 000 VII-B's 100 frames of random exploration (with 40, the inverse map from the 33-d feature
# is fitted from barely more samples than it has inputs: sheet-bend seed 0 diverged, with 100 it
# succeeded at 2.0 s)
DEFAULT_000_OVERRIDES = ("perception.sampling=stride", "loop.explore_samples=100")


@dataclass(frozen=True)
class GoalConfig:
    """Per-axis gripper displacement magnitudes in [displacement_min, displacement_max] m, random
    signs, scaled per command axis by ``axis_scale`` (6,) (0 keeps that axis); executed at
    ``speed`` m/s and left to settle ``settle_s`` s before the goal is recorded; the target keeps
    ``workspace_margin`` m inside the workspace box."""

    displacement_min: float = 0.05
    displacement_max: float = 0.10
    axis_scale: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    speed: float = 0.05
    settle_s: float = 3.0
    workspace_margin: float = 0.02

    def __post_init__(self) -> None:
        check_number("goal.displacement_min", self.displacement_min, at_least=0)
        check_number("goal.displacement_max", self.displacement_max, at_least=self.displacement_min)
        if len(self.axis_scale) != 6:
            raise BadInput(f"goal.axis_scale must be six numbers, got {self.axis_scale!r}")
        for i, a in enumerate(self.axis_scale):
            check_number(f"goal.axis_scale[{i}]", a, at_least=0)
        check_number("goal.speed", self.speed, above=0)
        check_number("goal.settle_s", self.settle_s, at_least=0)
        check_number("goal.workspace_margin", self.workspace_margin, at_least=0)


@dataclass(frozen=True)
class DualGripperTaskConfig(SceneConfig):
    """The scene plus the goal, the success criterion and the start's settling time (s)."""

    goal: GoalConfig = field(default_factory=GoalConfig)
    success: SuccessConfig = field(default_factory=SuccessConfig)
    start_settle_s: float = 3.0


class DualGripperTask:
    """Builds the world, moves the grippers to the start, records a goal, then resets; every motion
    through Safety, so the task's own moves keep the limits too."""

    config_class: type[DualGripperTaskConfig] = DualGripperTaskConfig
    default_method: dict[str, str] = DEFAULT_000_METHOD
    default_overrides: tuple[str, ...] = DEFAULT_000_OVERRIDES
    name = "dual-gripper"  # the task id, for messages
    flex = "object"

    def __init__(self, config: Any = None, seed: int = 0) -> None:
        self.config = config or self.config_class()
        self.seed = seed
        self.success = self.config.success
        self.object_info = self.make_object_info()
        self.world = self.build_world()
        self.robot = self._grippers = SimGrippers(self.world, self.grippers_config())
        self._grasp_model = (self.world.model.eq_obj2id.copy(), self.world.model.eq_data.copy())
        self._space = self.robot.command_space
        self.camera = SimCamera(self.world, self.config.camera,
                                robot_bodies=tuple(f"gripper_{g}" for g in GRIPPER_NAMES))
        try:
            self._setup(np.random.default_rng(seed))
        except BaseException:  # a task that cannot be built leaves no GL context behind
            self.camera.close()
            raise

    # --- what a task family supplies -------------------------------------------------------
    def make_object_info(self) -> ObjectInfo:
        raise NotImplementedError

    def object_xml(self) -> str:
        """The object's ``<flexcomp>`` named ``self.flex``, centred at ``config.center``."""
        raise NotImplementedError

    def rest_points(self) -> np.ndarray:
        """(V, 3) the object's vertices as built, world frame, in the flex's vertex order."""
        raise NotImplementedError

    def pad_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per gripper (k, 3): where on the object ``points`` (V, 3) its pad holds."""
        raise NotImplementedError

    def props(self) -> str:
        """Fixed MJCF worldbody elements beside the object (a peg); none by default."""
        return ""

    def build_world(self) -> SimWorld:
        """The scene: the object, the grippers on the vertices nearest their pad points, the props."""
        points = self.rest_points()
        pads = tuple(tuple(nearest_vertices(points, p)) for p in self.pad_points(points))
        grasp = Grasp(starts=np.array([points[list(p)].mean(axis=0) for p in pads]), pads=pads)
        xml = scene_xml(self.name, self.config, self.object_xml(), self.flex, grasp, self.props())
        return build_world(xml, self.flex, grasp, self.config.object.drag)

    def grippers_config(self) -> GrippersConfig:
        """The grippers' limits (the rope adds its separation bound)."""
        return self.config.grippers

    def start_target(self, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(6,) where the grippers go from where they were built, ``q``, before the start settles
        (``rng``: the task's seeded stream, for a random start)."""
        return q

    def feasible(self, target: np.ndarray) -> bool:
        """Whether goal target (6,) may be used (beyond the workspace box)."""
        return True

    # --- shared --------------------------------------------------------------------------
    def _setup(self, rng: np.random.Generator) -> None:
        safe = Safety(self.robot)
        self.start_q = self.start_target(self.robot.state().q, rng)
        move_to(safe, self.start_q, self.config.goal.speed)
        hold(safe, self.config.start_settle_s)
        self._start_state = self.world.get_state()
        self.goal = self.record_goal(safe, rng)
        self.reset()

    def goal_target(self, rng: np.random.Generator) -> np.ndarray:
        """(6,) the start plus a seeded displacement that fits the workspace and ``feasible``."""
        g = self.config.goal
        space = self.robot.command_space
        lo = space.position_lower + g.workspace_margin
        hi = space.position_upper - g.workspace_margin
        scale = np.asarray(g.axis_scale, float)
        for _ in range(1000):
            magnitude = rng.uniform(g.displacement_min, g.displacement_max, size=6)
            target = self.start_q + scale * magnitude * rng.choice([-1.0, 1.0], size=6)
            if np.all((target >= lo) & (target <= hi)) and self.feasible(target):
                return target
        raise BadInput(f"{self.name}: no goal displacement fits the workspace and the object")

    def reachable_target(self, target: np.ndarray) -> np.ndarray:
        """``target`` (6,), or BadInput when it leaves the workspace box (less the goal's margin) or
        fails ``feasible``: a task's own goal rule may not ask for what Safety would refuse."""
        space, margin = self.robot.command_space, self.config.goal.workspace_margin
        inside = np.all(target >= space.position_lower + margin) and np.all(target <= space.position_upper - margin)
        if not (inside and self.feasible(target)):
            raise BadInput(f"{self.name}: goal target {np.round(target, 4)} leaves the workspace or the object")
        return target

    def record_goal(self, robot: Safety, rng: np.random.Generator) -> Goal:
        move_to(robot, self.reachable_target(self.goal_target(rng)), self.config.goal.speed)
        hold(robot, self.config.goal.settle_s)
        return Goal(frame=self.camera.capture(), vertices=self.ground_truth(), q=self.robot.state().q)

    def ground_truth(self) -> np.ndarray:
        """(V, 3) the object's vertices, world frame."""
        return self.world.flex_vertices(0)

    def reset(self) -> None:
        """The start state: grippers at the start, every grasp on its vertices."""
        m = self.world.model
        m.eq_obj2id[:], m.eq_data[:] = self._grasp_model  # a slip fault retargets the grasps
        self._grippers.command_space = self._space
        self.world.set_state(self._start_state)

    def release_grasp(self, gripper: int) -> None:
        """Fault: gripper ``gripper`` (0 left, 1 right) lets go of the object."""
        release_gripper(self.world, gripper)

    def slip_grasp(self, gripper: int, distance: float) -> None:
        """Fault: the object slides ``distance`` m through gripper ``gripper``: each pad vertex is now
        held that much farther from the other gripper (less object between them, as a slipping rope)."""
        m = self.world.model
        q = self.robot.state().q
        away = q[:3] - q[3:] if gripper == 0 else q[3:] - q[:3]
        norm = float(np.linalg.norm(away))
        if norm < 1e-9:
            raise BadInput("slip_grasp: the grippers coincide, no direction to slip along")
        R = self.world.data.xmat[m.body(f"gripper_{GRIPPER_NAMES[gripper]}").id].reshape(3, 3)
        for k in pad_equalities(m, GRIPPER_NAMES[gripper]):
            m.eq_data[k, 0:3] += R.T @ (away / norm * distance)

    def blow_up(self) -> None:
        """Fault: a physics blow-up (every velocity set huge; the next step diverges)."""
        kick(self.world)

    def close(self) -> None:
        self.camera.close()


class SheetTask(DualGripperTask):
    """A task whose object is a sheet (``config.object`` a SheetConfig centred at ``config.center``)."""

    def object_xml(self) -> str:
        return sheet_xml(self.flex, self.config.object, self.config.center)

    def rest_points(self) -> np.ndarray:
        return self.config.object.mesh()[0] + np.asarray(self.config.center)

    def edge(self) -> float:
        """The sheet's length along x (m), the widest the grippers may hold it along that edge."""
        return (self.config.object.count[0] - 1) * self.config.object.spacing


def with_separation(grippers: GrippersConfig, span: float) -> GrippersConfig:
    """``grippers`` with ``max_separation`` := ``span`` m unless the config names one."""
    return grippers if grippers.max_separation is not None else replace(grippers, max_separation=span)
