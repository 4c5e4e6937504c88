"""sponge-v0 (000 VII-B task 5): a soft block held in the air by two grippers along its two top
edges (left and right); squeeze and twist it to a recorded, reachable shape.

The sponge: 10 x 6 x 4 cm, 6 x 4 x 3 vertices (tetrahedral flex, Young 2e4 Pa). Each gripper's
pad holds the 4 vertices of one top edge. The goal squeezes the grippers together by a seeded
``squeeze_min`` to ``squeeze_max`` m each, twists the sponge about the vertical by moving them
``twist_min`` to ``twist_max`` m apart along y (seeded sign), and shifts both by up to
``displacement_max`` m per axis. Success: mean vertex distance to the goal below
``success.tolerance`` (5 mm, a tenth of the sponge's size) for ``success.hold_s`` (2 s), on
ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.grippers import GrippersConfig
from shapeservo.sim.objects import BlockConfig, block_xml
from shapeservo.tasks import SuccessConfig
from shapeservo.tasks.dual_gripper import DualGripperTask, DualGripperTaskConfig, GoalConfig, with_separation
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number


@dataclass(frozen=True)
class SqueezeGoalConfig(GoalConfig):
    squeeze_min: float = 0.008
    squeeze_max: float = 0.02
    twist_min: float = 0.01
    twist_max: float = 0.02
    displacement_min: float = 0.0
    displacement_max: float = 0.03

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("goal.squeeze_min", self.squeeze_min, at_least=0)
        check_number("goal.squeeze_max", self.squeeze_max, at_least=self.squeeze_min)
        check_number("goal.twist_min", self.twist_min, at_least=0)
        check_number("goal.twist_max", self.twist_max, at_least=self.twist_min)


@dataclass(frozen=True)
class SpongeConfig(DualGripperTaskConfig):
    """center: the sponge's centre as built (m)."""

    object: BlockConfig = field(default_factory=BlockConfig)
    center: tuple[float, float, float] = (0.0, 0.0, 0.75)
    goal: SqueezeGoalConfig = field(default_factory=SqueezeGoalConfig)
    success: SuccessConfig = field(default_factory=lambda: SuccessConfig(tolerance=0.005))
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.0, -0.3, 0.9),
                                                                      lookat=(0.0, 0.0, 0.74)))


class SpongeTask(DualGripperTask):
    config_class = SpongeConfig
    name = "sponge-v0"

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="sponge", label=OBJECT_LABEL)

    def object_xml(self) -> str:
        return block_xml(self.flex, self.config.object, self.config.center)

    def rest_points(self) -> np.ndarray:
        return self.config.object.rest_positions() + np.asarray(self.config.center)

    def pad_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The vertices of the top edge of the left face, and of the right face."""
        top = np.isclose(points[:, 2], points[:, 2].max())
        return tuple(points[top & np.isclose(points[:, 0], x)] for x in (points[:, 0].min(), points[:, 0].max()))

    def grippers_config(self) -> GrippersConfig:
        """The grippers' targets may be at most 1.5 sponge lengths apart: a stretched sponge pulls
        back, so the grippers trail their targets by force / kp, and a tighter bound on the targets
        would stop a gripper short of a position the sponge can reach."""
        return with_separation(self.config.grippers, 1.5 * float(self.config.object.size[0]))

    def goal_target(self, rng: np.random.Generator) -> np.ndarray:
        """Squeezed, twisted and shifted from the start."""
        g = self.config.goal
        squeeze = rng.uniform(g.squeeze_min, g.squeeze_max)
        twist = rng.uniform(g.twist_min, g.twist_max) * rng.choice([-1.0, 1.0])
        shift = rng.uniform(-g.displacement_max, g.displacement_max, size=3)
        return self.start_q + np.concatenate([shift + [squeeze, twist, 0], shift + [-squeeze, -twist, 0]])
