"""scarf-dressing-v0 (001 V-D task 3): the arm's pad holds a scarf (a cloth strip) by one short
edge; the servo shapes the hanging strip to a recorded, reachable shape, then the arm descends a
fixed height to lay it on a mannequin's shoulder.

The strip: 7.5 x 30 cm, 3 x 9 vertices (a soft shell), hanging in the xz plane; the pad holds the
3 vertices of its top edge. The mannequin: a static horizontal cylinder along x (the shoulder),
``shoulder_gap`` m below the strip's free edge, its axis ``shoulder_offset`` m off the strip's
plane along +y (0: right below it).
The goal: seeded joint offsets (``ArmTask``) that move the tool 2-6 cm, keeping the held edge
over the shoulder, the hanging strip clear of it (a goal resting on it would be path-dependent)
and, after the descent, the held edge above it (``feasible``).
Keypoints: the bottom edge's two corners and the long edges' vertices at two and five spacings
from the top (001 IV-A: four in the region of interest).
Success (the servo): mean vertex distance to the goal below ``success.tolerance`` for
``success.hold_s`` (12 s, 001's), on ground truth. 001 asks its four keypoints' total error
(their summed distances) to stay below 0.03 m, 7.5 mm per keypoint; spread evenly over the strip
that is a mean vertex distance of 7.5 mm, the tolerance here.
Then ``after_success`` descends ``descent`` m and reports whether the strip lies on the shoulder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots.motion import hold, move_to
from shapeservo.sim.arm import dh_forward
from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.objects import SheetConfig, sheet_xml
from shapeservo.tasks import SuccessConfig
from shapeservo.tasks.arm_task import ArmTask, ArmTaskConfig
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number

SHOULDER = "mannequin"  # the cylinder's geom
IK_ITERATIONS = 20  # Newton steps of the descent's joint target (it converges in 3-4)
IK_TOLERANCE = 1e-9  # m and rad: the pose error at which they stop
IK_STEP = 1e-7  # rad: the finite differences of their Jacobian


def _strip() -> SheetConfig:
    return SheetConfig(count=(3, 9), spacing=0.0375, mass=0.02, young=5e5, thickness=1e-3, damping=0.01,
                       drag=0.02, vertical=True, rgba=(0.8, 0.15, 0.3, 1.0))


@dataclass(frozen=True)
class ScarfDressingConfig(ArmTaskConfig):
    """center: the strip's centre as built (m). shoulder_radius / shoulder_length (m): the
    cylinder's; shoulder_gap (m): from the strip's free edge as built down to the cylinder's top;
    shoulder_offset (m): the cylinder's axis behind the strip's plane (+y). hang_clearance (m): a
    goal's strip, however it hangs, stays this far above the cylinder's top. descent (m): how far
    ``after_success`` lowers the tool; settle_s: how long it then holds; contact_margin (m): a
    vertex this close to the cylinder's surface rests on it; drape_vertices: how many must."""

    object: SheetConfig = field(default_factory=_strip)
    center: tuple[float, float, float] = (0.0, 0.0, 0.75)
    shoulder_radius: float = 0.06
    shoulder_length: float = 0.3
    shoulder_gap: float = 0.06
    shoulder_offset: float = 0.0
    hang_clearance: float = 0.015
    descent: float = 0.14
    settle_s: float = 3.0
    contact_margin: float = 0.006
    drape_vertices: int = 3
    success: SuccessConfig = field(default_factory=lambda: SuccessConfig(tolerance=0.0075, hold_s=12.0,
                                                                         max_time_s=120.0))
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.05, -0.75, 0.7),
                                                                      lookat=(0.0, 0.0, 0.57)))

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("shoulder_radius", "shoulder_length", "shoulder_gap", "hang_clearance", "descent",
                     "contact_margin"):
            check_number(name, getattr(self, name), above=0)
        check_number("shoulder_offset", self.shoulder_offset, at_least=-self.shoulder_radius,
                     at_most=self.shoulder_radius)
        check_number("settle_s", self.settle_s, at_least=0)
        check_number("drape_vertices", self.drape_vertices, integer=True, at_least=1,
                     at_most=self.object.count[0] * self.object.count[1])  # more than the strip has: never draped


class ScarfDressingTask(ArmTask):
    config_class = ScarfDressingConfig
    name = "scarf-dressing-v0"
    stage_overrides = {"ppc": ("controller.rho_inf=[0.02, 0.02, 0.02]",  # 001 V-D task 3's funnels
                               "controller.tau=[0.05, 0.05, 0.05]")}

    def _vertex(self, i: int, j: int) -> int:
        """The vertex index of column i (along x), row j (0 the bottom edge, up z); x fastest."""
        return j * self.config.object.count[0] + i

    def make_object_info(self) -> ObjectInfo:
        nx, ny = self.config.object.count
        keypoints = (self._vertex(0, 0), self._vertex(nx - 1, 0), self._vertex(0, ny - 3),
                     self._vertex(nx - 1, ny - 6))
        points = self.rest_points()
        lower, upper = points.min(axis=0) - 0.06, points.max(axis=0) + 0.06
        return ObjectInfo(kind="cloth", label=OBJECT_LABEL, keypoints=keypoints, roi=(tuple(lower), tuple(upper)))

    def object_xml(self) -> str:
        return sheet_xml(self.flex, self.config.object, self.config.center)

    def rest_points(self) -> np.ndarray:
        return self.config.object.mesh()[0] + np.asarray(self.config.center)

    def tool_vertices(self, points: np.ndarray) -> list[int]:
        nx, ny = self.config.object.count
        return [self._vertex(i, ny - 1) for i in range(nx)]

    def shoulder_axis(self) -> np.ndarray:
        """(3,) the cylinder's centre (its axis runs along x through it), world frame."""
        c = self.config
        bottom = float(self.rest_points()[:, 2].min())
        return np.array([c.center[0], c.center[1] + c.shoulder_offset, bottom - c.shoulder_gap - c.shoulder_radius])

    def props(self) -> str:
        """The mannequin's shoulder: a static cylinder along x that the cloth collides with."""
        c = self.config
        pos = " ".join(f"{v:g}" for v in self.shoulder_axis())
        return (f'\n    <geom name="{SHOULDER}" type="cylinder" size="{c.shoulder_radius:g} {c.shoulder_length / 2:g}"'
                f' pos="{pos}" zaxis="1 0 0" rgba="0.85 0.75 0.65 1"/>')

    def feasible(self, target: np.ndarray) -> bool:
        """The held edge over the shoulder: across, within half its radius of the crest (where the
        surface slopes at most 30 degrees, and friction 1 holds the cloth); along, within its
        length. The strip, hanging straight down from it, ``hang_clearance`` above the shoulder (a
        goal resting on it would depend on the path there); after the descent the held edge still
        above it."""
        c = self.config
        p, axis = self.tool_point(target), self.shoulder_axis()
        top = axis[2] + c.shoulder_radius
        width, length = (np.asarray(c.object.count) - 1) * c.object.spacing
        over = abs(p[1] - axis[1]) <= c.shoulder_radius / 2 and abs(p[0] - axis[0]) < (c.shoulder_length - width) / 2
        return bool(over and p[2] - length >= top + c.hang_clearance and p[2] - c.descent > top)

    def clearance(self) -> np.ndarray:
        """(V,) each vertex's distance (m) from the cylinder's surface, negative inside; vertices
        beyond its ends measure to the nearest end face's rim as outside."""
        c, axis = self.config, self.shoulder_axis()
        d = self.ground_truth() - axis
        radial = np.hypot(d[:, 1], d[:, 2]) - c.shoulder_radius
        beyond = np.abs(d[:, 0]) - c.shoulder_length / 2
        return np.where(beyond > 0, np.hypot(np.maximum(radial, 0.0), beyond), radial)

    def lowered(self, q: np.ndarray, drop: float, keep_orientation: bool = True) -> np.ndarray:
        """(6,) joint angles that put the flange ``drop`` m below where it is at ``q`` (6,), its
        orientation kept (or, without ``keep_orientation``, the least joint motion that lowers the
        position alone): Newton steps on the DH model with a finite-difference Jacobian."""
        base = self._arm.base_pose
        goal = dh_forward(q, base)
        goal[2, 3] -= drop
        rows = 6 if keep_orientation else 3
        x = np.array(q, dtype=float)
        for _ in range(IK_ITERATIONS):
            e = _pose_error(dh_forward(x, base), goal)[:rows]
            if np.linalg.norm(e) < IK_TOLERANCE:
                break
            J = np.stack([e - _pose_error(dh_forward(x + dx, base), goal)[:rows] for dx in IK_STEP * np.eye(6)],
                         axis=1) / IK_STEP
            x = x + np.linalg.lstsq(J, e, rcond=None)[0]
        return x

    def after_success(self, robot: Any) -> dict[str, Any]:
        """001's dressing: the tool descends ``descent`` m (orientation kept) at the joint speed
        limit, holds ``settle_s``, and the strip is measured on ground truth. ``robot``: the
        Safety-wrapped robot the loop uses. Returns draped (bool: at least ``drape_vertices``
        vertices rest on the shoulder, within ``contact_margin`` of its surface on its upper half,
        and none lies inside it), min_clearance_m, contact_vertices (those resting) and descent_m
        (the tool's measured drop), orientation_kept (False when the pose kept would leave the
        joint limits and the position alone was lowered: the servo may reach the shape with other
        joint angles than the goal's). Raises BadInput when both leave the joint limits."""
        c, space = self.config, robot.command_space
        q = robot.state().q

        def inside(x: np.ndarray) -> bool:
            return bool(np.all(x >= space.position_lower) and np.all(x <= space.position_upper))

        target, kept = self.lowered(q, c.descent), True
        if not inside(target):
            target, kept = self.lowered(q, c.descent, keep_orientation=False), False
        if not inside(target):
            raise BadInput(f"{self.name}: the descent's joint target {np.round(target, 4)} leaves the joint limits")
        tool0 = self.sim_robot.tool_position()
        move_to(robot, target, c.arm.max_joint_speed)
        hold(robot, c.settle_s)
        gap = self.clearance()
        contacts = int(np.sum((gap < c.contact_margin) & (self.ground_truth()[:, 2] > self.shoulder_axis()[2])))
        return {"draped": bool(contacts >= c.drape_vertices and gap.min() > 0), "min_clearance_m": float(gap.min()),
                "contact_vertices": contacts, "descent_m": float(tool0[2] - self.sim_robot.tool_position()[2]),
                "orientation_kept": kept}


def _pose_error(T: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(6,) from pose T (4, 4) to ``goal`` (4, 4): position difference (m) and rotation vector
    (rad, small-angle: half the sum of the axes' cross products)."""
    rot = 0.5 * sum(np.cross(T[:3, k], goal[:3, k]) for k in range(3))
    return np.concatenate([goal[:3, 3] - T[:3, 3], rot])
