"""rope-docking-v0 (001 V-D task 2): the arm's pad holds one end of a red rope; the servo shapes it
so that its free end meets the end of a static green rope.

The red rope: 36 cm, 25 vertices (an elastic rod, Young 1e7 Pa), built straight along x; the pad
holds its first ``held`` vertices, so the rest cantilevers out and droops. The goal: seeded joint
offsets (``ArmTask``) that move the tool 2-6 cm; after the rope has settled there, the green rope
(a static capsule, not a flex, no collisions) is placed on the red rope's end tangent, its end
``dock_gap`` m beyond the red rope's free end (surface to surface), and only then is the goal
frame captured, so every goal frame shows the docking target.
Keypoints: 001 takes one on the static rope and three on the moving one; a static point has zero
error by construction, so this task takes four on the red rope instead: a third and two thirds
along it, two spacings from the free end and the free end (the last two give the end's tangent,
along which the docking happens).
Perception must tell the ropes apart by colour: the default overrides set ``perception.mask=hsv``
(the default hue range 0-40 degrees keeps the red rope and drops the green one).
Success: mean vertex distance to the goal below ``success.tolerance`` (5 mm: 001's steady-state
total keypoint error of 0.02 m over four keypoints) for ``success.hold_s`` (2 s), on ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from shapeservo.robots.safety import Safety
from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.objects import RodConfig, rod_xml
from shapeservo.tasks import Goal
from shapeservo.tasks.arm_task import DEFAULT_001_OVERRIDES, ArmTask, ArmTaskConfig
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number

DOCK = "dock"  # the green rope's body and geom


def _red_rope() -> RodConfig:
    return RodConfig(length=0.36, vertices=25, radius=0.006, mass=0.03, young=1e7, drag=0.005,
                     rgba=(0.85, 0.1, 0.1, 1.0))


@dataclass(frozen=True)
class RopeDockingConfig(ArmTaskConfig):
    """center: the red rope's centre as built (m); held: how many vertices from its end the pad
    holds; dock_length (m): the green rope's; dock_gap (m): between the two ropes' end surfaces in
    the goal; floor_clearance (m): the goal's tool stays this far above the rope's length over the
    floor."""

    object: RodConfig = field(default_factory=_red_rope)
    center: tuple[float, float, float] = (0.0, 0.0, 0.6)
    held: int = 3
    dock_length: float = 0.2
    dock_gap: float = 0.002
    floor_clearance: float = 0.05
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.1, -0.75, 0.7),
                                                                      lookat=(0.1, 0.0, 0.5), rgb=True))

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("held", self.held, integer=True, at_least=2, at_most=self.object.vertices - 2)
        check_number("dock_length", self.dock_length, above=0)
        check_number("dock_gap", self.dock_gap, at_least=0)
        check_number("floor_clearance", self.floor_clearance, at_least=0)


class RopeDockingTask(ArmTask):
    config_class = RopeDockingConfig
    default_overrides = (*DEFAULT_001_OVERRIDES, "perception.mask=hsv")
    stage_overrides = {"ppc": ("controller.rho_inf=[0.012, 0.015, 0.012]",  # 001 V-D task 2's funnels
                               "controller.tau=[0.03, 0.03, 0.03]")}
    name = "rope-docking-v0"
    flex = "rope"

    def make_object_info(self) -> ObjectInfo:
        rope = self.config.object
        n = rope.vertices
        keypoints = (n // 3, 2 * n // 3, n - 3, n - 1)
        c, reach = np.asarray(self.config.center), rope.length + 0.05  # the box the rope sweeps below the pad
        lower, upper = c + [-rope.length / 2 - 0.05, -reach, -reach], c + [rope.length / 2 + 0.05, reach, 0.1]
        return ObjectInfo(kind="rope", label=OBJECT_LABEL, radius=rope.radius, keypoints=keypoints,
                          roi=(tuple(lower), tuple(upper)))

    def object_xml(self) -> str:
        return rod_xml(self.flex, self.config.object, self.config.center)

    def rest_points(self) -> np.ndarray:
        return self.config.object.rest_positions() + np.asarray(self.config.center)

    def tool_vertices(self, points: np.ndarray) -> list[int]:
        return list(range(self.config.held))

    def props(self) -> str:
        """The green rope: a static capsule from its body's origin along its x axis (placed by
        ``place_dock``); it collides with nothing."""
        c = self.config
        return (f'\n    <body name="{DOCK}"><geom name="{DOCK}" type="capsule" size="{c.object.radius:g}"'
                f' fromto="0 0 0 {c.dock_length:g} 0 0" rgba="0.1 0.7 0.2 1" contype="0" conaffinity="0"/></body>')

    def object_twist_damping(self) -> float:
        """The rope's twist hinges are damped (they otherwise spin up)."""
        return self.config.object.twist_damping

    def free_end(self) -> tuple[np.ndarray, np.ndarray]:
        """The red rope's free end now (3,) and its unit tangent there (3,), pointing off the rope."""
        v = self.ground_truth()
        tangent = v[-1] - v[-3]
        return v[-1], tangent / np.linalg.norm(tangent)

    def dock_end(self) -> np.ndarray:
        """(3,) the green rope's end point on its axis (its capsule's end cap centre), world frame."""
        return self.world.data.xpos[self.world.model.body(DOCK).id].copy()

    def place_dock(self) -> None:
        """Put the green rope on the red one's end tangent, its end ``dock_gap`` beyond the free end."""
        tip, t = self.free_end()
        r = self.config.object.radius
        up = np.array([0.0, 0.0, 1.0]) - t[2] * t
        z = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 else np.cross(t, [0.0, 1.0, 0.0])
        self.world.place_static_body(DOCK, tip + (2 * r + self.config.dock_gap) * t,
                                     np.stack([t, np.cross(z, t), z], axis=1))

    def record_goal(self, robot: Safety, rng: np.random.Generator) -> Goal:
        """ArmTask's seeded goal; the green rope is placed at its free end before the frame is taken."""
        goal = super().record_goal(robot, rng)
        self.place_dock()
        return replace(goal, frame=self.goal_frame())

    def feasible(self, target: np.ndarray) -> bool:
        """Held at one end, the rope cannot be stretched; the goal only keeps its free end off the
        floor however it hangs (the tool ``floor_clearance`` m above the rope's length)."""
        return bool(self.tool_point(target)[2] >= self.config.object.length + self.config.floor_clearance)
