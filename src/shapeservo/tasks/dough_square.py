"""dough-square-v0 (002 IV-B): the dough disc inside a flexible mould (``sim/mould.py``: four
plates, one per side of a square), pressed through the mould's plates, four presses along each
side, into a square-like shape with flat sides.

Teaching (002 III): each taught sequence presses every side in ``teach.azimuths_deg`` (multiples
of 90 degrees: the mould's sides) at every offset of ``offsets`` along it, at ``teach.heights``,
all with one magnitude of ``teach.magnitudes``; one sequence per magnitude. The goal: the same
presses with a seeded magnitude per side (``goal``: uniform in its range, apart from every taught
magnitude), so each side is flattened by its own amount; the planned sequence must find each
side's magnitude from the desired shape (``teach-library``'s per-press transfer). The plates
hide the dough's side from the cameras: what they see is its top face, whose outline is the
shape. Metrics and success as dough-indent-v0 (``tasks/dough.py``), the force error averaged
over the sequence's presses; no supporting fingers' imprint (they hold the far plate).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots.press import PressConfig
from shapeservo.sim.dough import DoughConfig
from shapeservo.sim.hand import HandConfig
from shapeservo.sim.mould import MouldConfig, mould_xml
from shapeservo.tasks import SuccessConfig
from shapeservo.tasks.dough import DEFAULT_002_OVERRIDES, DoughPose, DoughTask, DoughTaskConfig, TeachConfig
from shapeservo.types import Force, check_number

# sixteen presses: finger 3 ramps at the hand's own rate (5 N/s) and settles sooner than on
# dough-indent-v0 (the task's presses and the controller's run alike)
SQUARE_PRESS = PressConfig(force_rate=5.0, settle_s=0.5, open_s=0.6)
# teach-library and teach-transfer on this task (``stage_overrides``): the plates hide the side,
# so a dent is read from the top face beside the force's line, on the desired cloud too (a
# flattened side is too broad for the non-rigid field to carry); the mould holds the dough, so
# no registration moves it (``fixture``); the taught heights are kept (the cloud shows only the
# top face, so clipping a press into its height range would put it on the plates' edge)
SQUARE_MODEL = ("model.probe_band=[0.0,1.0]", "model.fixture=true", "model.depth_from=desired")
SQUARE_CONTROLLER = ("controller.clip_height=false",
                     *(f"controller.press.{k}={getattr(SQUARE_PRESS, k)!r}"
                       for k in ("force_rate", "settle_s", "open_s")))
SECONDS_PER_PRESS = 10.0  # simulated time a press of the sequence takes at most (about 9 s)


@dataclass(frozen=True)
class SquareGoalConfig:
    """The goal's magnitude per side, uniform in ``magnitude`` (N), redrawn until it is
    ``min_magnitude_gap`` N from every taught magnitude."""

    magnitude: tuple[float, float] = (4.5, 7.5)
    min_magnitude_gap: float = 0.5

    def __post_init__(self) -> None:
        check_number("goal.magnitude[0]", self.magnitude[0], above=0)
        check_number("goal.magnitude[1]", self.magnitude[1], at_least=self.magnitude[0])
        check_number("goal.min_magnitude_gap", self.min_magnitude_gap, at_least=0)


@dataclass(frozen=True)
class DoughSquareConfig(DoughTaskConfig):
    """dough-indent-v0's world with the ``mould`` around the dough, ``offsets`` (m, along each
    side from its centre) where the presses meet each plate, a hand whose fingertips fit around
    the mould, and the per-side goal (``SquareGoalConfig``). The dough's grid is coarser than
    dough-indent-v0's (8 x 8 x 4 cells: sixteen presses at 1.2x real time, against 0.42x with
    12 x 12 x 5); the mould's sides face the grid's axes, where a coarse grid is not stiffer.
    A sequence of sixteen presses takes about 145 s of simulated time."""

    dough: DoughConfig = field(default_factory=lambda: DoughConfig(cells=(8, 8, 4)))
    mould: MouldConfig = field(default_factory=MouldConfig)
    offsets: tuple[float, ...] = (-0.015, -0.005, 0.005, 0.015)
    hand: HandConfig = field(default_factory=lambda: HandConfig(open_reach=0.085, finger_spread=0.012))
    press: PressConfig = SQUARE_PRESS
    teach: TeachConfig = field(default_factory=lambda: TeachConfig(
        azimuths_deg=(0.0, 90.0, 180.0, 270.0), heights=(0.5,), magnitudes=(4.0, 6.0, 8.0)))
    goal: SquareGoalConfig = field(default_factory=SquareGoalConfig)  # type: ignore[assignment]
    success: SuccessConfig = field(default_factory=lambda: SuccessConfig(hold_s=1.0, max_time_s=200.0))

    def __post_init__(self) -> None:
        super().__post_init__()
        m = self.mould
        if not self.offsets:
            raise BadInput("offsets: at least one press per side")
        if self.pose != self.teach.pose or self.pose.scale != 1.0:
            raise BadInput("pose: the mould holds the dough where it was taught (pose = teach.pose, scale 1); "
                           "dough-indent-v0 takes a moved, turned or larger dough")
        if len(self.teach.heights) != 1:
            raise BadInput(f"teach.heights {self.teach.heights}: every press meets the plates at one height")
        z = self.teach.heights[0] * self.dough.height
        if not m.bottom < z < m.bottom + m.height:  # a fingertip meets a vertical face at its centre's height
            raise BadInput(f"teach.heights {self.teach.heights}: a press at {z:.3f} m misses the plates "
                           f"({m.bottom:.3f} to {m.bottom + m.height:.3f} m)")
        sides = np.round(np.asarray(self.teach.azimuths_deg, float) % 360.0, 6)
        if np.any(~np.isclose(sides % 90.0, 0.0) & ~np.isclose(sides % 90.0, 90.0)) or len(set(sides)) < len(sides):
            raise BadInput(f"teach.azimuths_deg {self.teach.azimuths_deg}: distinct sides of the mould, at "
                           "multiples of 90 degrees")
        for o in self.offsets:
            check_number("offsets[]", o)
            if abs(o) + max(self.hand.tip_radius / 2, self.hand.finger_spread) > m.half_length:
                raise BadInput(f"offsets[] {o} m: the fingers (spread {self.hand.finger_spread} m) must meet the "
                               f"plates (half length {m.half_length} m)")
        if m.half_length >= self.dough.radius + m.gap - m.travel:
            raise BadInput(f"mould.half_length {m.half_length} m: plates gone in by mould.travel would meet at "
                           f"the corners (at most {self.dough.radius + m.gap - m.travel:.3f} m)")
        presses = len(sides) * len(self.offsets)
        if self.success.max_time_s < SECONDS_PER_PRESS * presses:
            raise BadInput(f"success.max_time_s {self.success.max_time_s} s: {presses} presses need about "
                           f"{SECONDS_PER_PRESS * presses:g} s")

    def pressed_radius(self) -> float:
        """The fingers meet the plates' outer faces."""
        return self.mould.outer(self.dough.radius)

    def fixtures_xml(self, pose: DoughPose) -> str:
        """The mould around the dough at ``pose`` (placed and turned with it; scale 1, refused otherwise)."""
        return mould_xml(self.mould, pose.position, self.dough.radius, np.deg2rad(pose.yaw_deg))


def side_presses(cfg: DoughSquareConfig, magnitudes: list[float]) -> list[Force]:
    """Every side's presses, side by side (``teach.azimuths_deg``, each side at every offset),
    the k-th side's all of ``magnitudes[k]``, on the plates' outer faces around the dough at
    ``pose`` (which is the teach pose)."""
    pose = cfg.pose
    base = np.array([*pose.position, cfg.teach.heights[0] * cfg.dough.height])
    forces = []
    for azimuth, magnitude in zip(cfg.teach.azimuths_deg, magnitudes, strict=True):
        a = np.deg2rad(azimuth + pose.yaw_deg)
        normal, along = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
        forces += [Force(base + cfg.pressed_radius() * normal + o * along, -normal, magnitude) for o in cfg.offsets]
    return forces


def goal_magnitudes(cfg: DoughSquareConfig, rng: np.random.Generator) -> list[float]:
    """One seeded magnitude per side (``SquareGoalConfig``), each apart from every taught one."""
    g, taught = cfg.goal, cfg.teach.magnitudes
    magnitudes = []
    for _ in cfg.teach.azimuths_deg:
        for _ in range(1000):
            m = float(rng.uniform(*g.magnitude))
            if min(abs(m - t) for t in taught) >= g.min_magnitude_gap:
                magnitudes.append(m)
                break
        else:
            raise BadInput("dough-square-v0: no goal magnitude keeps the gap from the taught ones; "
                           "widen goal.magnitude")
    return magnitudes


class DoughSquareTask(DoughTask):
    """dough-square-v0: see the module docstring."""

    config_class = DoughSquareConfig
    default_overrides = DEFAULT_002_OVERRIDES
    stage_overrides = {"teach-library": SQUARE_MODEL, "teach-transfer": SQUARE_CONTROLLER}
    name = "dough-square-v0"
    config: DoughSquareConfig
    # fingers 1 and 2 hold the far plate: the vertex nearest their contact is that side's, which
    # its own presses flatten (7.6-8.5 mm on seeds 0-9), not an imprint
    supports_on_dough = False

    def taught_sequences(self) -> list[list[Force]]:
        """One sequence per taught magnitude, every side pressed with it."""
        c = self.config
        return [side_presses(c, [m] * len(c.teach.azimuths_deg)) for m in c.teach.magnitudes]

    def seeded_goal(self, rng: np.random.Generator) -> list[Force]:
        """Every side pressed with its own seeded magnitude (``goal_magnitudes``)."""
        return side_presses(self.config, goal_magnitudes(self.config, rng))
