"""dough-indent-v0 (002 IV-A): a plastic dough disc on the table, a three-finger hand on a Cartesian
arm, two depth cameras; one press makes a desired indentation whose place and depth differ from
every taught one.

The world (``sim/dough.py``, ``sim/hand.py``): the disc's bottom layer sticks to the table, so
the press's reaction is the table's and fingers 1 and 2 need only a small contact force (002
III-C); two cameras on opposite sides see the whole rim, fused into one cloud.

Teaching (002 III): each taught force (azimuth on the rim, height, magnitude) is pressed on a fresh
dough at the teach pose by the press executor of ``robots/press.py``; the frames before and after
are the TeachRecords the loop hands to the model. They are cached in a teach library (HDF5,
``offline/teach_library.py``) keyed by everything they depend on; ``teach.library`` names a file,
empty for the cache ($SHAPESERVO_CACHE or ~/.cache/shapeservo).

The goal: a seeded press on the task's own dough (which may be moved, turned or larger than the
taught one: ``pose``), at an azimuth at least ``min_azimuth_gap_deg`` from every taught one and a
magnitude at least ``min_magnitude_gap`` N from every taught one; its frame and vertices are the
goal, the force its contact applied (measured) is kept for the force error. The episode starts
from the untouched dough. ``final_metrics``: Chamfer and Hausdorff distances between the achieved
and desired surface vertices (m), the same for the untouched start (what doing nothing scores),
the force error between the executed and the goal's press, and the supporting fingers' imprint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from shapeservo.distances import chamfer_distance, hausdorff_distance
from shapeservo.errors import BadInput, SimulationDiverged
from shapeservo.offline.teach_library import default_library_path, library_key, load_library, save_library
from shapeservo.robots.motion import hold
from shapeservo.robots.press import PressConfig, PressExecutor
from shapeservo.robots.safety import Safety
from shapeservo.sim.camera import CameraConfig, MultiViewCamera, SimCamera, camera_xml, noise_seed
from shapeservo.sim.dough import DoughConfig, disc_mesh, dough_xml, place
from shapeservo.sim.hand import FINGERS, PALM, HandConfig, SimHand, hand_xml
from shapeservo.sim.occluder import refuse_occluder
from shapeservo.sim.scene import OBJECT, WorldConfig, compile_world, world_xml
from shapeservo.sim.world import SimWorld
from shapeservo.tasks import Goal, SuccessConfig, mean_vertex_error
from shapeservo.types import OBJECT_LABEL, Force, ObjectInfo, TeachRecord, check_number

DEFAULT_002_METHOD = {"model": "teach-library", "feature": "cloud", "controller": "teach-transfer"}
# 002's method explores nothing (it learns from teaching) and runs its presses to the end; the
# cloud is a set, so no per-point jump check; a 2 mm voxel keeps a few-mm dent in the cloud
DEFAULT_002_OVERRIDES = ("loop.explore_samples=0", "loop.stop_on_success=false", "loop.max_feature_jump_m=null",
                         "perception.voxel=0.002")
PRESS_TICK_S = 0.1  # the task's own presses (teaching, the goal) run at the loop's default rate
PRESS_LIMIT_S = 120.0  # per press: a sequence that has not finished by then is a failed task build
CRUSHED_FRACTION = 0.5  # a press moving a vertex farther than this fraction of the radius tore the dough
CONTACT_N = 1.0  # finger 3 pushing with more than this is in a press (contact: 2 x 0.1 N asked, 0.65 N at impact)
TASK_WORLD, TEACH_WORLD = 0, 1  # the two worlds' camera-noise streams (build_world's noise)
MERGE_S = 1.0  # pushes closer than this are one press (finger 3's force, falling as it opens on a sprung plate,
# crossed CONTACT_N four times in one press)


@dataclass(frozen=True)
class DoughPose:
    """Where a dough lies: its bottom centre at ``position`` (x, y) m, turned ``yaw_deg`` about the
    vertical, ``scale`` times the configured size."""

    position: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float = 0.0
    scale: float = 1.0

    def __post_init__(self) -> None:
        if len(self.position) != 2:
            raise BadInput(f"pose.position must be (x, y) m, got {self.position!r}")
        for i, v in enumerate(self.position):
            check_number(f"pose.position[{i}]", v)
        check_number("pose.yaw_deg", self.yaw_deg)
        check_number("pose.scale", self.scale, above=0.5, at_most=2.0)


@dataclass(frozen=True)
class PressSpec:
    """A press on the rim of a dough at rest, in the dough's own frame: at ``azimuth_deg``, at
    ``height`` (a fraction of the dough's height), towards the axis, of ``magnitude`` N."""

    azimuth_deg: float
    height: float
    magnitude: float

    def force(self, dough: DoughConfig, pose: DoughPose) -> Force:
        """The world-frame Force of this press on ``dough`` lying at ``pose``."""
        a = np.deg2rad(self.azimuth_deg + pose.yaw_deg)
        radial = np.array([np.cos(a), np.sin(a), 0.0])
        base = np.array([*pose.position, 0.0])
        point = base + pose.scale * (dough.radius * radial + [0.0, 0.0, self.height * dough.height])
        return Force(point, -radial, self.magnitude)


@dataclass(frozen=True)
class TeachConfig:
    """The taught forces: every combination of ``azimuths_deg``, ``heights`` and ``magnitudes``,
    pressed on a dough at ``pose``; ``library``: the teach library file ("" for the cache)."""

    azimuths_deg: tuple[float, ...] = (0.0,)
    heights: tuple[float, ...] = (0.5,)
    magnitudes: tuple[float, ...] = (2.5, 3.0, 3.5)
    pose: DoughPose = field(default_factory=DoughPose)
    library: str = ""

    def __post_init__(self) -> None:
        if not (self.azimuths_deg and self.heights and self.magnitudes):
            raise BadInput("teach: needs at least one azimuth, height and magnitude")
        for m in self.magnitudes:
            check_number("teach.magnitudes[]", m, above=0)
        for h in self.heights:
            check_number("teach.heights[]", h, at_least=0, at_most=1)
        for a in self.azimuths_deg:
            check_number("teach.azimuths_deg[]", a)

    def specs(self) -> list[PressSpec]:
        return [PressSpec(a, h, m) for a in self.azimuths_deg for h in self.heights for m in self.magnitudes]


@dataclass(frozen=True)
class DoughGoalConfig:
    """The seeded goal press: azimuth, height (fraction) and magnitude uniform in their ranges,
    redrawn until it is ``min_azimuth_gap_deg`` from every taught azimuth and
    ``min_magnitude_gap`` N from every taught magnitude."""

    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    height: tuple[float, float] = (0.5, 0.5)
    magnitude: tuple[float, float] = (2.4, 3.6)
    min_azimuth_gap_deg: float = 20.0
    min_magnitude_gap: float = 0.1

    def __post_init__(self) -> None:
        for name in ("azimuth_deg", "height", "magnitude"):
            lo, hi = getattr(self, name)
            check_number(f"goal.{name}[0]", lo)
            check_number(f"goal.{name}[1]", hi, at_least=lo)
        check_number("goal.magnitude[0]", self.magnitude[0], above=0)
        check_number("goal.height[0]", self.height[0], at_least=0)
        check_number("goal.height[1]", self.height[1], at_most=1)
        check_number("goal.min_azimuth_gap_deg", self.min_azimuth_gap_deg, at_least=0, at_most=90)
        check_number("goal.min_magnitude_gap", self.min_magnitude_gap, at_least=0)


@dataclass(frozen=True)
class DoughTaskConfig(WorldConfig):
    """The world (``camera`` and ``camera2`` on opposite sides), the dough and where it lies
    (``pose``), the hand, the press, teaching, the goal, success, the start's settling time (s).

    Success: the mean vertex error to the goal below ``success_fraction`` of the untouched
    dough's, held ``success.hold_s`` up to the end (its ``tolerance`` is set from the goal: a dent
    moves a few percent of the vertices, so one fixed tolerance in mm would pass doing nothing
    on a shallow goal and fail a good press on a deep one)."""

    camera: CameraConfig = field(default_factory=lambda: CameraConfig(
        width=320, height=240, position=(0.22, -0.3, 0.3), lookat=(0.0, 0.0, 0.01)))
    camera2: CameraConfig = field(default_factory=lambda: CameraConfig(
        width=320, height=240, position=(-0.22, 0.3, 0.3), lookat=(0.0, 0.0, 0.01)))
    timestep: float = 0.004
    solver: str = "CG"  # 2x Newton's speed on the dough's grid nodes, same dents
    dough: DoughConfig = field(default_factory=DoughConfig)
    pose: DoughPose = field(default_factory=DoughPose)
    hand: HandConfig = field(default_factory=HandConfig)
    press: PressConfig = field(default_factory=PressConfig)
    teach: TeachConfig = field(default_factory=TeachConfig)
    goal: DoughGoalConfig = field(default_factory=DoughGoalConfig)
    success: SuccessConfig = field(default_factory=lambda: SuccessConfig(hold_s=1.0, max_time_s=30.0))
    success_fraction: float = 0.5
    start_settle_s: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        refuse_occluder(self.occluder, "the dough tasks")
        if (self.camera2.width, self.camera2.height) != (self.camera.width, self.camera.height):
            raise BadInput("camera2 must render the same image size as camera")
        limit = self.hand.force_limit
        if self.press.force_rate > self.hand.force_rate:
            raise BadInput(f"press.force_rate {self.press.force_rate} N/s: the hand changes a setpoint at most at "
                           f"hand.force_rate {self.hand.force_rate} N/s")
        if max(*self.teach.magnitudes, self.goal.magnitude[1]) > limit:
            raise BadInput(f"teach.magnitudes and goal.magnitude must stay within hand.force_limit {limit} N")
        reach = self.hand.open_reach - self.hand.tip_radius
        for name, pose in (("pose", self.pose), ("teach.pose", self.teach.pose)):
            pressed = pose.scale * self.pressed_radius()
            if pressed >= reach - 0.005:
                raise BadInput(f"{name}.scale {pose.scale}: what the fingers press, {pressed:.3f} m from the axis, "
                               f"does not fit between the open fingertips (hand.open_reach less a tip: {reach:.3f} m)")
        if self.dough.contact_solref < 2 * self.timestep:
            raise BadInput(f"dough.contact_solref {self.dough.contact_solref} s must be at least two physics steps "
                           f"({2 * self.timestep} s)")
        check_number("start_settle_s", self.start_settle_s, at_least=0)
        check_number("success_fraction", self.success_fraction, above=0, at_most=1)

    def pressed_radius(self) -> float:
        """How far from the dough's axis (m, at scale 1) the fingers meet what they press: the rim."""
        return self.dough.radius

    def fixtures_xml(self, pose: DoughPose) -> str:
        """MJCF bodies around a dough at ``pose`` (none here; a mould for dough-square-v0)."""
        return ""


@dataclass
class DoughWorld:
    """One built world: physics, hand (and Safety over it), cameras, the dough's start state."""

    world: SimWorld
    hand: SimHand
    camera: MultiViewCamera
    start: np.ndarray

    def close(self) -> None:
        self.camera.close()


def applied_presses(log: list[tuple[float, np.ndarray, np.ndarray]]) -> list[tuple[Force, np.ndarray]]:
    """The presses in a hand's contact log: each stretch of steps where finger 3 pushes with more
    than CONTACT_N (stretches less than MERGE_S apart are one), as the Force at its peak (finger
    3's contact point, direction and magnitude) and fingers 1 and 2's contact points (2, 3) at
    that step."""
    if not log:
        return []
    magnitude = np.array([np.linalg.norm(v[2]) for _, v, _ in log])
    times = np.array([t for t, _, _ in log])
    pressing = magnitude > CONTACT_N
    edges = np.flatnonzero(np.diff(np.concatenate([[0], pressing.astype(int), [0]])))
    stretches: list[list[int]] = []
    for start, end in zip(edges[::2], edges[1::2]):
        if stretches and times[start] - times[stretches[-1][1] - 1] < MERGE_S:
            stretches[-1][1] = end
        else:
            stretches.append([start, end])
    presses = []
    for start, end in stretches:
        k = start + int(np.argmax(magnitude[start:end]))
        _, vectors, points = log[k]
        presses.append((Force(points[2], vectors[2], magnitude[k]), points[:2].copy()))
    return presses


def surface_vertices(tets: np.ndarray) -> np.ndarray:
    """Indices of the vertices on the boundary of a tetrahedral mesh (E, 4): those of faces that
    belong to one tetrahedron only."""
    faces = np.sort(np.concatenate([tets[:, [0, 1, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 3]], tets[:, [1, 2, 3]]]),
                    axis=1)
    unique, counts = np.unique(faces, axis=0, return_counts=True)
    return np.unique(unique[counts == 1])


def build_world(cfg: DoughTaskConfig, pose: DoughPose, name: str,
                noise: tuple[int, int] = (0, TASK_WORLD)) -> DoughWorld:
    """A world with the dough at ``pose`` (its bottom layer stuck to the table), the hand parked
    over it out of the cameras' view, both cameras; settled, its start state kept. ``noise``:
    (seed, world) of the cameras' depth-noise streams (``noise_seed``), one per camera."""
    rest, tets = disc_mesh(cfg.dough)
    points = place(rest, (*pose.position, 0.0), np.deg2rad(pose.yaw_deg), pose.scale)
    top = pose.scale * cfg.dough.height
    bodies, actuators = hand_xml(cfg.hand, (*pose.position, top + cfg.press.park))
    xml = world_xml(name, cfg, dough_xml(OBJECT, cfg.dough, points, tets),
                    (bodies, "", actuators), props=camera_xml(cfg.camera2, name="rgbd2") + cfg.fixtures_xml(pose))
    world = compile_world(xml, OBJECT, drag=0.0)
    robot_bodies = (PALM, *FINGERS)
    cameras = [SimCamera(world, cfg.camera, "rgbd", robot_bodies, seed=noise_seed(*noise, 0))]
    try:
        cameras.append(SimCamera(world, cfg.camera2, "rgbd2", robot_bodies, seed=noise_seed(*noise, 1)))
        hand = SimHand(world, cfg.hand)
        hold(Safety(hand), cfg.start_settle_s, PRESS_TICK_S)
    except BaseException:
        for camera in cameras:
            camera.close()
        raise
    return DoughWorld(world, hand, MultiViewCamera(cameras), world.get_state())


def execute(built: DoughWorld, forces: list[Force], press: PressConfig) -> None:
    """Press ``forces`` in order on ``built``'s dough with the press executor, through Safety;
    SimulationDiverged when the sequence does not finish within PRESS_LIMIT_S a press, or when a press
    moved a vertex farther than CRUSHED_FRACTION of the dough's radius (a force past what
    this dough holds)."""
    if not forces:
        return
    safe = Safety(built.hand)
    executor = PressExecutor(press)
    vertices = built.world.flex_vertices(0)
    executor.start(forces, vertices.mean(axis=0), float(vertices[:, 2].max()))
    limit_s = PRESS_LIMIT_S * len(forces)
    for _ in range(int(limit_s / PRESS_TICK_S)):
        if executor.done:
            break
        safe.apply(executor(safe.state().q, PRESS_TICK_S), PRESS_TICK_S)
    else:
        raise SimulationDiverged(f"a sequence of {len(forces)} presses did not finish within {limit_s:g} s")
    moved = float(np.max(np.linalg.norm(built.world.flex_vertices(0) - vertices, axis=1)))
    limit = CRUSHED_FRACTION * 0.5 * float(np.ptp(vertices[:, 0]))
    if moved > limit:
        raise SimulationDiverged(f"a press moved a dough vertex by {moved * 1e3:.1f} mm (more than "
                                 f"{limit * 1e3:.1f}, {CRUSHED_FRACTION:g} of its radius): the dough tore")


class DoughTask:
    """002's dough tasks: teaching, a seeded goal pressed on the task's own dough, the Task
    protocol and the metrics; a task names its taught press sequences (``taught_sequences``) and
    its goal's (``seeded_goal``)."""

    config_class: type[DoughTaskConfig] = DoughTaskConfig
    default_method = DEFAULT_002_METHOD
    default_overrides: tuple[str, ...] = DEFAULT_002_OVERRIDES
    name = ""
    supports_on_dough = True  # fingers 1 and 2 touch the dough (not a fixture around it)

    def __init__(self, config: DoughTaskConfig | None = None, seed: int = 0) -> None:
        self.config = config or self.config_class()
        self.seed = seed
        self.success = self.config.success
        self.object_info = ObjectInfo(kind="dough", label=OBJECT_LABEL, task=self.name or None)
        self.surface = surface_vertices(disc_mesh(self.config.dough)[1])
        built = build_world(self.config, self.config.pose, self.name, (seed, TASK_WORLD))
        self.world, self.camera, self._start = built.world, built.camera, built.start
        self.robot = self.hand = built.hand  # a runner may wrap self.robot
        try:
            self.rest_vertices = self.ground_truth()
            self.teaching = tuple(self.taught())
            self.goal_forces = self.seeded_goal(np.random.default_rng(seed))
            self.hand.contact_log = []
            execute(built, self.goal_forces, self.config.press)
            self.goal_presses = applied_presses(self.hand.contact_log)
            self.goal = Goal(frame=self.camera.capture(), vertices=self.ground_truth())
            untouched = mean_vertex_error(self.rest_vertices, self.goal.vertices)
            self.success = replace(self.config.success, tolerance=max(self.config.success_fraction * untouched, 1e-9))
            self.reset()
        except BaseException:
            built.close()
            raise

    # --- teaching and the goal ----------------------------------------------------------------
    def teach_key(self) -> str:
        """What the teaching depends on, digested (the teach library's key)."""
        c = self.config
        taught = [[(f.point.tolist(), f.direction.tolist(), f.magnitude) for f in forces]
                  for forces in self.taught_sequences()]
        return library_key({"task": self.name, "dough": asdict(c.dough), "hand": asdict(c.hand),
                            "press": asdict(c.press), "taught": taught, "fixtures": c.fixtures_xml(c.teach.pose),
                            "teach_pose": asdict(c.teach.pose), "cameras": [asdict(c.camera), asdict(c.camera2)],
                            "timestep": c.timestep, "solver": c.solver})

    def taught(self) -> list[TeachRecord]:
        """The teach library: read from ``teach.library`` (or the cache) when the file is there (a
        corrupt one or one taught on something else is a CorruptFile), else taught now and saved."""
        key = self.teach_key()
        path = Path(self.config.teach.library) if self.config.teach.library else default_library_path(self.name, key)
        if path.exists():
            return load_library(path, key)
        records = self.teach()
        save_library(path, records, self.name, key, {"teach": asdict(self.config.teach)})
        return records

    def teach(self) -> list[TeachRecord]:
        """002 III's teach scenario: every taught press sequence on a fresh dough at the teach pose."""
        cfg = self.config
        built = build_world(cfg, cfg.teach.pose, self.name, (0, TEACH_WORLD))  # the library serves every seed
        try:
            records = []
            for forces in self.taught_sequences():
                built.world.set_state(built.start)
                built.hand.open_fingers()
                initial = built.camera.capture()
                execute(built, forces, cfg.press)
                records.append(TeachRecord(tuple(forces), initial, built.camera.capture()))
            return records
        finally:
            built.close()

    def taught_sequences(self) -> list[list[Force]]:
        """The taught press sequences, in the teach pose's world frame."""
        raise NotImplementedError

    def seeded_goal(self, rng: np.random.Generator) -> list[Force]:
        """The seeded goal's presses on the task's dough, in order."""
        raise NotImplementedError

    # --- the Task protocol ------------------------------------------------------------------
    def ground_truth(self) -> np.ndarray:
        return self.world.flex_vertices(0)

    def reset(self) -> None:
        """The untouched dough (its plastic strain too), the hand open above it; the contact log restarts."""
        self.world.set_state(self._start)
        self.hand.open_fingers()
        self.hand.contact_log = []

    def final_metrics(self) -> dict[str, float | int | None]:
        """The achieved shape against the desired (surface vertices, m), the untouched start's
        distances for reference, the force error (N: the executed presses' peak contact forces
        against the goal's, a missing press counted as no force) and the supporting fingers'
        imprint (m: how far the surface vertex nearest each of their contacts moved; None where
        they touch something else, ``supports_on_dough`` False)."""
        s = self.surface
        achieved, desired, rest = self.ground_truth()[s], self.goal.vertices[s], self.rest_vertices[s]
        done = applied_presses(self.hand.contact_log or [])
        errors, points, imprint = [], [], 0.0
        for k, (goal_force, _) in enumerate(self.goal_presses):
            if k < len(done):
                force, support = done[k]
                errors.append(float(np.linalg.norm(force.vector - goal_force.vector)))
                points.append(float(np.linalg.norm(force.point - goal_force.point)))
                nearest = [int(np.argmin(np.linalg.norm(rest - p, axis=1))) for p in support]
                imprint = max([imprint, *(float(np.linalg.norm(achieved[i] - rest[i])) for i in nearest)])
            else:
                errors.append(float(np.linalg.norm(goal_force.vector)))
        return {
            "chamfer_m": chamfer_distance(achieved, desired),
            "hausdorff_m": hausdorff_distance(achieved, desired),
            "chamfer_untouched_m": chamfer_distance(rest, desired),
            "hausdorff_untouched_m": hausdorff_distance(rest, desired),
            "force_error_n": float(np.mean(errors)) if errors else None,
            "force_point_error_m": float(np.mean(points)) if points else None,
            "support_imprint_m": imprint if done and self.supports_on_dough else None,
            "presses_executed": len(done),
            "presses_desired": len(self.goal_presses),
        }

    def close(self) -> None:
        self.camera.close()


class DoughIndentTask(DoughTask):
    """dough-indent-v0: see the module docstring."""

    name = "dough-indent-v0"

    def taught_sequences(self) -> list[list[Force]]:
        """One press per taught force (``TeachConfig.specs``)."""
        c = self.config
        return [[spec.force(c.dough, c.teach.pose)] for spec in c.teach.specs()]

    def seeded_goal(self, rng: np.random.Generator) -> list[Force]:
        """The one press of ``goal_spec``, on the dough at ``pose``."""
        return [self.goal_spec(rng).force(self.config.dough, self.config.pose)]

    def goal_spec(self, rng: np.random.Generator) -> PressSpec:
        """The seeded goal press, apart from every taught one (``DoughGoalConfig``)."""
        g, t = self.config.goal, self.config.teach
        for _ in range(1000):
            spec = PressSpec(rng.uniform(*g.azimuth_deg), rng.uniform(*g.height), rng.uniform(*g.magnitude))
            gaps = [abs((spec.azimuth_deg - a + 180.0) % 360.0 - 180.0) for a in t.azimuths_deg]
            if min(gaps) >= g.min_azimuth_gap_deg and \
                    min(abs(spec.magnitude - m) for m in t.magnitudes) >= g.min_magnitude_gap:
                return spec
        raise BadInput(f"{self.name}: no goal press keeps the gaps from the taught ones; widen the goal's ranges")
