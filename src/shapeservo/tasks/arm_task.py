"""What every single-arm task shares (on ``SimTask``): the simulated UR10e of ``sim/arm.py`` placed
so that its tool centre point is at the object's grasp at the start, its pad holding those
vertices, the object's fixed part pinned, and a goal of seeded joint displacements (001 V-D).

A task family subclasses ``ArmTask`` and supplies the object (MJCF, rest points), the vertices the
tool holds, the keypoints and the region of interest.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.arm import ARM_BODIES, ARM_NAME, ArmConfig, SimArm, arm_xml, dh_forward
from shapeservo.sim.grippers import grasp_names
from shapeservo.sim.scene import WorldConfig, attach_connect, compile_world, world_xml
from shapeservo.sim.world import SimWorld
from shapeservo.tasks import SuccessConfig
from shapeservo.tasks.sim_task import SimTask
from shapeservo.types import check_number

DEFAULT_001_METHOD = {"model": "fuzzy", "feature": "keypoints-oracle", "controller": "ppc"}  # paper 001's
# 001 V-D: 100 samples of random motion near the start fit the fuzzy centres; joint moves of up to
# 0.02 rad (1-2 cm at the tool) at the arm's 0.04 rad/s. The servo runs at least 30 s (001's runs
# last 30-60 s) so that the steady-state window of e-bar (metrics.window_s) lies past the transient
# rather than at the first moment success has held
DEFAULT_001_OVERRIDES = ("loop.explore_samples=100", "loop.explore_amplitude=0.02", "loop.explore_speed=0.04",
                         "loop.min_time_s=30.0")


@dataclass(frozen=True)
class JointGoalConfig:
    """Per-joint offsets uniform in +-``joint_offset`` rad (6,), redrawn until the tool centre moves
    ``tool_move_min`` to ``tool_move_max`` m and ``feasible`` holds; executed at ``speed`` rad/s and
    left to settle ``settle_s`` s; the target keeps ``workspace_margin`` rad inside the joint limits.
    ``keep_path``: keep every tick's frame on the way (``Goal.path``, for a tracker; a run with one
    sets it unless the task's ``default_overrides`` turn it off)."""

    joint_offset: tuple[float, float, float, float, float, float] = (0.08, 0.08, 0.08, 0.15, 0.15, 0.15)
    tool_move_min: float = 0.02
    tool_move_max: float = 0.06
    speed: float = 0.04
    settle_s: float = 3.0
    workspace_margin: float = 0.02
    keep_path: bool = False

    def __post_init__(self) -> None:
        if len(self.joint_offset) != 6:
            raise BadInput(f"goal.joint_offset must be six numbers (rad), got {self.joint_offset!r}")
        for i, a in enumerate(self.joint_offset):
            check_number(f"goal.joint_offset[{i}]", a, at_least=0)
        check_number("goal.tool_move_min", self.tool_move_min, at_least=0)
        check_number("goal.tool_move_max", self.tool_move_max, above=self.tool_move_min)
        check_number("goal.speed", self.speed, above=0)
        check_number("goal.settle_s", self.settle_s, at_least=0)
        check_number("goal.workspace_margin", self.workspace_margin, at_least=0)


@dataclass(frozen=True)
class ArmTaskConfig(WorldConfig):
    """The world, the arm (its base is placed by the task; ``joint_range``: the joint limits are
    q_start +- this, rad), the goal, the success criterion and the start's settling time (s)."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    joint_range: float = 0.6
    goal: JointGoalConfig = field(default_factory=JointGoalConfig)
    success: SuccessConfig = field(default_factory=lambda: SuccessConfig(tolerance=0.005, hold_s=2.0,
                                                                         max_time_s=90.0))
    start_settle_s: float = 3.0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("joint_range", self.joint_range, above=0, at_most=np.pi)
        check_number("start_settle_s", self.start_settle_s, at_least=0)

    @property
    def command_speed(self) -> float:
        """The robot's per-joint command bound (rad/s)."""
        return self.arm.max_joint_speed


def tool_point(arm: ArmConfig, q: np.ndarray) -> np.ndarray:
    """(3,) the tool centre point of ``arm`` at joint angles q (6,), world frame (DH model)."""
    return (dh_forward(q, arm.base_pose) @ [0.0, 0.0, arm.tool_offset, 1.0])[:3]


class ArmTask(SimTask):
    """A task of one UR10e-like arm holding the object with its pad (001's soft gripper)."""

    config_class: type[ArmTaskConfig] = ArmTaskConfig
    default_method: dict[str, str] = DEFAULT_001_METHOD
    default_overrides: tuple[str, ...] = DEFAULT_001_OVERRIDES
    name = "arm-task"
    holders = (ARM_NAME,)
    robot_bodies = ARM_BODIES

    # --- what a task family supplies -------------------------------------------------------
    def object_xml(self) -> str:
        """The object's ``<flexcomp>`` named ``self.flex``, its fixed part pinned."""
        raise NotImplementedError

    def rest_points(self) -> np.ndarray:
        """(V, 3) the object's vertices as built, world frame, in the flex's vertex order."""
        raise NotImplementedError

    def tool_vertices(self, points: np.ndarray) -> list[int]:
        """Indices of the vertices of ``points`` (V, 3) the tool's pad holds."""
        raise NotImplementedError

    def object_drag(self) -> float:
        """The linear damping (N s/m) on every vertex dof."""
        return float(self.config.object.drag)

    def object_twist_damping(self) -> float | None:
        """The damping of a rod's twist hinges, None for an object without them."""
        return None

    def props(self) -> str:
        """Fixed MJCF worldbody elements beside the object (a clamp, a mannequin); none by default."""
        return ""

    # --- shared by the arm tasks --------------------------------------------------------------
    def arm_config(self, points: np.ndarray, held: list[int]) -> ArmConfig:
        """The arm with its base placed so that the tool centre point at q_start sits on the centroid
        of the ``held`` vertices of ``points`` (V, 3), one pad connect per held vertex, joint limits
        q_start +- joint_range."""
        cfg = self.config.arm
        q0 = np.array(cfg.q_start)
        base = points[held].mean(axis=0) - tool_point(replace(cfg, base_position=(0.0, 0.0, 0.0)), q0)
        lower = np.maximum(q0 - self.config.joint_range, cfg.joint_lower)
        upper = np.minimum(q0 + self.config.joint_range, cfg.joint_upper)
        return replace(cfg, base_position=tuple(base), joint_lower=tuple(lower), joint_upper=tuple(upper),
                       pad_offsets=((0.0, 0.0),) * len(held))

    def build_world(self) -> SimWorld:
        """The scene: the object, the arm at its grasp, the pad holding the vertices where they are."""
        points = self.rest_points()
        held = self.tool_vertices(points)
        self._arm = self.arm_config(points, held)
        robot = arm_xml(self._arm, pad=[f"{self.flex}_{v}" for v in held])
        world = compile_world(world_xml(self.name, self.config, self.object_xml(), robot, self.props()),
                              self.flex, self.object_drag(), self.object_twist_damping())
        for equality, vertex in zip(grasp_names(ARM_NAME, len(held)), held):
            attach_connect(world, equality, "arm_tool", self.flex, vertex)
        return world

    def make_robot(self, world: SimWorld) -> SimArm:
        return SimArm(world, self._arm)

    def tool_point(self, q: np.ndarray) -> np.ndarray:
        """(3,) the tool centre point at joint angles q (6,), world frame (DH model)."""
        return tool_point(self._arm, q)

    def goal_target(self, rng: np.random.Generator) -> np.ndarray:
        """(6,) the start plus seeded joint offsets that move the tool by the goal's distance range,
        fit the joint limits and ``feasible``."""
        g = self.config.goal
        space = self.robot.command_space
        lo, hi = space.position_lower + g.workspace_margin, space.position_upper - g.workspace_margin
        tool0 = self.tool_point(self.start_q)
        for _ in range(1000):
            target = self.start_q + rng.uniform(-1.0, 1.0, size=6) * np.asarray(g.joint_offset)
            move = float(np.linalg.norm(self.tool_point(target) - tool0))
            if np.all((target >= lo) & (target <= hi)) and g.tool_move_min <= move <= g.tool_move_max \
                    and self.feasible(target):
                return target
        raise BadInput(f"{self.name}: no joint displacement fits the limits, the tool's range and the object")
