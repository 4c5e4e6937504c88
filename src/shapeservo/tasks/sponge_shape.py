"""sponge-shape-v0 (001 V-D task 1): a sponge bar clamped at one end; the arm grasps the other end
and deforms the bar to a recorded, reachable shape.

The bar: 14 x 4 x 4 cm, 8 x 3 x 3 vertices (tetrahedral flex, Young 2e4 Pa). The 9 vertices of its
-x end face are pinned to the world (the clamp); the arm's pad holds the 9 of its +x end face.
Keypoints (001 IV-A: a = 4 in the region of interest, deformed and nearly static ones): the top
centre line's vertices at 1, 3, 5 and 7 spacings from the clamp. The goal: seeded joint offsets
that move the tool 2-6 cm while the held face stays 0.8-1.15 bar lengths from the clamp.
Success: mean vertex distance to the goal below ``success.tolerance`` (5 mm) for ``success.hold_s``
(2 s), on ground truth.

The camera looks at the bar's front from 0.45 m, 8 cm above its centre line: below the forearm, which
passes over the bar at about 0.74 m, so only the tool hides the held end (001 Remark 2: camera and
arm are arranged so the arm does not occlude the object). The first camera looked down from
0.85 m across the forearm, which hid up to 26 % of the clamped half's camera-facing surface in some
poses (3 % on average over seeds 0-5's starts and goals; now at most 2 %, and none of its front and
top vertices on seeds 0-19's goals); a learned keypoint at the clamped end then moved 3 cm between
two clouds of the same shape (2.5 mm apart on ground truth).

The loop's perception resamples by stride (``perception.sampling=stride``: the same cloud gives the
same points), for every feature that reads the cloud: random resampling of the bar's few hundred
visible points moved a still bar's learned keypoints 0.75 mm per tick (median), more than the servo
moves the bar in a tick near the goal (0.1-0.3 mm), and the fuzzy Jacobian adapted to that noise.
Keypoint datasets keep 001 V-C's random resampling (``offline.keypoint_dataset.TRAINING_SAMPLING``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.objects import BlockConfig, block_xml
from shapeservo.tasks.arm_task import DEFAULT_001_OVERRIDES, ArmTask, ArmTaskConfig
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number


def _bar() -> BlockConfig:
    return BlockConfig(count=(8, 3, 3), spacing=0.02, mass=0.05, young=2e4)


@dataclass(frozen=True)
class SpongeShapeConfig(ArmTaskConfig):
    """center: the bar's centre as built (m); stretch_min / stretch_max: the goal's bounds on the
    held face's distance from the clamped one, in rest lengths."""

    object: BlockConfig = field(default_factory=_bar)
    center: tuple[float, float, float] = (0.0, 0.0, 0.6)
    stretch_min: float = 0.8
    stretch_max: float = 1.15
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.0, -0.45, 0.68),
                                                                      lookat=(0.0, 0.0, 0.6)))

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number("stretch_min", self.stretch_min, above=0)
        check_number("stretch_max", self.stretch_max, above=self.stretch_min)


class SpongeShapeTask(ArmTask):
    config_class = SpongeShapeConfig
    default_overrides = (*DEFAULT_001_OVERRIDES, "perception.sampling=stride")
    name = "sponge-shape-v0"  # ppc's defaults are 001 V-D task 1's funnels

    def _grid(self, ix: int, iy: int, iz: int) -> int:
        """The vertex index of grid cell (ix, iy, iz) (MuJoCo's order, z fastest)."""
        _, ny, nz = self.config.object.count
        return (ix * ny + iy) * nz + iz

    def _face(self, ix: int) -> list[int]:
        _, ny, nz = self.config.object.count
        return [self._grid(ix, iy, iz) for iy in range(ny) for iz in range(nz)]

    def make_object_info(self) -> ObjectInfo:
        nx, ny, nz = self.config.object.count
        keypoints = tuple(self._grid(ix, ny // 2, nz - 1) for ix in (1, 3, 5, nx - 1))
        half = self.config.object.size / 2 + 0.03
        c = np.asarray(self.config.center)
        return ObjectInfo(kind="sponge", label=OBJECT_LABEL, keypoints=keypoints,
                          roi=(tuple(c - half), tuple(c + half)))

    def object_xml(self) -> str:
        return block_xml(self.flex, self.config.object, self.config.center, pins=tuple(self._face(0)))

    def rest_points(self) -> np.ndarray:
        return self.config.object.rest_positions() + np.asarray(self.config.center)

    def tool_vertices(self, points: np.ndarray) -> list[int]:
        return self._face(self.config.object.count[0] - 1)

    def props(self) -> str:
        """The clamp: a grey box around the pinned end (no collisions)."""
        points = self.rest_points()[self._face(0)]
        lo, hi = points.min(axis=0) - 0.01, points.max(axis=0) + 0.01
        lo[0] -= 0.02
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        return (f'<geom name="clamp" type="box" pos="{" ".join(f"{v:g}" for v in centre)}" '
                f'size="{" ".join(f"{v:g}" for v in half)}" rgba="0.35 0.35 0.4 1" contype="0" conaffinity="0"/>')

    def feasible(self, target: np.ndarray) -> bool:
        clamp = self.rest_points()[self._face(0)].mean(axis=0)
        rest = float(self.config.object.size[0])
        reach = float(np.linalg.norm(self.tool_point(target) - clamp))
        return self.config.stretch_min * rest <= reach <= self.config.stretch_max * rest
