"""cloth-occluded-v0 (issue 9, 000 VI): a cloth hangs from two grippers that hold its top corners
and is bent to a recorded, reachable shape while a box sweeps between the camera and the cloth,
hiding about 30 % of it at every instant.

sheet-bend-v0's scene with a cloth in place of the plastic sheet (28 x 21 cm, 9 x 7 vertices,
Young 5e5 Pa: a hundred times softer) and ``occluder.kind=body`` by default (``sim/occluder.py``:
a band of 30 % of the cloth's width, one sweep there and back in 10 s). The goal's frame is a
clean recording (``occluder.goal``); every frame of the episode is occluded. The method: broyden +
fpfh-pca + gain-servo, with or without a tracker (``--tracker``). Success: mean vertex distance to
the goal below ``success.tolerance`` (1 cm) for ``success.hold_s`` (2 s), on ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shapeservo.sim.objects import SheetConfig
from shapeservo.sim.occluder import OccluderConfig
from shapeservo.tasks.dual_gripper import DEFAULT_000_OVERRIDES
from shapeservo.tasks.sheet_bend import SheetBendConfig, SheetBendTask
from shapeservo.types import OBJECT_LABEL, ObjectInfo


def _cloth() -> SheetConfig:
    return SheetConfig(count=(9, 7), spacing=0.035, mass=0.04, young=5e5, thickness=1e-3, damping=0.01,
                       drag=0.02, bow=0.01, rgba=(0.35, 0.6, 0.45, 1.0))


@dataclass(frozen=True)
class ClothOccludedConfig(SheetBendConfig):
    object: SheetConfig = field(default_factory=_cloth)
    occluder: OccluderConfig = field(default_factory=lambda: OccluderConfig(kind="body", coverage=0.3))


class ClothOccludedTask(SheetBendTask):
    config_class = ClothOccludedConfig
    default_method = {"model": "broyden", "feature": "fpfh-pca", "controller": "gain-servo"}
    default_overrides = DEFAULT_000_OVERRIDES
    name = "cloth-occluded-v0"

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="cloth", label=OBJECT_LABEL)
