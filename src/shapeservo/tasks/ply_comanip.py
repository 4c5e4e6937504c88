"""ply-comanip-v0 (003): a human and the robot carry a carbon-fibre ply; the robot keeps the ply at
its rest deformation, the human-robot displacement d_ref = (0, 0.6, 0) m, from a depth camera on
its tool.

The world is ``sim/ply.py``'s: the ply (0.675 x 0.9 m) held along one edge by two kinematic hands
and along the other by the tool, commanded as a tool-frame twist. The hands take one of 003 IV-A's
nine placements (``PLACEMENTS``: three hand separations x three inclinations of the line between
the hands), set by ``placement``. The start is a step (003 IV-B 1): the hands stand at the
displacement ``start`` from the tool; or, with ``guidance``, the ply starts at rest and the hands
then move along the axes by the given lengths, one after another (003 IV-B 2, manual guidance).

The displacement d is the hands' midpoint minus the tool's position, in the tool frame's axes
(003 Fig. 2). ``ground_truth()`` is d itself (1, 3) and the goal's "vertices" d_ref (1, 3), so the
loop's ground-truth error is |d - d_ref| (m). Success: within ``success.tolerance`` (1 cm) for
``success.hold_s`` s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.camera import SimCamera, StreamCamera
from shapeservo.sim.occluder import refuse_occluder
from shapeservo.sim.ply import PlySceneConfig, SimHands, SimTool, build
from shapeservo.tasks import Goal, SuccessConfig
from shapeservo.types import ObjectInfo, check_number

AXES = {"x": 0, "y": 1, "z": 2}
# 003 IV-A: "nine possible human hand positions combinations ... different distances between hands
# and different inclinations": the hands hold the edge vertices nearest +-separation/2 (m; the
# ply's vertices lie 7.5 cm apart), the line between them turned by the inclination (rad) about y
PLACEMENTS: tuple[tuple[float, float], ...] = tuple(
    (separation, math.radians(incline)) for separation in (0.375, 0.525, 0.675) for incline in (-15.0, 0.0, 15.0))
REST = (0.0, 0.6, 0.0)  # 003 IV-B: the ply's rest configuration d_ref


def hand_targets(midpoint: np.ndarray, placement: int) -> np.ndarray:
    """(2, 3) the hands (left, right) of ``placement`` around ``midpoint`` (3,), tool-frame axes."""
    if not 0 <= placement < len(PLACEMENTS):
        raise BadInput(f"placement must be one of 0..{len(PLACEMENTS) - 1}, got {placement}")
    separation, incline = PLACEMENTS[placement]
    half = separation / 2 * np.array([math.cos(incline), 0.0, math.sin(incline)])
    midpoint = np.asarray(midpoint, float)
    return np.stack([midpoint - half, midpoint + half])


@dataclass(frozen=True)
class PlyComanipConfig(PlySceneConfig):
    """placement: the hands' placement (0..8, PLACEMENTS). reference: d_ref (m). start: the step's
    initial displacement d (m). guidance: manual guidance, ((axis, length m), ...) hand moves done
    one after another at ``guidance_speed`` m/s with ``guidance_pause_s`` s before each (empty: the
    hands stand still). hand_speed: how fast the hands reach their placement (m/s) before the ply
    settles ``start_settle_s`` s. stream_hz / stream_keep: the camera's rate and the frames each
    capture carries (003: 30 Hz, the last three averaged)."""

    placement: int = 4
    reference: tuple[float, float, float] = REST
    start: tuple[float, float, float] = (0.1, 0.7, -0.1)
    guidance: tuple[tuple[str, float], ...] = ()
    guidance_speed: float = 0.03
    guidance_pause_s: float = 3.0
    hand_speed: float = 0.15
    start_settle_s: float = 3.0
    stream_hz: float = 30.0
    stream_keep: int = 3
    timestep: float = 1 / 490  # 1/7 s (003's control rate) and 0.1 s (motion helpers) both whole steps
    success: SuccessConfig = field(default_factory=lambda: SuccessConfig(tolerance=0.01, hold_s=2.0, max_time_s=30.0))

    def __post_init__(self) -> None:
        super().__post_init__()
        refuse_occluder(self.occluder, "the ply task")
        check_number("placement", self.placement, integer=True, at_least=0, at_most=len(PLACEMENTS) - 1)
        for name in ("reference", "start"):
            if len(getattr(self, name)) != 3:
                raise BadInput(f"{name} must be three numbers (m), got {getattr(self, name)!r}")
            for v in getattr(self, name):
                check_number(name, v)
        for move in self.guidance:
            if len(move) != 2 or move[0] not in AXES:
                raise BadInput(f"guidance moves must be (axis x|y|z, length m), got {move!r}")
            check_number("guidance length", move[1])
        for name in ("guidance_speed", "hand_speed", "stream_hz"):
            check_number(name, getattr(self, name), above=0)
        for name in ("guidance_pause_s", "start_settle_s"):
            check_number(name, getattr(self, name), at_least=0)
        check_number("stream_keep", self.stream_keep, integer=True, at_least=1, at_most=30)  # frames kept in memory


def guidance_path(start: np.ndarray, moves: tuple[tuple[str, float], ...], t0: float, speed: float,
                  pause: float) -> tuple[Callable[[float], np.ndarray], list[tuple[float, float]]]:
    """The hands' (2, 3) positions as a function of time for manual guidance from ``start`` (2, 3)
    at time t0: each move waits ``pause`` s, then shifts both hands ``length`` m along its axis at
    ``speed`` m/s. Returns the path and each move's (start, end) time (003 Fig. 7's dashed lines)."""
    start = np.asarray(start, float)
    knots, t, offset = [(t0, np.zeros(3))], t0, np.zeros(3)
    spans = []
    for axis, length in moves:
        step = np.zeros(3)
        step[AXES[axis]] = length
        t += pause
        knots.append((t, offset.copy()))
        t_end = t + abs(length) / speed
        offset = offset + step
        knots.append((t_end, offset.copy()))
        spans.append((t, t_end))
        t = t_end
    times = np.array([k[0] for k in knots])
    offsets = np.array([k[1] for k in knots])

    def path(now: float) -> np.ndarray:
        shift = np.array([np.interp(now, times, offsets[:, a]) for a in range(3)])
        return start + shift

    return path, spans


class PlyComanipTask:
    """Task protocol (tasks/__init__.py) of 003's co-manipulation; see the module docstring."""

    config_class = PlyComanipConfig
    default_method = {"model": "none", "feature": "depth-cnn", "controller": "twist-servo"}  # 003's
    # 003 III-D: 7 Hz, nothing to explore or fit online; the estimate is a displacement, not points
    # on the object, so the loop's per-point jump check does not apply; a stale estimate stops it.
    # The loop's cloud masks the ply by its hue, as 003 III-B segments it (the hands are skin).
    default_overrides = ("loop.rate_hz=7", "loop.explore_samples=0", "loop.max_feature_jump_m=null",
                         "loop.max_estimate_age_periods=1.5", "loop.min_time_s=0", "perception.mask=hsv",
                         "perception.hue_range=[200,260]", "perception.min_saturation=0.2",
                         "perception.min_value=0.03", "perception.depth_range=[0.05,1.2]")
    name = "ply-comanip-v0"

    def __init__(self, config: PlyComanipConfig | None = None, seed: int = 0) -> None:
        self.config = cfg = config or PlyComanipConfig()
        self.seed = seed
        self.success = cfg.success
        self.object_info = ObjectInfo(kind="ply", task=self.name)
        self.world = build(cfg)
        self.hands = SimHands(self.world, cfg)
        self.robot = self.sim_robot = SimTool(self.world, cfg)
        self.camera = StreamCamera(SimCamera(self.world, cfg.camera, seed=seed), cfg.stream_hz, cfg.stream_keep)
        self._built = self.world.get_state()
        self.guidance_spans: list[tuple[float, float]] = []
        try:
            first = np.array(cfg.reference if cfg.guidance else cfg.start, float)
            self.place(cfg.placement, first)
            self._start = self.world.get_state()
            reference = np.array(cfg.reference, float)
            self.goal = Goal(frame=None, vertices=reference[None], s=reference)
            self.reset()
        except BaseException:
            self.camera.close()
            raise

    def place(self, placement: int, displacement: np.ndarray) -> None:
        """From the built world: the hands take ``placement``'s edge vertices and walk to the
        displacement (3,) from the tool, then the ply settles (the camera not streaming)."""
        cfg = self.config
        self.camera.streaming = False
        self.world.set_state(self._built)
        separation, _ = PLACEMENTS[placement]
        self.hands.grasp(separation)
        targets = hand_targets(self.robot.state().q + np.asarray(displacement, float), placement)
        duration = self.hands.move(targets, cfg.hand_speed)
        self.settle(duration + cfg.start_settle_s)

    def settle(self, seconds: float) -> None:
        """Let the world run ``seconds`` (rounded to whole steps) with the tool still."""
        steps = int(round(seconds / self.world.timestep))
        if steps > 0:
            self.world.step(steps)

    def displacement(self) -> np.ndarray:
        """(3,) the true human-robot displacement d (m): the hands' midpoint minus the tool, tool axes."""
        return self.hands.midpoint() - self.robot.state().q

    def ground_truth(self) -> np.ndarray:
        """(1, 3) d, what the loop compares with the goal's d_ref."""
        return self.displacement()[None]

    def reset(self) -> None:
        """Back to the start (the step's displacement, or rest before guidance); the camera streams."""
        cfg = self.config
        self.world.set_state(self._start)
        for hand in self.hands.hands:
            hand.place(hand.position())
        if cfg.guidance:
            path, self.guidance_spans = guidance_path(self.hands.positions(), cfg.guidance, self.world.time,
                                                      cfg.guidance_speed, cfg.guidance_pause_s)
            self.hands.follow(path)
        self.camera.streaming = True

    def close(self) -> None:
        self.camera.close()
