"""cloth-occluded-v0 (issue 9, 000 VI): a cloth hangs from two grippers that hold its top corners
and is carried to a recorded pose, tilted in its plane so that it shears, while a box sweeps between
the camera and the cloth, hiding about 30 % of it at every instant.

sheet-bend-v0's scene with a cloth in place of the plastic sheet (28 x 21 cm, 9 x 7 vertices,
Young 5e5 Pa: a hundred times softer) and ``occluder.kind=body`` by default (``sim/occluder.py``:
a band of 30 % of the cloth's width, one sweep there and back in 10 s). The goal's frame is a
clean recording (``occluder.goal``); every frame of the episode is occluded. A tracker answers the
goal's frame alone, not its path (``goal.keep_path=false`` by default here): there is nothing hidden
in it to complete (with ``occluder.goal=true``, an occluded goal, set ``goal.keep_path=true`` too).

The goal (:class:`CarryGoalConfig`) moves the two grippers as one rigid pair, 2-5 cm per axis and
turned 0.1-0.3 rad in yaw and in roll about its midpoint, with the top edge held nearly taut
(each gripper 2 mm in from its corner). Bending goals as sheet-bend's (each gripper displaced on
its own, the top edge slack by 2 cm or more) are not a function of the grippers' positions for a
cloth this soft: it bulges to either side, and straight to the goal's grippers from where a
servo stopped it settled 14 mm from the goal shape; even the simulator's vertices as the feature
reached no such goal (broyden, 0/4). Hanging from a taut edge, the cloth has one shape per pose.

The method: broyden + fpfh-pca + gain-servo, with or without a tracker (``--tracker``), fpfh-pca
with 10 principal components on this task (``stage_overrides``; 30 elsewhere). Success:
mean vertex distance to the goal below ``success.tolerance`` (1 cm) for ``success.hold_s`` (2 s),
on ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput
from shapeservo.sim.objects import SheetConfig
from shapeservo.sim.occluder import OccluderConfig
from shapeservo.tasks.dual_gripper import DEFAULT_000_OVERRIDES, GoalConfig
from shapeservo.tasks.sheet_bend import SheetBendConfig, SheetBendTask
from shapeservo.types import OBJECT_LABEL, ObjectInfo, check_number


def _cloth() -> SheetConfig:
    return SheetConfig(count=(9, 7), spacing=0.035, mass=0.04, young=5e5, thickness=1e-3, damping=0.01,
                       drag=0.02, bow=0.01, rgba=(0.35, 0.6, 0.45, 1.0))


@dataclass(frozen=True)
class CarryGoalConfig(GoalConfig):
    """The goal carries the held edge rigidly: the pair of grippers turned about its midpoint by a
    roll (about y, in the cloth's plane) and a yaw (about z) of turn_min to turn_max rad each, and
    its midpoint shifted by displacement_min to displacement_max m per axis (random signs), so the
    grippers stay as far apart as at the start. A yaw turns the hanging cloth about the vertical
    almost rigidly; a roll tilts its top edge, and the cloth, hanging from it, shears. No
    ``axis_scale``: the pair moves as one."""

    displacement_min: float = 0.02
    displacement_max: float = 0.05
    turn_min: float = 0.1
    turn_max: float = 0.3

    def __post_init__(self) -> None:
        super().__post_init__()
        if tuple(self.axis_scale) != (1.0,) * 6:
            raise BadInput(f"goal.axis_scale: a carried goal moves the grippers as one pair, got {self.axis_scale!r}")
        check_number("goal.turn_min", self.turn_min, at_least=0)
        # beyond a quarter turn the roll would hang the cloth from one gripper above the other
        check_number("goal.turn_max", self.turn_max, at_least=self.turn_min, at_most=np.pi / 2)


@dataclass(frozen=True)
class ClothOccludedConfig(SheetBendConfig):
    object: SheetConfig = field(default_factory=_cloth)
    start_inward: float = 0.002
    goal: CarryGoalConfig = field(default_factory=CarryGoalConfig)
    occluder: OccluderConfig = field(default_factory=lambda: OccluderConfig(kind="body", coverage=0.3))


class ClothOccludedTask(SheetBendTask):
    config_class = ClothOccludedConfig
    default_method = {"model": "broyden", "feature": "fpfh-pca", "controller": "gain-servo"}
    # the goal is recorded with the box away (occluder.goal false), so its cloud has nothing hidden for
    # a tracker to complete; tracked along its path it lay farther from the goal's surface on every
    # development seed 0-9 (0.98-2.11 mm against 0.86-1.10 alone, up to 4 % of its points beyond 1 cm;
    # benchmarks/goal_fidelity.py). With --set occluder.goal=true, add goal.keep_path=true
    default_overrides = (*DEFAULT_000_OVERRIDES, "goal.keep_path=false")
    # fpfh-pca with 10 principal components instead of 30, chosen unoccluded on development seeds
    # 0-9 (broyden: 8/10 against 6/10); on seeds 100-109, 5/10 against 2/10 (docs/benchmarks.md)
    stage_overrides = {"fpfh-pca": ("feature.components=10",)}
    name = "cloth-occluded-v0"

    def make_object_info(self) -> ObjectInfo:
        return ObjectInfo(kind="cloth", label=OBJECT_LABEL)

    def goal_target(self, rng: np.random.Generator) -> np.ndarray:
        """(6,) the start's grippers carried as one rigid pair (CarryGoalConfig): turned by the roll
        about the world's y axis, then the yaw about its z axis, about their midpoint, which moves by
        the shift."""
        g = self.config.goal
        left, right = self.start_q[:3], self.start_q[3:]
        middle, half = (left + right) / 2, (right - left) / 2

        def draw() -> np.ndarray:
            shift = rng.uniform(g.displacement_min, g.displacement_max, size=3) * rng.choice([-1.0, 1.0], size=3)
            yaw, roll = rng.uniform(g.turn_min, g.turn_max, size=2) * rng.choice([-1.0, 1.0], size=2)
            turned = Rotation.from_euler("yz", [roll, yaw]).apply(half)
            return np.concatenate([middle + shift - turned, middle + shift + turned])

        return self.first_fitting(draw)
