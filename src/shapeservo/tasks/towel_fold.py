"""towel-fold-v0 (000 VII-B task 4): a towel lies flat on the table; two grippers hold its near
corners, lifted; fold it over itself to a recorded, reachable fold.

The towel: 27 x 27 cm, 10 x 10 vertices, a soft shell with self-collision on (a fold lies on
itself instead of passing through). The start lifts the near corners ``start_lift`` m; the goal
carries them forward over the towel by a seeded fraction of its length (``fold_min`` to
``fold_max``), down to a seeded height, with small seeded sideways offsets. Friction with the table
(0.3) makes the part still lying on it remember its path a little. Success: mean vertex distance to the
goal below ``success.tolerance`` (2 cm, 7 % of the towel's side) for ``success.hold_s`` (2 s), on
ground truth. The tolerance is wider than the other tasks' because the fold remembers its path:
with perfect perception (the oracle feature) a servo that takes another path than the goal's
settles 1.4-1.6 cm from it and no command brings it closer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.grippers import GrippersConfig
from shapeservo.sim.objects import SheetConfig
from shapeservo.tasks import SuccessConfig
from shapeservo.tasks.dual_gripper import DualGripperTaskConfig, GoalConfig, SheetTask
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number


def _towel() -> SheetConfig:
    return SheetConfig(count=(10, 10), spacing=0.03, mass=0.06, young=5e5, thickness=1e-3, damping=0.01,
                       drag=0.02, radius=0.004, friction=0.3, selfcollide="auto", vertical=False,
                       rgba=(0.3, 0.55, 0.85, 1.0))


@dataclass(frozen=True)
class FoldGoalConfig(GoalConfig):
    """fold_min / fold_max: how far forward (fraction of the towel's length) the corners go;
    height_min / height_max: where they are held above the table (m); displacement_max bounds
    the sideways offsets (m)."""

    fold_min: float = 0.4
    fold_max: float = 0.7
    height_min: float = 0.03
    height_max: float = 0.06
    displacement_min: float = 0.0
    displacement_max: float = 0.02

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("goal.fold_min", self.fold_min, above=0)
        check_number("goal.fold_max", self.fold_max, at_least=self.fold_min, at_most=1)
        check_number("goal.height_min", self.height_min, above=0)
        check_number("goal.height_max", self.height_max, at_least=self.height_min)


@dataclass(frozen=True)
class TowelFoldConfig(DualGripperTaskConfig):
    """center: the towel's centre as built (m); start_lift: how high (m) the corners are lifted."""

    object: SheetConfig = field(default_factory=_towel)
    center: tuple[float, float, float] = (0.0, 0.0, 0.006)
    start_lift: float = 0.08
    solver: str = "CG"
    grippers: GrippersConfig = field(default_factory=lambda: GrippersConfig(
        workspace_lower=(-0.4, -0.3, 0.015), workspace_upper=(0.4, 0.3, 0.4)))
    goal: FoldGoalConfig = field(default_factory=FoldGoalConfig)
    success: SuccessConfig = field(default_factory=lambda: SuccessConfig(tolerance=0.02))
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.0, -0.55, 0.55),
                                                                      lookat=(0.0, 0.0, 0.0)))

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("start_lift", self.start_lift, above=0)


class TowelFoldTask(SheetTask):
    config_class = TowelFoldConfig
    name = "towel-fold-v0"

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="cloth", label=OBJECT_LABEL)

    def pad_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The two corners nearest the camera (smallest y)."""
        y, z = points[:, 1].min(), points[:, 2].mean()
        return tuple(np.array([[x, y, z]]) for x in (points[:, 0].min(), points[:, 0].max()))

    def start_target(self, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return q + np.array([0, 0, 1.0, 0, 0, 1.0]) * self.config.start_lift

    def goal_target(self, rng: np.random.Generator) -> np.ndarray:
        """Both corners forward by a seeded fold, held at a seeded height, with sideways offsets."""
        g = self.config.goal
        length = (self.config.object.count[1] - 1) * self.config.object.spacing
        forward = rng.uniform(g.fold_min, g.fold_max) * length
        height = rng.uniform(g.height_min, g.height_max)
        target = self.start_q.copy()
        target[[1, 4]] += forward
        target[[2, 5]] = self.config.center[2] + height
        target[[0, 3]] += rng.uniform(-g.displacement_max, g.displacement_max, size=2)
        return target
