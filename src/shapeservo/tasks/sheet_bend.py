"""sheet-bend-v0 (000 VII-B task 3): a stiff plastic sheet hangs from two grippers that hold its
top corners; bend it to a recorded, reachable shape.

The sheet (28 x 21 cm, a shell of 9 x 7 vertices, Young 5e7 Pa, 1 mm) is built with a 1 cm bow
away from the camera, so it buckles to the same side every time (a flat sheet pushed from its ends
may snap to either side, and a goal would then not be reachable). Each gripper holds its corner
and the vertex below it. The grippers may not be farther apart than the sheet's top edge.
Success: mean vertex distance to the goal below ``success.tolerance`` (1 cm) for
``success.hold_s`` (2 s), on ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.grippers import GrippersConfig
from shapeservo.sim.objects import SheetConfig
from shapeservo.tasks.dual_gripper import DualGripperTaskConfig, GoalConfig, SheetTask, with_separation
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number


def _sheet() -> SheetConfig:
    return SheetConfig(count=(9, 7), spacing=0.035, mass=0.06, young=5e7, thickness=1e-3, damping=0.002,
                       drag=0.02, bow=0.01, rgba=(0.85, 0.85, 0.95, 1.0))


@dataclass(frozen=True)
class SheetBendConfig(DualGripperTaskConfig):
    """center: the sheet's centre as built (m); start_inward: how far (m) each gripper moves in
    along x from the corners before the start settles (a bent start)."""

    object: SheetConfig = field(default_factory=_sheet)
    center: tuple[float, float, float] = (0.0, 0.0, 0.75)
    start_inward: float = 0.02
    grippers: GrippersConfig = field(default_factory=lambda: GrippersConfig(workspace_lower=(-0.5, -0.35, 0.5)))
    goal: GoalConfig = field(default_factory=lambda: GoalConfig(displacement_min=0.02, displacement_max=0.05))
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.0, -0.75, 0.85),
                                                                      lookat=(0.0, 0.0, 0.74)))

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("start_inward", self.start_inward, at_least=0)


class SheetBendTask(SheetTask):
    config_class = SheetBendConfig
    name = "sheet-bend-v0"

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="sheet", label=OBJECT_LABEL)

    def pad_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each top corner and the vertex one spacing below it."""
        top = points[:, 2].max()
        below = np.array([0.0, 0.0, self.config.object.spacing])
        corners = [np.array([x, points[:, 1].mean(), top]) for x in (points[:, 0].min(), points[:, 0].max())]
        return tuple(np.stack([c, c - below]) for c in corners)

    def grippers_config(self) -> GrippersConfig:
        return with_separation(self.config.grippers, self.edge())

    def start_target(self, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d = self.config.start_inward
        return q + np.array([d, 0, 0, -d, 0, 0])

    def feasible(self, target: np.ndarray) -> bool:
        return bool(np.linalg.norm(target[3:] - target[:3]) <= self.edge() - self.config.start_inward)
