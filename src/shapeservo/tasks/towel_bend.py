"""towel-bend-v0 (000 VII-B task 1): a rolled towel, a thick soft rod held at both ends, bent to a
recorded, reachable shape by the two grippers.

The rod world of rope-reshape-v0 with a towel's parameters: 0.5 m, 3 cm thick, 150 g, soft.
Success: the mean distance of the towel's vertices to the goal's below ``success.tolerance``
(1 cm) for ``success.hold_s`` (2 s), on ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shapeservo.sim.camera import CameraConfig
from shapeservo.sim.grippers import GrippersConfig
from shapeservo.sim.objects import RodConfig
from shapeservo.tasks.dual_gripper import DEFAULT_000_METHOD, DEFAULT_000_OVERRIDES
from shapeservo.tasks.rope_reshape import RopeGoalConfig, RopeReshapeConfig, RopeReshapeTask
from shapeservo.types import OBJECT_LABEL, ObjectInfo


def _towel() -> RodConfig:
    return RodConfig(length=0.5, vertices=15, radius=0.015, mass=0.15, young=3e5, damping=0.02, drag=0.02,
                     rgba=(0.92, 0.9, 0.85, 1.0))


@dataclass(frozen=True)
class TowelBendConfig(RopeReshapeConfig):
    object: RodConfig = field(default_factory=_towel)
    grippers: GrippersConfig = field(default_factory=lambda: GrippersConfig(grasp_inset=0.0, start_separation=0.36))
    goal: RopeGoalConfig = field(default_factory=lambda: RopeGoalConfig(displacement_min=0.03,
                                                                        displacement_max=0.06))
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(position=(0.0, -0.9, 0.75),
                                                                      lookat=(0.0, 0.0, 0.7)))


class TowelBendTask(RopeReshapeTask):
    config_class = TowelBendConfig
    default_method = DEFAULT_000_METHOD
    default_overrides = DEFAULT_000_OVERRIDES
    name = "towel-bend-v0"

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="towel", label=OBJECT_LABEL, radius=self.config.object.radius)
