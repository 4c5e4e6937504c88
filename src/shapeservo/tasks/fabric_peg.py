"""fabric-peg-v0 (000 VII-B task 2): a cloth strip with a hole in its middle hangs between two
grippers that hold its short edges; bring the hole over a fixed peg and lower it onto the peg.

The strip: 36 x 12 cm, 13 x 5 vertices with the middle vertex and its triangles cut out (a hole
about 6 cm across), a soft shell. The peg: a 6 mm-radius cylinder standing on the floor at the
origin, ``peg_height`` m tall. The start is seeded: the grippers move in to ``start_separation``
apart and the hole comes to rest ``offset_min`` to ``offset_max`` m off the peg's axis along x
and y (seeded signs), above its top. The goal, recorded from there: the hole carried over the peg
at the start's height, then lowered until its centre is ``depth`` m below the peg's top (the
strip threaded on the peg). Success: mean vertex distance to the goal below
``success.tolerance`` (1 cm) for ``success.hold_s`` (2 s), on ground truth; at that error the
hole is on the peg.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.robots.safety import Safety
from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.grippers import GrippersConfig
from shapeservo.sim.objects import SheetConfig
from shapeservo.tasks import Goal
from shapeservo.tasks.dual_gripper import DualGripperTaskConfig, GoalConfig, SheetTask, with_separation
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number


def _strip() -> SheetConfig:
    return SheetConfig(count=(13, 5), spacing=0.03, mass=0.03, young=5e5, thickness=1e-3, damping=0.01,
                       drag=0.02, hole_radius=0.02, vertical=False, rgba=(0.8, 0.35, 0.45, 1.0))


@dataclass(frozen=True)
class PegGoalConfig(GoalConfig):
    """offset_min / offset_max: the start's hole offset from the peg axis (m, per axis x and y);
    depth: how far below the peg's top the goal puts the hole's centre (m)."""

    offset_min: float = 0.02
    offset_max: float = 0.05
    depth: float = 0.03

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("goal.offset_min", self.offset_min, at_least=0)
        check_number("goal.offset_max", self.offset_max, at_least=self.offset_min)
        check_number("goal.depth", self.depth, above=0)


@dataclass(frozen=True)
class FabricPegConfig(DualGripperTaskConfig):
    """center: the strip's centre as built (m); start_separation: the grippers' distance at the
    start (m); peg_height / peg_radius (m)."""

    object: SheetConfig = field(default_factory=_strip)
    center: tuple[float, float, float] = (0.0, 0.0, 0.36)
    start_separation: float = 0.30
    peg_height: float = 0.2
    peg_radius: float = 0.006
    grippers: GrippersConfig = field(default_factory=lambda: GrippersConfig(
        workspace_lower=(-0.4, -0.3, 0.15), workspace_upper=(0.4, 0.3, 0.6)))
    goal: PegGoalConfig = field(default_factory=PegGoalConfig)
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.0, -0.55, 0.62),
                                                                      lookat=(0.0, 0.0, 0.25)))

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("start_separation", "peg_height", "peg_radius"):
            check_number(name, getattr(self, name), above=0)


class FabricPegTask(SheetTask):
    config_class = FabricPegConfig
    name = "fabric-peg-v0"

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="cloth", label=OBJECT_LABEL)

    def props(self) -> str:
        c = self.config
        return (f'\n    <geom name="peg" type="cylinder" size="{c.peg_radius:g} {c.peg_height / 2:g}"'
                f' pos="0 0 {c.peg_height / 2:g}" rgba="0.45 0.3 0.2 1"/>')

    def pad_points(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every vertex of each short edge."""
        return tuple(points[np.isclose(points[:, 0], x)] for x in (points[:, 0].min(), points[:, 0].max()))

    def grippers_config(self) -> GrippersConfig:
        return with_separation(self.config.grippers, self.edge())

    def hole_ring(self) -> np.ndarray:
        """Indices of the vertices around the hole (within 1.5 spacings of the strip's centre)."""
        rest = self.rest_points() - np.asarray(self.config.center)
        return np.flatnonzero(np.linalg.norm(rest[:, :2], axis=1) < 1.5 * self.config.object.spacing)

    def hole_centre(self) -> np.ndarray:
        """(3,) the hole's centre now: the mean of its ring of vertices (ground truth)."""
        return self.ground_truth()[self.hole_ring()].mean(axis=0)

    def start_target(self, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """In to ``start_separation``, the strip's middle a seeded offset off the peg's axis."""
        g = self.config.goal
        inward = (self.edge() - self.config.start_separation) / 2
        offset = rng.uniform(g.offset_min, g.offset_max, size=2) * rng.choice([-1.0, 1.0], size=2)
        shift = np.array([offset[0], offset[1], 0.0])
        return q + np.concatenate([shift + [inward, 0, 0], shift + [-inward, 0, 0]])

    def record_goal(self, robot: Safety, rng: np.random.Generator) -> Goal:
        """Over the peg at the start's height, then down until the hole is ``depth`` below its top."""
        path = self.goal_path()
        hole = self.hole_centre()
        over = self.start_q - np.tile([hole[0], hole[1], 0.0], 2)
        path.reach(robot, self.reachable_target(over))
        drop = self.config.peg_height - self.config.goal.depth - self.hole_centre()[2]
        path.reach(robot, self.reachable_target(over + np.array([0, 0, drop, 0, 0, drop])))
        return path.goal()
