"""The dough-pressing pieces without the simulator (002): the fingertip force PID on a spring, Safety and the
limit audit on a hand's force axes, point-set distances, force mapping and the teach library on synthetic disc
clouds, the library file, the press executor on a scripted hand, the unordered-cloud feature and its error."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from shapeservo.control.teach_transfer import TeachTransfer, within_height
from shapeservo.distances import chamfer_distance, hausdorff_distance, nearest_distances
from shapeservo.errors import BadInput, CorruptFile, PlanFailed
from shapeservo.features.cloud_points import CloudPointsConfig, CloudPointsFeature
from shapeservo.metrics import episode_metrics
from shapeservo.models.broyden import BroydenJacobian
from shapeservo.models.teach_library import (
    Similarity,
    TeachLibrary,
    TeachLibraryConfig,
    dent,
    dent_azimuth,
    map_force,
    nearest_variance,
    turn_dent_onto,
    yaw_rotation,
)
from shapeservo.offline.teach_library import library_key, load_library, save_library
from shapeservo.robots.audit import LimitAudit
from shapeservo.robots.force_control import ForcePID, ForcePIDConfig
from shapeservo.robots.press import PressConfig, PressExecutor, press_pose
from shapeservo.robots.safety import BAD_COMMAND, safe_command
from shapeservo.types import (
    CameraIntrinsics,
    CommandSpace,
    EpisodeLog,
    Force,
    Frame,
    Percept,
    PointCloud,
    RobotState,
    TeachRecord,
    TeachSample,
)

SEED = 1234  # conftest's rng seed

# --- a hand's command space: TCP x, y, z, yaw velocities, then three fingertip force setpoints (N) ------------
FORCE_LIMIT, FORCE_RATE = 10.0, 5.0
FORCE_SPACE = CommandSpace(
    "force", ("x", "y", "z", "yaw", "f1", "f2", "f3"),
    velocity_limit=np.array([0.1, 0.1, 0.1, 1.0, FORCE_RATE, FORCE_RATE, FORCE_RATE]),
    position_lower=np.array([-0.5, -0.5, 0.0, -np.pi, 0.0, 0.0, 0.0]),
    position_upper=np.array([0.5, 0.5, 0.5, np.pi, FORCE_LIMIT, FORCE_LIMIT, FORCE_LIMIT]),
    force_axes=(4, 5, 6),
)
VEL, FORCES = FORCE_SPACE.velocity_axes, list(FORCE_SPACE.force_axes)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (degrees) between unit vectors a and b."""
    return math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))


# --- 1. the force loop -----------------------------------------------------------------------------------------

def test_force_pid_settles_on_springs_of_known_stiffness():
    # two fingers at once, each against its own spring f = k max(x - x0, 0), from 5 mm short of contact
    stiffness, x0, setpoint, dt = np.array([300.0, 3000.0]), 0.005, 1.2, 0.004
    cfg = ForcePIDConfig()
    pid = ForcePID(cfg, fingers=2)
    x, fastest = np.zeros(2), 0.0
    for _ in range(round(20.0 / dt)):
        speed = pid.update(stiffness * np.maximum(x - x0, 0.0), np.full(2, setpoint), dt)
        fastest = max(fastest, float(np.max(np.abs(speed))))
        x = x + speed * dt
    force = stiffness * np.maximum(x - x0, 0.0)
    assert np.all(np.abs(force - setpoint) < 0.01)
    np.testing.assert_allclose(x, x0 + setpoint / stiffness, atol=1e-4)
    assert 0 < fastest <= cfg.max_speed


# --- 2. Safety on force axes -----------------------------------------------------------------------------------

def check_hand_command(sent: np.ndarray, u: np.ndarray, p: np.ndarray, dt: float, kinds: list[str]) -> None:
    """Everything Safety promises for a finite command ``u`` (7,) from targets ``p`` (7,) over ``dt``."""
    lo, hi, limit = FORCE_SPACE.position_lower, FORCE_SPACE.position_upper, FORCE_SPACE.velocity_limit
    assert np.all(np.isfinite(sent))
    # force axes: inside the fingertip force limit always, within the rate of a setpoint already inside
    f = sent[FORCES]
    assert np.all((f >= 0.0) & (f <= FORCE_LIMIT))
    inside = (p[FORCES] >= 0.0) & (p[FORCES] <= FORCE_LIMIT)
    assert np.all(np.abs(f - p[FORCES])[inside] <= FORCE_RATE * dt * (1 + 1e-12))
    assert ("force_limited" in kinds) == bool(np.any(f != u[FORCES]))
    # velocity axes: the usual speed and box guarantees
    v, pv, lov, hiv = sent[VEL], p[VEL], lo[VEL], hi[VEL]
    assert np.all(np.abs(v) <= limit[VEL])
    nxt = pv + v * dt
    was_inside = (pv >= lov) & (pv <= hiv)
    assert np.all((nxt >= lov - 1e-12)[was_inside]) and np.all((nxt <= hiv + 1e-12)[was_inside])
    assert np.all(nxt[pv < lov] >= pv[pv < lov]) and np.all(nxt[pv > hiv] <= pv[pv > hiv])


anything = st.floats(allow_nan=True, allow_infinity=True, width=64)
setpoints = st.one_of(st.floats(-1e300, 1e300), st.floats(-20.0, 30.0))  # far beyond the limit, or near it
positions = arrays(np.float64, 4, elements=st.floats(-0.2, 1.2))  # fractions of the box, up to 20% outside


@settings(max_examples=300, deadline=None)
@given(u=arrays(np.float64, 7, elements=st.one_of(anything, st.floats(-20.0, 30.0))),
       frac=positions, current=arrays(np.float64, 3, elements=setpoints),
       measured=arrays(np.float64, 3, elements=st.floats(-1e3, 1e3)), dt=st.floats(1e-3, 1.0))
def test_a_fingertip_force_beyond_its_limit_is_never_commanded(u, frac, current, measured, dt):
    lo, hi = FORCE_SPACE.position_lower[VEL], FORCE_SPACE.position_upper[VEL]
    position = lo + frac * (hi - lo)
    q = np.concatenate([position, measured])
    q_target = np.concatenate([position, current])
    sent, kinds = safe_command(u, q, dt, FORCE_SPACE, q_target=q_target)
    if np.all(np.isfinite(u)):
        check_hand_command(sent, u, q_target, dt, kinds)
    else:  # the hand holds still: velocities zero, each setpoint held where it is, inside the limit
        held = np.clip(np.nan_to_num(current, nan=0.0, posinf=0.0, neginf=0.0), 0.0, FORCE_LIMIT)
        assert np.array_equal(sent, np.concatenate([np.zeros(4), held])) and kinds == [BAD_COMMAND]


@pytest.mark.parametrize("current, asked, dt, expected", [
    (2.0, 8.0, 0.1, 2.5),     # the rate: 5 N/s over 0.1 s
    (2.0, 2.3, 0.1, 2.3),     # within the rate: obeyed
    (9.9, 50.0, 0.1, 10.0),   # the rate would allow 10.4 N: the limit holds
    (15.0, 15.0, 0.1, 10.0),  # a setpoint beyond the limit already is brought inside at once
    (-3.0, -3.0, 0.1, 0.0),   # no pulling force
    (1.0, -4.0, 1.0, 0.0),
])
def test_force_setpoints_are_rate_limited_then_clipped_into_the_force_limit(current, asked, dt, expected):
    q = np.array([0.0, 0.0, 0.2, 0.0, current, current, current])
    u = np.array([0.0, 0.0, 0.0, 0.0, asked, 1.0, 1.0])
    sent, kinds = safe_command(u, q, dt, FORCE_SPACE, q_target=q)
    assert sent[4] == pytest.approx(expected, abs=1e-12)
    assert ("force_limited" in kinds) == bool(np.any(sent[4:] != u[4:]))


def test_nan_on_one_axis_stops_the_arm_and_holds_the_fingers_forces():
    q = np.array([0.0, 0.0, 0.2, 0.0, 3.0, 2.0, 3.5])
    u = np.array([0.05, 0.0, 0.0, 0.0, 3.0, np.nan, 3.0])
    sent, kinds = safe_command(u, q, 0.01, FORCE_SPACE, q_target=q)  # a bad command mid-press does not open the hand
    assert np.array_equal(sent, [0.0, 0.0, 0.0, 0.0, 3.0, 2.0, 3.5]) and kinds == [BAD_COMMAND]


# --- 3. CommandSpace with force axes ---------------------------------------------------------------------------

def space_with(force_axes) -> CommandSpace:
    return CommandSpace("force", FORCE_SPACE.labels, FORCE_SPACE.velocity_limit, FORCE_SPACE.position_lower,
                        FORCE_SPACE.position_upper, force_axes=force_axes)


@pytest.mark.parametrize("force_axes", [(4, 4), (4, 5, 4), (7,), (-1,), (1.5,), ("4",)])
def test_command_space_rejects_bad_force_axes(force_axes):
    with pytest.raises(BadInput, match="force_axes"):
        space_with(force_axes)


def test_velocity_axes_are_the_complement_of_the_force_axes():
    assert FORCE_SPACE.velocity_axes.tolist() == [True] * 4 + [False] * 3
    assert space_with(()).velocity_axes.tolist() == [True] * 7
    odd = space_with((np.int64(0), 3))
    assert odd.force_axes == (0, 3) and all(type(i) is int for i in odd.force_axes)
    assert odd.velocity_axes.tolist() == [False, True, True, False, True, True, True]


# --- 4. the limit audit on force axes --------------------------------------------------------------------------

class FakeHand:
    """A Robot over FORCE_SPACE: the TCP integrates its velocities, each finger's measured force is the setpoint
    it was sent (q_target holds the setpoints, q the measured forces)."""

    command_space = FORCE_SPACE

    def __init__(self) -> None:
        self.position = np.array([0.0, 0.0, 0.2, 0.0])
        self.setpoint = np.zeros(3)
        self.stamp = 0.0

    def state(self) -> RobotState:
        q = np.concatenate([self.position, self.setpoint])
        return RobotState(q, self.stamp, q_target=q.copy())

    def apply(self, u: np.ndarray, dt: float) -> None:
        self.position = self.position + u[:4] * dt
        self.setpoint = np.array(u[4:], dtype=float)
        self.stamp += dt

    def stop(self) -> None:
        pass


def test_limit_audit_passes_safe_force_commands_and_measures_a_setpoint_beyond_the_limit():
    rng, dt = np.random.default_rng(SEED), 0.02
    audit = LimitAudit(FakeHand())
    for _ in range(200):  # wild requests, each made safe first (forces up to 20 N asked, speeds 3x the limit)
        u = np.concatenate([rng.uniform(-0.3, 0.3, 3), rng.uniform(-3, 3, 1), rng.uniform(-5, 20, 3)])
        sent, _ = safe_command(u, audit.state().q, dt, FORCE_SPACE, q_target=audit.state().q_target)
        audit.apply(sent, dt)
    assert audit.within_limits and audit.max_force_excess_n == 0.0
    assert audit.report()["max_force_excess_n"] == 0.0 and audit.max_velocity_ratio <= 1 + 1e-9

    # bypassing Safety: 12.5 N on finger 1 and -3 N on finger 2 against the [0, 10] N limit
    audit.apply(np.array([0.0, 0.0, 0.0, 0.0, 12.5, -3.0, 0.0]), dt)
    assert audit.max_force_excess_n == pytest.approx(3.0, abs=1e-12)
    audit.apply(np.array([0.0, 0.0, 0.0, 0.0, 13.25, 0.0, 0.0]), dt)
    report = audit.report()
    assert report["max_force_excess_n"] == pytest.approx(3.25, abs=1e-12)
    assert report["within_limits"] is False and not audit.within_limits
    assert report["max_target_workspace_excess_m"] == 0.0  # newtons are not counted as metres


# --- 5. point-set distances ------------------------------------------------------------------------------------

def grid_points(n: int = 5, spacing: float = 0.01) -> np.ndarray:
    """(n^3, 3) a cubic grid of ``spacing`` m."""
    a = np.arange(n) * spacing
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)


def test_distances_of_a_shifted_set_are_the_shift():
    a = grid_points()
    b = (a + [0.0, 0.0, 0.002])[::-1]  # 2 mm along z (less than half the 1 cm spacing), in another order
    np.testing.assert_allclose(nearest_distances(a, b), 0.002, atol=1e-15)
    assert chamfer_distance(a, b) == pytest.approx(0.002, abs=1e-15)
    assert hausdorff_distance(a, b) == pytest.approx(0.002, abs=1e-15)


def test_distances_of_a_subset_and_of_a_single_outlier():
    line = np.column_stack([np.arange(10) * 0.01, np.zeros(10), np.zeros(10)])  # 0, 1, ..., 9 cm along x
    half = line[:5]  # the others lie 1, 2, .., 5 cm from it: mean 1.5 cm over the 10 points
    assert chamfer_distance(line, half) == pytest.approx(0.5 * 0.015, abs=1e-15)
    assert hausdorff_distance(line, half) == pytest.approx(0.05, abs=1e-15)
    np.testing.assert_array_equal(nearest_distances(half, line), np.zeros(5))
    # one outlier 30 cm above the first point: it alone makes the distance
    noisy = np.vstack([line, [0.0, 0.0, 0.3]])
    assert hausdorff_distance(line, noisy) == pytest.approx(0.3, abs=1e-15)
    assert chamfer_distance(line, noisy) == pytest.approx(0.5 * 0.3 / 11, abs=1e-15)


@pytest.mark.parametrize("a, b", [
    (np.zeros((0, 3)), np.zeros((4, 3))),
    (np.zeros((4, 3)), np.zeros((0, 3))),
    (np.array([[0.0, np.nan, 0.0]]), np.zeros((4, 3))),
    (np.zeros((4, 3)), np.array([[np.inf, 0.0, 0.0]])),
    (np.zeros((4, 3)), np.zeros((4, 2))),
    (np.zeros(3), np.zeros((4, 3))),
])
def test_distances_refuse_empty_non_finite_and_mismatched_sets(a, b):
    for distance in (nearest_distances, chamfer_distance, hausdorff_distance):
        with pytest.raises(BadInput, match="point-set distance"):
            distance(a, b)


# --- 6. forces through a similarity ----------------------------------------------------------------------------

def test_a_force_mapped_through_a_known_rigid_transform_lands_exactly():
    axis = np.array([0.3, -1.2, 0.7]) / np.linalg.norm([0.3, -1.2, 0.7])
    rotation = Rotation.from_rotvec(1.1 * axis).as_matrix()
    transform = Similarity(1.3, rotation, np.array([0.1, -0.2, 0.05]))
    force = Force(np.array([0.04, 0.01, 0.015]), np.array([-0.6, 0.8, 0.0]), 1.25)
    mapped = map_force(force, transform)
    np.testing.assert_allclose(mapped.point, 1.3 * rotation @ force.point + [0.1, -0.2, 0.05], atol=1e-12)
    np.testing.assert_allclose(mapped.direction, rotation @ force.direction, atol=1e-12)
    assert mapped.magnitude == 1.25
    np.testing.assert_allclose(transform.inverse(transform(force.point[None]))[0], force.point, atol=1e-15)


def test_a_quarter_turn_maps_a_force_as_worked_out_by_hand():
    # (x, y, z) -> 2 (-y, x, z) + (1, 0, 0)
    mapped = map_force(Force(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 0.0]), 0.5),
                       Similarity(2.0, yaw_rotation(np.pi / 2), np.array([1.0, 0.0, 0.0])))
    np.testing.assert_allclose(mapped.point, [-3.0, 2.0, 6.0], atol=1e-15)
    np.testing.assert_allclose(mapped.direction, [0.0, 1.0, 0.0], atol=1e-15)
    assert mapped.magnitude == 0.5


# --- 7. the teach library on synthetic disc clouds -------------------------------------------------------------

RADIUS, HEIGHT = 0.05, 0.03  # a disc of dough, its axis the world z through the origin, its base at z = 0
PRESS = Force(np.array([RADIUS, 0.0, HEIGHT / 2]), np.array([-1.0, 0.0, 0.0]), 1.0)  # the rim at azimuth 0
TAUGHT = ((0.001, 1.0), (0.002, 1.2), (0.003, 1.4))  # (dent depth m, force N)


def disc_cloud(rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """(n, 3) points uniformly on the side (55%) and the top of the disc."""
    side = int(0.55 * n)
    azimuth, z = rng.uniform(-np.pi, np.pi, side), rng.uniform(0.0, HEIGHT, side)
    r, a = RADIUS * np.sqrt(rng.uniform(0.0, 1.0, n - side)), rng.uniform(-np.pi, np.pi, n - side)
    return np.vstack([np.column_stack([RADIUS * np.cos(azimuth), RADIUS * np.sin(azimuth), z]),
                      np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n - side, HEIGHT)])])


def dented(points: np.ndarray, depth: float, flat: float = 0.006, edge: float = 0.012) -> np.ndarray:
    """The disc with its side pushed in around azimuth 0 at mid-height: by ``depth`` within ``flat`` m (along the
    surface) of the centre of the press, falling smoothly (cos^2) to nothing at ``edge`` m."""
    azimuth, radius = np.arctan2(points[:, 1], points[:, 0]), np.linalg.norm(points[:, :2], axis=1)
    side = np.isclose(radius, RADIUS) & (points[:, 2] < HEIGHT)
    away = np.hypot(RADIUS * azimuth, points[:, 2] - HEIGHT / 2)
    bump = np.cos(0.5 * np.pi * np.clip((away - flat) / (edge - flat), 0.0, 1.0)) ** 2
    radius = radius - side * depth * bump
    return np.column_stack([radius * np.cos(azimuth), radius * np.sin(azimuth), points[:, 2]])


@pytest.fixture(scope="module")
def taught() -> tuple[TeachLibrary, list[TeachSample], np.ndarray]:
    """A library taught the three presses of TAUGHT on one disc (the library's 400 points, 6 yaw starts)."""
    initial = disc_cloud(np.random.default_rng(SEED))
    samples = [TeachSample((Force(PRESS.point, PRESS.direction, f),), PointCloud(initial),
                           PointCloud(dented(initial, depth))) for depth, f in TAUGHT]
    library = TeachLibrary(TeachLibraryConfig(yaw_starts=6))
    library.teach(samples)
    return library, samples, initial


def test_dent_reads_each_taught_depth(taught):
    library, samples, _ = taught
    for (depth, _), sample, entry in zip(TAUGHT, samples, library.entries):
        head, read = dent(sample.final.points, sample.forces[0], library.cfg.probe_radius)
        assert abs(read - depth) < 5e-4 and read == entry.depths[0]
        np.testing.assert_allclose(head, PRESS.point + read * PRESS.direction, atol=1e-15)
    assert dent(samples[0].initial.points, PRESS, library.cfg.probe_radius)[1] == pytest.approx(0.0, abs=1e-4)


def test_force_for_depth_passes_through_the_taught_pairs_and_is_clipped_beyond_the_margin(taught):
    library = taught[0]
    depths = [e.depths[0] for e in library.entries]
    for depth, (_, force) in zip(depths, TAUGHT):
        assert library.force_for_depth(depth) == pytest.approx(force, abs=1e-12)
    between = [library.force_for_depth(d) for d in np.linspace(depths[0], depths[-1], 101)]
    assert np.all(np.diff(between) >= 0)
    # beyond the deepest: the last segment's slope, then the margin (15% beyond the taught magnitudes)
    slope = (1.4 - 1.2) / (depths[2] - depths[1])
    assert library.force_for_depth(depths[2] + 2e-4) == pytest.approx(1.4 + slope * 2e-4, abs=1e-12)
    assert library.force_for_depth(0.05) == pytest.approx(1.4 * 1.15, abs=1e-12)
    assert library.force_for_depth(-0.05) == pytest.approx(1.0 * 0.85, abs=1e-12)


def check_planned(planned: list[Force], expected: Force, magnitude_n: float, angle_deg_max: float,
                  point_m: float) -> None:
    assert len(planned) == 1
    force = planned[0]
    errors = (abs(force.magnitude - expected.magnitude), angle_deg(force.direction, expected.direction),
              float(np.linalg.norm(force.point - expected.point)))
    assert errors[0] <= magnitude_n and errors[1] <= angle_deg_max and errors[2] <= point_m, (
        f"|df| {errors[0]:.3f} N, angle {errors[1]:.2f} deg, |dp| {1e3 * errors[2]:.2f} mm")


@pytest.mark.parametrize("k", range(len(TAUGHT)))
def test_a_desired_shape_equal_to_a_taught_one_gives_back_the_taught_force(taught, k):
    library, samples, initial = taught
    check_planned(library.plan(initial, samples[k].final.points), samples[k].forces[0], 0.02, 2.0, 0.002)


@pytest.mark.parametrize("k", range(len(TAUGHT)))
def test_with_the_non_rigid_point_shift_a_taught_shape_still_gives_back_its_force(taught, k):
    _, samples, initial = taught
    library = TeachLibrary(TeachLibraryConfig(yaw_starts=6, shift_point=True))
    library.teach(samples)
    check_planned(library.plan(initial, samples[k].final.points), samples[k].forces[0], 0.02, 2.0, 0.002)


def test_a_taught_dent_rotated_about_the_axis_gives_the_rotated_force(taught):
    library, _, initial = taught
    turn = yaw_rotation(np.radians(120.0))
    desired = dented(initial, TAUGHT[1][0]) @ turn.T
    expected = Force(turn @ PRESS.point, turn @ PRESS.direction, TAUGHT[1][1])
    check_planned(library.plan(initial, desired), expected, 0.1, 10.0, np.inf)


@pytest.mark.parametrize("azimuth_deg", [-143.0, 7.0, 61.0])
def test_dent_azimuth_finds_a_dent_between_sector_centres(azimuth_deg):
    initial = disc_cloud(np.random.default_rng(SEED))
    turn = yaw_rotation(np.radians(azimuth_deg))
    found = dent_azimuth(dented(initial, 0.003) @ turn.T, initial, 0.0005)
    assert abs(np.degrees(found) - azimuth_deg) < 3.0  # the sectors are 10 degrees wide


def test_a_dent_where_the_side_is_unseen_is_found_on_the_top_edge():
    rng = np.random.default_rng(SEED)
    turn = yaw_rotation(np.radians(35.0))
    initial = disc_cloud(rng) @ turn.T
    shape = dented(disc_cloud(rng), 0.004)
    top = np.isclose(shape[:, 2], HEIGHT)
    shape = shape[~(top & (np.linalg.norm(shape[:, :2], axis=1) > RADIUS - 0.004) & (np.abs(shape[:, 1]) < 0.008))]
    shape = shape @ turn.T  # a dent at 35 degrees that reaches the top's edge (4 mm in there)
    def blind(cloud):  # the cameras see no side between 10 and 60 degrees
        azimuth = np.degrees(np.arctan2(cloud[:, 1], cloud[:, 0]))
        return cloud[~((cloud[:, 2] < HEIGHT) & (azimuth > 10.0) & (azimuth < 60.0))]
    initial, shape = blind(initial), blind(shape)
    assert dent_azimuth(shape, initial, 0.0005) is None  # the side shows no dent
    assert abs(np.degrees(dent_azimuth(shape, initial, 0.0005, 0.002)) - 35.0) < 6.0
    assert dent_azimuth(initial, initial, 0.0005, 0.002) is None  # and nothing where there is none


def test_turn_dent_onto_turns_a_registration_off_in_yaw_so_the_dent_lies_where_wanted():
    initial = disc_cloud(np.random.default_rng(SEED))
    final = dented(initial, 0.003)  # its dent at azimuth 0
    off = Similarity(1.0, yaw_rotation(np.radians(25.0)), np.array([0.002, -0.001, 0.0]))  # a fit 25 degrees off
    turned = turn_dent_onto(off, final, initial, np.radians(-40.0), 0.0005)
    assert abs(np.degrees(dent_azimuth(turned(final), initial, 0.0005)) + 40.0) < 3.0
    np.testing.assert_allclose(turned.rotation, yaw_rotation(np.radians(-40.0)), atol=0.05)  # a pure yaw, 65 back
    np.testing.assert_allclose(turned(final).mean(axis=0), off(final).mean(axis=0), atol=1e-12)  # about its centroid
    assert turn_dent_onto(off, initial, initial, 1.0, 0.0005) is off  # no dent to turn by: unchanged


def test_a_desired_shape_equal_to_a_taught_sequence_gives_back_each_of_its_forces_in_order():
    """Two taught sequences of two presses (azimuths 0 and 180), one side dented as by 1.0 N and the other as by
    1.4 N (TAUGHT), the sides swapped between them: each one's shape gives back its own presses, in its order."""
    initial = disc_cloud(np.random.default_rng(SEED))
    turn = yaw_rotation(np.pi)
    lines = (PRESS, Force(turn @ PRESS.point, turn @ PRESS.direction, 1.0))
    (shallow, weak), (deep, strong) = TAUGHT[0], TAUGHT[2]

    def both(depth0: float, depth180: float) -> np.ndarray:
        return dented(dented(initial, depth0) @ turn.T, depth180) @ turn.T

    samples = [TeachSample(tuple(Force(line.point, line.direction, f) for line, f in zip(lines, forces)),
                           PointCloud(initial), PointCloud(both(*depths)))
               for depths, forces in (((shallow, deep), (weak, strong)), ((deep, shallow), (strong, weak)))]
    library = TeachLibrary(TeachLibraryConfig(fixture=True))
    library.teach(samples)
    for sample in samples:
        planned = library.plan(initial, sample.final.points)
        assert len(planned) == 2 and len(library.last.depths) == 2
        for force, taught in zip(planned, sample.forces):
            check_planned([force], taught, 0.02, 2.0, 0.002)


def test_with_depth_read_on_the_desired_a_dent_between_two_taught_ones_gets_the_force_between():
    """Taught both sides at 1 and at 3 mm (1.0 and 1.4 N); desired 2 mm on one side and 3 mm on the other: the
    depths read on the desired cloud give 1.2 N (the taught curve, linear between) and 1.4 N."""
    initial = disc_cloud(np.random.default_rng(SEED))
    turn = yaw_rotation(np.pi)
    lines = (PRESS, Force(turn @ PRESS.point, turn @ PRESS.direction, 1.0))

    def both(depth0: float, depth180: float) -> np.ndarray:
        return dented(dented(initial, depth0) @ turn.T, depth180) @ turn.T

    samples = [TeachSample(tuple(Force(line.point, line.direction, f) for line in lines), PointCloud(initial),
                           PointCloud(both(depth, depth))) for depth, f in (TAUGHT[0], TAUGHT[2])]
    library = TeachLibrary(TeachLibraryConfig(fixture=True, depth_from="desired"))
    library.teach(samples)
    planned = library.plan(initial, both(TAUGHT[1][0], TAUGHT[2][0]))
    assert [f.magnitude for f in planned] == pytest.approx([TAUGHT[1][1], TAUGHT[2][1]], abs=0.03)
    assert np.array_equal(library.last.rigid.rotation, np.eye(3)) and not library.last.rigid.translation.any()


def test_nearest_variance_of_a_shifted_sparse_grid_is_its_shift_squared_over_three():
    grid = grid_points(5, 0.01)  # 1 cm apart, so each point's nearest is its own shifted copy
    assert nearest_variance(grid, grid + [0.003, 0.0, 0.0]) == pytest.approx(0.003 ** 2 / 3, rel=1e-12)
    assert nearest_variance(grid, grid) == 1e-8  # the floor CPD needs


def test_a_dent_hidden_behind_a_mould_is_read_beside_the_line_on_the_top_face():
    """A top face whose rim at azimuth 0 was flattened 3 mm in; a press from 9 mm outside it (a plate's outer
    face) below the top: the line's own points are hidden, the band beside it reads 9 + 3 mm."""
    rng = np.random.default_rng(SEED)
    r, a = RADIUS * np.sqrt(rng.uniform(0.0, 1.0, 6000)), rng.uniform(-np.pi, np.pi, 6000)
    top = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(6000, HEIGHT)])
    top = top[top[:, 0] < RADIUS - 0.003]
    force = Force(np.array([RADIUS + 0.009, 0.0, HEIGHT / 2]), np.array([-1.0, 0.0, 0.0]), 1.0)
    assert dent(top, force, 0.004) == (pytest.approx(force.point), 0.0)  # nothing on the line
    head, depth = dent(top, force, 0.004, band=(0.0, 1.0))
    assert depth == pytest.approx(0.012, abs=5e-4)
    np.testing.assert_allclose(head, force.point + depth * force.direction, atol=1e-15)


def taught_presses(pairs, cfg: TeachLibraryConfig | None = None) -> tuple[TeachLibrary, np.ndarray]:
    """A library taught one press at azimuth 0 per (dent depth m, force N) of ``pairs`` on one disc (pairs of one
    depth share a final cloud, so read one depth); the depths read (P,) m."""
    initial = disc_cloud(np.random.default_rng(SEED))
    finals = {depth: PointCloud(dented(initial, depth)) for depth, _ in pairs}
    library = TeachLibrary(cfg or TeachLibraryConfig(yaw_starts=6))
    library.teach([TeachSample((Force(PRESS.point, PRESS.direction, f),), PointCloud(initial), finals[depth])
                   for depth, f in pairs])
    return library, np.array([e.depths[0] for e in library.entries])


@pytest.mark.parametrize("pairs, merged", [(((0.001, 1.0), (0.001, 1.2), (0.003, 1.4)), (1.1, 1.4)),
                                           (((0.001, 1.0), (0.003, 1.2), (0.003, 1.4)), (1.0, 1.3))])
def test_presses_taught_at_one_depth_are_one_point_of_the_force_depth_curve_at_their_mean(pairs, merged):
    library, read = taught_presses(pairs)
    (shallow, deep), (weak, strong) = np.unique(read), merged
    slope = (strong - weak) / (deep - shallow)  # 150 N/m: the two distinct depths' segment, not a 1e-9 m one
    assert library.force_for_depth(shallow) == pytest.approx(weak, abs=1e-12)
    assert library.force_for_depth(deep) == pytest.approx(strong, abs=1e-12)
    assert library.force_for_depth(0.5 * (shallow + deep)) == pytest.approx(0.5 * (weak + strong), abs=1e-12)
    assert library.force_for_depth(shallow - 2e-4) == pytest.approx(weak - slope * 2e-4, abs=1e-12)
    assert library.force_for_depth(deep + 2e-4) == pytest.approx(strong + slope * 2e-4, abs=1e-12)


def test_a_single_taught_depth_gives_the_mean_force_in_proportion_to_the_depth():
    library, read = taught_presses(((0.002, 1.0), (0.002, 1.2), (0.002, 1.4)))
    assert library.force_for_depth(read[0]) == pytest.approx(1.2, abs=1e-12)
    assert library.force_for_depth(1.1 * read[0]) == pytest.approx(1.32, abs=1e-12)
    assert library.force_for_depth(0.0) == pytest.approx(0.85, abs=1e-12)  # the margin below the weakest


@pytest.mark.parametrize("margin", [1.0, 2.0, -0.1, np.nan])
def test_a_force_margin_that_would_allow_no_force_or_a_pull_is_refused(margin):
    with pytest.raises(BadInput, match="force_margin"):
        TeachLibraryConfig(force_margin=margin)


def test_the_widest_force_margin_keeps_a_transferred_force_positive():
    library, _ = taught_presses(TAUGHT, TeachLibraryConfig(yaw_starts=6, force_margin=0.99))
    assert library.force_for_depth(-0.01) == pytest.approx(0.01, abs=1e-12)  # 1 % of the weakest taught, 1.0 N


@pytest.mark.parametrize("depth", [np.nan, np.inf, "a", None, True])
def test_force_for_depth_refuses_a_depth_that_is_not_a_finite_number(taught, depth):
    with pytest.raises(BadInput, match="depth"):
        taught[0].force_for_depth(depth)


def half_rim_samples() -> tuple[np.ndarray, list[TeachSample]]:
    """The disc and two taught presses whose final clouds show one half of the disc each: x > 0 dented 1 mm at
    azimuth 0 by 1.0 N, x < 0 dented 2 mm at azimuth 180 by 1.4 N (no 10 degree rim sector in common)."""
    initial, turn = disc_cloud(np.random.default_rng(SEED)), yaw_rotation(np.pi)
    east, west = dented(initial, 0.001), dented(initial, 0.002) @ turn.T
    forces = (Force(PRESS.point, PRESS.direction, 1.0), Force(turn @ PRESS.point, turn @ PRESS.direction, 1.4))
    return initial, [TeachSample((force,), PointCloud(initial), PointCloud(final[sign * final[:, 0] > 0]))
                     for force, final, sign in zip(forces, (east, west), (1, -1))]


def test_an_entry_whose_rim_shares_no_sector_with_the_desired_is_never_chosen():
    initial, samples = half_rim_samples()
    library = TeachLibrary(TeachLibraryConfig(fixture=True))
    library.teach(samples)
    planned = library.plan(initial, samples[1].final.points)
    assert library.last.chosen == 1 and library.last.scores[0] == np.inf and np.isfinite(library.last.scores[1])
    check_planned(planned, samples[1].forces[0], 0.02, 2.0, 0.002)
    alone = TeachLibrary(TeachLibraryConfig(fixture=True))
    alone.teach(samples[:1])  # its only entry shows the other half
    with pytest.raises(PlanFailed, match="no taught entry can be scored"):
        alone.plan(initial, samples[1].final.points)
    assert alone.last is None


def few_points(sample: TeachSample, name: str, n: int) -> TeachSample:
    """``sample`` with its ``name`` cloud cut to its first ``n`` points."""
    return replace(sample, **{name: PointCloud(getattr(sample, name).points[:n])})


@pytest.mark.parametrize("make, words", [
    (lambda s: s[0], "a non-empty list of TeachSample, got TeachSample"),
    (lambda s: [], "a non-empty list"),
    (lambda s: [s[0], (1, 2, 3)], "TeachSamples, got tuple"),
    (lambda s: [s[0], TeachSample(s[0].forces, None, None)], "sample 1's initial must be a PointCloud"),
    (lambda s: [s[0], few_points(s[1], "final", 0)], "sample 1's final cloud.*0 points, need at least 100"),
    (lambda s: [few_points(s[0], "initial", 3)], "sample 0's initial cloud.*3 points, need at least 100"),
    (lambda s: [few_points(s[0], "final", 99)], "sample 0's final cloud.*99 points, need at least 100"),
])
def test_teaching_anything_but_samples_of_clouds_plan_can_register_is_refused_and_keeps_the_library(taught, make,
                                                                                                   words):
    library, samples, _ = taught
    entries = library.entries
    with pytest.raises(BadInput, match=words):
        library.teach(make(samples))
    assert library.entries is entries


@pytest.mark.parametrize("which, n", [("initial", 5), ("desired", 5), ("desired", 0), ("initial", 99)])
def test_plan_refuses_a_cloud_too_small_to_register_and_keeps_its_last_plan(taught, which, n):
    library, samples, initial = taught
    clouds, last = {"initial": initial, "desired": samples[0].final.points}, library.last
    clouds[which] = clouds[which][:n]
    with pytest.raises(BadInput, match=f"{which} cloud.*{n} points, need at least 100"):
        library.plan(clouds["initial"], clouds["desired"])
    assert library.last is last


# --- 8. the teach library file ---------------------------------------------------------------------------------

def camera_view(rng: np.random.Generator, width: int, height: int, stamp: float) -> Frame:
    """A small random depth image (one pixel without a return) with a segmentation, from a posed camera."""
    depth = rng.uniform(0.3, 0.8, (height, width))
    depth[0, 0] = np.nan
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3)
    return Frame(depth=depth, intrinsics=CameraIntrinsics.from_fovy(width, height, 50.0), T_world_cam=pose,
                 stamp=stamp, segmentation=rng.integers(0, 3, (height, width)))


def two_view_frame(rng: np.random.Generator, stamp: float) -> Frame:
    return replace(camera_view(rng, 8, 6, stamp), views=(camera_view(rng, 5, 4, stamp),))


def assert_same_frame(a: Frame, b: Frame) -> None:
    assert len(a.all_views) == len(b.all_views) == 2
    for x, y in zip(a.all_views, b.all_views):
        np.testing.assert_array_equal(x.depth, y.depth)  # NaN where NaN
        np.testing.assert_array_equal(x.segmentation, y.segmentation)
        np.testing.assert_array_equal(x.T_world_cam, y.T_world_cam)
        assert x.intrinsics == y.intrinsics and x.stamp == y.stamp


@pytest.fixture
def library_file(tmp_path) -> tuple:
    rng = np.random.default_rng(SEED)
    records = [TeachRecord(tuple(Force(rng.normal(size=3), rng.normal(size=3), f) for f in forces),
                           two_view_frame(rng, 1.0 + k), two_view_frame(rng, 2.0 + k))
               for k, forces in enumerate(((0.75,), (1.5, 2.5, 0.5)))]  # a single press and a sequence
    config = {"object": "dough", "forces": [0.75, 1.5]}
    key = library_key(config)
    path = save_library(tmp_path / "teach" / "library.h5", records, task="dough", key=key, config=config)
    return path, records, key


def test_the_teach_library_file_restores_forces_and_every_view_exactly(library_file):
    path, records, key = library_file
    loaded = load_library(path, key)
    assert len(loaded) == len(records)
    for got, want in zip(loaded, records):
        assert len(got.forces) == len(want.forces)
        for a, b in zip(got.forces, want.forces):
            np.testing.assert_array_equal(a.point, b.point)
            np.testing.assert_array_equal(a.direction, b.direction)
            assert a.magnitude == b.magnitude
        assert_same_frame(got.initial, want.initial)
        assert_same_frame(got.final, want.final)
    assert library_key({"forces": [0.75, 1.5], "object": "dough"}) == key != library_key({"object": "dough"})


@pytest.mark.parametrize("empty, config, words", [(True, {"object": "dough"}, "no records"),
                                                   (False, {"object": object()}, "JSON-serialisable"),
                                                   (False, {"forces": {0.75, 1.5}}, "JSON-serialisable")])
def test_a_teach_library_load_would_refuse_or_json_cannot_hold_is_refused_unwritten(library_file, tmp_path, empty,
                                                                                     config, words):
    _, records, key = library_file
    path = tmp_path / "refused" / "library.h5"
    with pytest.raises(BadInput, match=words):
        save_library(path, [] if empty else records, task="dough", key=key, config=config)
    assert not path.parent.exists()


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def random_bytes(path):
    path.write_bytes(np.random.default_rng(SEED).bytes(4096))


def foreign_format(path):
    with h5py.File(path, "a") as f:
        f.attrs["format"] = "someone-elses-library"


def missing(path):
    path.unlink()


def single_force_format(path):
    with h5py.File(path, "a") as f:
        f.attrs["format_version"] = 1  # the format before press sequences


@pytest.mark.parametrize("spoil, wrong_key", [(truncate, False), (random_bytes, False), (foreign_format, False),
                                              (missing, False), (single_force_format, False), (None, True)])
def test_a_spoilt_or_foreign_teach_library_is_a_corrupt_file_naming_its_path(library_file, spoil, wrong_key):
    path, _, key = library_file
    if spoil is not None:
        spoil(path)
    with pytest.raises(CorruptFile, match=re.escape(str(path))):
        load_library(path, "0123456789abcdef" if wrong_key else key)


# --- 9. the press executor on a scripted hand ------------------------------------------------------------------

def run_press(force: Force | list[Force], centre: np.ndarray, top: float, cfg: PressConfig, dt: float = 0.01,
              force_rate: float = np.inf):
    """Run a PressExecutor (one force or a sequence) on a hand whose TCP integrates its velocity and whose fingers
    measure, each tick, the setpoint of the tick before (in contact, a perfect force loop), reached at most
    ``force_rate`` N/s from the force before (a robot lowering a setpoint at its own rate); the executor, (phase,
    q, u) per tick and the final q."""
    executor = PressExecutor(cfg)
    executor.start(force if isinstance(force, list) else [force], centre, top)
    q, ticks = np.array([0.15, -0.1, top + 0.01, 0.3, 0.0, 0.0, 0.0]), []
    for _ in range(20000):
        if executor.done:
            break
        phase = executor.phase
        u = executor(q, dt)
        ticks.append((phase, q.copy(), u))
        step = force_rate * dt
        q = np.concatenate([q[:4] + u[:4] * dt, np.clip(u[4:], q[4:] - step, q[4:] + step)])
    return executor, ticks, q


def test_the_press_executor_runs_its_phases_in_order_and_ramps_finger_3_to_the_force():
    cfg, dt, top = PressConfig(), 0.01, 0.03
    centre = np.array([0.01, -0.02, 0.015])
    force = Force(np.array([0.06, 0.01, 0.015]), np.array([-0.8, -0.3, -0.1]), 1.3)
    executor, ticks, q = run_press(force, centre, top, cfg, dt)
    assert executor.done and executor.timeouts == []
    assert [phase for _, phase, _ in executor.log] == ["lift", "travel", "descend", "close", "press", "open",
                                                      "lift", "done"]
    pose = press_pose(force, centre)
    pressing = [(q_, u) for phase, q_, u in ticks if phase == "press"]
    assert pressing and all(np.all(np.abs(q_[:4] - pose) < cfg.position_tolerance) for q_, _ in pressing)
    finger3 = np.array([u[6] for phase, _, u in ticks if phase in ("close", "press")])
    assert np.all(np.abs(np.diff(finger3)) <= cfg.force_rate * dt * (1 + 1e-12))
    last_setpoints = pressing[-1][1][4:]
    assert finger3.max() == force.magnitude and last_setpoints.tolist() == [cfg.support_force] * 2 + [1.3]
    assert q[2] == pytest.approx(top + cfg.park, abs=cfg.position_tolerance)  # parked out of view
    assert all(np.array_equal(executor(q, dt), np.zeros(7)) for _ in range(3))


def test_presses_along_one_side_slide_there_at_the_press_height_and_others_lift_first():
    cfg, top, centre = PressConfig(open_s=0.6), 0.03, np.zeros(3)
    side = [Force(np.array([0.06, y, 0.015]), np.array([-1.0, 0.0, 0.0]), 6.0) for y in (-0.01, 0.01)]
    other = Force(np.array([0.0, 0.06, 0.015]), np.array([0.0, -1.0, 0.0]), 6.0)
    executor, ticks, _ = run_press([*side, other], centre, top, cfg, force_rate=5.0)
    assert executor.done and executor.timeouts == []
    press = ["close", "press", "open"]
    assert [phase for _, phase, _ in executor.log] == ["lift", "travel", "descend", *press, "descend", *press,
                                                      "lift", "travel", "descend", *press, "lift", "done"]
    phases = [phase for phase, _, _ in ticks]
    first_open, second_close = phases.index("open"), phases.index("close", phases.index("open"))
    slide = ticks[first_open:second_close]
    assert all(abs(q_[2] - 0.015) < cfg.position_tolerance for _, q_, _ in slide)  # along the side, not lifted
    moving = [q_ for _, q_, u in slide if np.any(u[:4] != 0)]
    assert moving and all(np.all(q_[4:] < cfg.support_force) for q_ in moving)  # only once the fingers let go
    assert phases.count("open") * 0.01 >= 3 * 6.0 / 5.0 - 1e-9  # each open waited the 1.2 s 6 N takes to fall


def contact_log(pushes: list[tuple[float, float, float]], dt: float = 0.01) -> list:
    """A hand's contact log of 10 s: finger 3 pushing (along -x, at x = 0.05) with each (start s, end s, force N)."""
    log = []
    for t in np.arange(0.0, 10.0, dt):
        f = sum(force for start, end, force in pushes if start <= t < end)
        vectors = np.zeros((3, 3))
        vectors[2, 0] = -f
        log.append((float(t), vectors, np.array([[-0.05, 0.01, 0.02], [-0.05, -0.01, 0.02], [0.05, 0.0, 0.02]])))
    return log


def test_pushes_less_than_merge_s_apart_are_one_press_at_their_peak():
    from shapeservo.tasks.dough import MERGE_S, applied_presses

    bounce = [(1.0, 2.0, 5.0), (2.0 + 0.5 * MERGE_S, 2.5 + 0.5 * MERGE_S, 2.0)]  # a plate springing after the finger
    (force, support), = applied_presses(contact_log(bounce))
    assert force.magnitude == 5.0 and np.allclose(force.direction, [-1.0, 0.0, 0.0]) and support.shape == (2, 3)
    apart = [(1.0, 2.0, 5.0), (2.0 + 2 * MERGE_S, 3.0 + 2 * MERGE_S, 3.0)]
    assert [f.magnitude for f, _ in applied_presses(contact_log(apart))] == [5.0, 3.0]
    assert applied_presses(contact_log([(1.0, 2.0, 0.5)])) == []  # contact, no press
    assert applied_presses([]) == []


def test_a_teach_record_needs_a_sequence_of_forces():
    frame = two_view_frame(np.random.default_rng(SEED), 1.0)
    with pytest.raises(BadInput, match="forces"):
        TeachRecord((), frame, frame)
    with pytest.raises(BadInput, match="forces"):
        TeachRecord(PRESS, frame, frame)  # a bare Force, not a sequence
    assert TeachRecord([PRESS], frame, frame).forces == (PRESS,)


def test_press_pose_is_on_the_force_line_nearest_the_centre_turned_to_close_along_it():
    a = 0.7
    along, across = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    tcp = np.array([0.01, -0.02])
    point = np.array([*(tcp - 0.04 * along), 0.02])  # 4 cm behind the TCP on the line
    centre = np.array([*(tcp + 0.03 * across), 0.015])  # 3 cm to the side of it
    pose = press_pose(Force(point, np.array([*along, -0.2]), 1.0), centre)  # tilted: its horizontal part counts
    np.testing.assert_allclose(pose, [tcp[0], tcp[1], 0.02, a - np.pi], atol=1e-12)


@pytest.mark.parametrize("direction", [[0.0, 0.0, -1.0], [1e-9, 0.0, 1.0]])
def test_press_pose_refuses_a_vertical_force(direction):
    with pytest.raises(BadInput, match="horizontal"):
        press_pose(Force(np.zeros(3), np.array(direction), 1.0), np.zeros(3))


# --- 10. the unordered cloud's error ---------------------------------------------------------------------------

def test_an_unordered_feature_error_is_the_chamfer_distance_per_tick():
    goal = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]])
    ticks = [goal + [0.001, 0.0, 0.0], goal[[2, 0, 1]]]  # shifted 1 mm; the same set in another order
    log = EpisodeLog(t=np.array([0.0, 0.1]), s=np.array([s.ravel() for s in ticks]), s_goal=goal.ravel(),
                     q=np.zeros((2, 2)), u=np.zeros((2, 2)), gt_error=np.full(2, np.nan), latency_ms={},
                     feature_point_dim=3, feature_unit="m", feature_ordered=False)
    np.testing.assert_allclose(log.feature_error, [chamfer_distance(s, goal) for s in ticks], atol=0)
    np.testing.assert_allclose(log.feature_error, [0.001, 0.0], atol=1e-15)
    metrics = episode_metrics(log, dt=0.1)
    assert metrics["feature_error"] == "feature_chamfer_m"
    assert metrics["initial_feature_chamfer_m"] == pytest.approx(0.001, abs=1e-15)
    assert "steady_state_total_point_error_m" not in metrics  # no per-point error of a set


# --- 11. the cloud as the feature ------------------------------------------------------------------------------

def cloud_feature(cloud: np.ndarray | None, points: int) -> np.ndarray:
    return CloudPointsFeature(CloudPointsConfig(points=points))(
        Percept(frame=None, cloud=None if cloud is None else PointCloud(cloud)))


def test_the_cloud_feature_stacks_a_deterministic_farthest_point_subset():
    rng = np.random.default_rng(SEED)
    cloud = rng.normal(size=(300, 3))
    s = cloud_feature(cloud, 16)
    assert s.shape == (48,) == (CloudPointsFeature(CloudPointsConfig(points=16)).dim,)
    rows = s.reshape(16, 3)
    assert all(np.any(np.all(cloud == row, axis=1)) for row in rows) and len(np.unique(rows, axis=0)) == 16
    np.testing.assert_array_equal(cloud_feature(cloud, 16), s)
    # a cube's 8 corners lie farther from each other than from its centre: they are the subset
    corners = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
    chosen = cloud_feature(np.vstack([[0.5, 0.5, 0.5], corners]), 8).reshape(8, 3)
    np.testing.assert_array_equal(np.unique(chosen, axis=0), corners)


@pytest.mark.parametrize("cloud", [None, np.zeros((15, 3)), np.repeat(np.eye(3) * 0.1, 10, axis=0)])
def test_the_cloud_feature_refuses_too_few_points(cloud):
    with pytest.raises(BadInput):
        cloud_feature(cloud, 16)


# --- 12. the controller's failures end the episode; a skipped tick holds the hand's forces ------------------------

@pytest.mark.parametrize("z, lowest, expected", [(0.015, 0.02, 0.025), (0.03, 0.02, 0.03), (0.05, 0.02, 0.04),
                                                 (-0.01, 0.0, 0.005), (0.01, 0.1, 0.04)])
def test_a_planned_press_is_kept_between_the_lowest_height_and_the_clouds_top(z, lowest, expected):
    cloud = np.array([[0.0, 0.0, 0.005], [0.01, 0.0, 0.04], [0.0, 0.01, 0.02]])  # bottom 5 mm, top 40 mm
    force = within_height(Force(np.array([0.05, 0.0, z]), np.array([-1.0, 0.0, 0.0]), 2.0), cloud, lowest)
    np.testing.assert_allclose(force.point, [0.05, 0.0, expected], atol=1e-15)
    np.testing.assert_array_equal(force.direction, [-1.0, 0.0, 0.0])
    assert force.magnitude == 2.0


def test_teach_transfer_without_a_plan_fails_loudly_instead_of_commanding_zero():
    cloud = np.random.default_rng(SEED).normal(size=(50, 3)) * 0.02
    for model in (BroydenJacobian(), TeachLibrary()):  # no plan at all; nothing taught
        controller = TeachTransfer()
        controller.reset(cloud.ravel(), cloud.ravel(), 0.0)
        with pytest.raises(PlanFailed):
            controller(cloud.ravel(), np.zeros(7), 0.0, model)


class FixedPlan:
    """A model whose plan is ``forces``, whatever the clouds."""

    def __init__(self, forces: list[Force]) -> None:
        self.forces = forces

    def plan(self, initial: np.ndarray, desired: np.ndarray) -> list[Force]:
        return list(self.forces)


def test_a_plan_the_hand_cannot_press_fails_every_tick_instead_of_idling_and_keeps_no_forces():
    cloud = np.random.default_rng(SEED).normal(size=(50, 3)) * 0.02
    controller = TeachTransfer()
    controller.reset(cloud.ravel(), cloud.ravel(), 0.0)
    vertical = Force(np.zeros(3), np.array([0.0, 0.0, -1.0]), 1.0)  # the fingers close horizontally
    for t in (0.0, 0.1):  # the next tick too: not a zero command from a plan kept but never started
        with pytest.raises(PlanFailed, match="cannot be pressed.*no horizontal part"):
            controller(cloud.ravel(), np.zeros(7), t, FixedPlan([PRESS, vertical]))
        assert controller.forces is None
    u = controller(cloud.ravel(), np.zeros(7), 0.2, FixedPlan([PRESS]))
    assert len(controller.forces) == 1 and u[2] > 0  # a plan it can press starts: the hand lifts first


def test_the_hold_command_keeps_force_setpoints_within_their_limit():
    np.testing.assert_array_equal(FORCE_SPACE.hold(np.array([0.1, 0.2, 0.3, 0.4, 2.0, 12.0, np.nan])),
                                  [0.0, 0.0, 0.0, 0.0, 2.0, FORCE_LIMIT, 0.0])
    np.testing.assert_array_equal(FORCE_SPACE.hold(None), np.zeros(7))


# --- 10. dough-square-v0's configuration -----------------------------------------------------------------------

@pytest.mark.parametrize("override, words", [
    ("pose.yaw_deg=30", "where it was taught"), ("offsets=[0.031]", "must meet the plates"),
    ("mould.half_length=0.06", "meet at the corners"), ("teach.azimuths_deg=[0, 0]", "distinct sides"),
    ("teach.azimuths_deg=[0, 45]", "multiples of 90"), ("teach.heights=[0.1]", "misses the plates"),
    ("success.max_time_s=100", "16 presses need"), ("press.force_rate=8", "hand.force_rate")])
def test_dough_square_refuses_a_mould_its_presses_cannot_work_in(override, words):
    from shapeservo.builder import Method, resolve

    with pytest.raises(BadInput, match=words):
        resolve("dough-square-v0", Method(), 0, (override,))


def test_dough_square_presses_every_side_at_every_offset_through_its_plate():
    from shapeservo.builder import Method, resolve
    from shapeservo.tasks.dough_square import goal_magnitudes, side_presses

    cfg = resolve("dough-square-v0", Method(), 0, ()).configs["task"]
    forces = side_presses(cfg, [4.0, 5.0, 6.0, 7.0])
    assert len(forces) == 16 and [f.magnitude for f in forces[::4]] == [4.0, 5.0, 6.0, 7.0]
    outer = cfg.mould.outer(cfg.dough.radius)
    for k, force in enumerate(forces):
        side, offset = divmod(k, 4)
        normal = yaw_rotation(np.pi / 2 * side) @ np.array([1.0, 0.0, 0.0])
        np.testing.assert_allclose(force.direction, -normal, atol=1e-12)
        np.testing.assert_allclose(force.point @ normal, outer, atol=1e-12)  # on the plate's outer face
        np.testing.assert_allclose(force.point[2], 0.5 * cfg.dough.height, atol=1e-12)
        along = np.cross([0.0, 0.0, 1.0], normal)
        np.testing.assert_allclose(force.point @ along, cfg.offsets[offset], atol=1e-12)
    magnitudes = set(goal_magnitudes(cfg, np.random.default_rng(SEED)))
    assert len(magnitudes) == 4 and all(4.5 <= m <= 7.5 and min(abs(m - t) for t in (4, 6, 8)) >= 0.5
                                        for m in magnitudes)
