"""What every dual-gripper task shares (on ``SimTask``): the scene with the grippers' pads on the
object, a goal of seeded gripper displacements, the slip fault.

A task family subclasses ``DualGripperTask`` and supplies the object (its MJCF, rest points and
pad points), its facts, and optionally its start and its goal displacement.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.grippers import GRIPPER_NAMES, GrippersConfig, SimGrippers, pad_equalities
from shapeservo.sim.objects import nearest_vertices, sheet_xml
from shapeservo.sim.scene import Grasp, SceneConfig, build_world, scene_xml
from shapeservo.sim.world import SimWorld
from shapeservo.tasks import SuccessConfig
from shapeservo.tasks.sim_task import SimTask
from shapeservo.types import check_number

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
    ``workspace_margin`` m inside the workspace box. ``keep_path``: keep every tick's frame on the
    way (``Goal.path``, for a tracker; a run with one sets it unless the task's ``default_overrides``
    turn it off)."""

    displacement_min: float = 0.05
    displacement_max: float = 0.10
    axis_scale: tuple[float, float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    speed: float = 0.05
    settle_s: float = 3.0
    workspace_margin: float = 0.02
    keep_path: bool = False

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

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("start_settle_s", self.start_settle_s, at_least=0)


class DualGripperTask(SimTask):
    """A task of two Cartesian grippers (000's dual arm): the world from ``sim/scene.py`` with the
    grippers' pads on the object, a goal of seeded per-axis gripper displacements."""

    config_class: type[DualGripperTaskConfig] = DualGripperTaskConfig
    default_method: dict[str, str] = DEFAULT_000_METHOD
    default_overrides: tuple[str, ...] = DEFAULT_000_OVERRIDES
    name = "dual-gripper"
    holders = GRIPPER_NAMES
    robot_bodies = tuple(f"gripper_{g}" for g in GRIPPER_NAMES)

    # --- what a task family supplies -------------------------------------------------------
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

    def make_robot(self, world: SimWorld) -> SimGrippers:
        return SimGrippers(world, self.grippers_config())

    def grippers_config(self) -> GrippersConfig:
        """The grippers' limits (the rope adds its separation bound)."""
        return self.config.grippers

    # --- shared by the gripper tasks ---------------------------------------------------------
    def goal_target(self, rng: np.random.Generator) -> np.ndarray:
        """(6,) the start plus a seeded displacement that fits the workspace and ``feasible``."""
        g = self.config.goal
        scale = np.asarray(g.axis_scale, float)

        def draw() -> np.ndarray:
            magnitude = rng.uniform(g.displacement_min, g.displacement_max, size=6)
            return self.start_q + scale * magnitude * rng.choice([-1.0, 1.0], size=6)

        return self.first_fitting(draw)

    def first_fitting(self, draw: Callable[[], np.ndarray], tries: int = 1000) -> np.ndarray:
        """The first of up to ``tries`` targets (6,) from ``draw()`` inside the workspace (less the
        goal's margin) that passes ``feasible``; BadInput when none does."""
        g, space = self.config.goal, self.robot.command_space
        lo, hi = space.position_lower + g.workspace_margin, space.position_upper - g.workspace_margin
        for _ in range(tries):
            target = draw()
            if np.all((target >= lo) & (target <= hi)) and self.feasible(target):
                return target
        raise BadInput(f"{self.name}: no goal displacement fits the workspace and the object")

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
