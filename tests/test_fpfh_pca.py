"""fpfh-pca (000 IV): the extended FPFH on hand-computed pairs, its invariances and sums, the PCA
step on a low-rank set, bad input, and the feature end to end on synthetic bent sheets."""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from scipy.spatial.transform import Rotation

from shapeservo.cloud_ops import estimate_normals
from shapeservo.errors import BadInput, NotFitted, ShapeServoError
from shapeservo.features.fpfh_pca import FpfhPcaConfig, FpfhPcaFeature, _histograms, extended_fpfh, fit_pca
from shapeservo.types import CameraIntrinsics, Frame, ObjectInfo, Percept, PointCloud
from tests.conftest import benchmark_module
from tests.fuzz_strategies import cloud_points, poses

C30 = np.sqrt(0.75)  # cos 30 deg; sin 30 deg = 0.5 exactly


def loop_extended_fpfh() -> Any:
    """The plain per-point loop of the same definition that benchmarks/fpfh_speed.py times ours against."""
    return benchmark_module("fpfh_speed").loop_extended_fpfh


def percept_of(points: np.ndarray, camera_position: Any = (0.0, 0.0, 0.0)) -> Percept:
    T = np.eye(4)
    T[:3, 3] = camera_position
    frame = Frame(depth=np.zeros((4, 4)), intrinsics=CameraIntrinsics.from_fovy(4, 4, 45.0), T_world_cam=T)
    return Percept(frame=frame, cloud=PointCloud(points))


def bent_sheet(bend: float, rng: np.random.Generator, n: tuple[int, int] = (30, 20)) -> np.ndarray:
    """A 0.3 x 0.2 m sheet at z = 0.8 m bent along x into z = 0.8 + bend x^2, jittered 1 mm."""
    x, y = np.meshgrid(np.linspace(-0.15, 0.15, n[0]), np.linspace(-0.1, 0.1, n[1]))
    pts = np.stack([x.ravel(), y.ravel(), 0.8 + bend * x.ravel() ** 2], axis=1)
    return pts + rng.uniform(-1e-3, 1e-3, pts.shape)


def random_cloud(rng: np.random.Generator, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Points in a 20 cm box and unit normals leaning towards +z (their mean cannot cancel)."""
    normals = rng.normal(size=(n, 3)) + [0.0, 0.0, 1.5]
    return rng.uniform(-0.1, 0.1, (n, 3)), normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_two_points_land_in_the_bins_computed_by_hand():
    """a = (1,0,0), b = (-1,0,0) and a third point m at the origin, so that the centroid is m (which
    is skipped: it coincides with the centroid) and the normals' mean points along z.

    a, n_a = (sin 30, 0, cos 30): |n_c . d| = 0 < |n_a . d| = 0.5, so source and target swap:
    u = n_a, t = n_c = z, d = (-1,0,0); v = d x u / |.| = (0,1,0), w = u x v = (-cos 30, 0, 0.5);
    theta = atan2(w . z, u . z) = atan2(0.5, cos 30) = pi/6, alpha = v . z = 0, phi = -0.5.
    b, n_b = (0, sin 30, cos 30): both cosines are 0, no swap: u = z, t = n_b, d = (-1,0,0);
    v = (0,1,0), w = (-1,0,0); theta = atan2(0, cos 30) = 0, alpha = v . n_b = 0.5, phi = 0.
    Bins of 45: theta floor(45 (theta + pi) / 2pi): 26 (a), 22 (b); alpha and phi
    floor(45 (x + 1) / 2): alpha 22 (a), 33 (b); phi 11 (a), 22 (b). Each adds 100 / (N - 1) = 50."""
    points = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    normals = np.array([[0.5, 0.0, C30], [0.0, 0.5, C30], [-0.5, -0.5, np.sqrt(0.5)]])
    h = extended_fpfh(points, normals, bins=45).reshape(3, 45)
    expected = np.zeros((3, 45))
    for part, (bin_a, bin_b) in enumerate([(26, 22), (22, 33), (11, 22)]):
        expected[part, bin_a] += 50.0
        expected[part, bin_b] += 50.0
    np.testing.assert_array_equal(h, expected)


def test_points_on_the_centroids_normal_line_are_skipped_and_the_sums_count_the_rest():
    """(0,0,+-1) lie on the line through the centroid along n_c = z, their d x u is zero (PCL returns
    false); (+-1,0,0) have theta = alpha = phi = 0. Two valid points of N - 1 = 3: each part sums
    to 200/3, all of it in each part's middle bin."""
    points = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0], [0, 0, -1.0]])
    h = extended_fpfh(points, np.tile([0.0, 0.0, 1.0], (4, 1)), bins=5).reshape(3, 5)
    np.testing.assert_allclose(h.sum(axis=1), 200.0 / 3.0, rtol=1e-12)
    np.testing.assert_allclose(h[:, 2], 200.0 / 3.0, rtol=1e-12)


def test_values_at_or_just_past_the_ends_of_their_ranges_land_in_the_end_bins():
    """theta in [-pi, pi], alpha and phi in [-1, 1], past an end only by rounding (1 + 2e-16): the
    bottom end in bin 0, the top end in bin 44 (floor gives 45, clipped as PCL's VFH clips)."""
    over = 1.0 + 2e-16
    features = np.array([[-np.pi, -np.pi, np.pi, np.pi], [-over, -1.0, 1.0, over], [-1.0, -over, over, 1.0]])
    h = _histograms(features, 45, 1.0).reshape(3, 45)
    expected = np.zeros((3, 45))
    expected[:, [0, 44]] = 2.0
    np.testing.assert_array_equal(h, expected)


def test_a_value_one_ulp_under_a_bin_edge_stays_in_the_lower_bin_in_every_part():
    """x = nextafter(edge, -inf) for edge -0.5 (bins 64: bin 16 starts there): bin 15 in alpha and
    phi, as floor(bins (x + 1) / 2) gives (a part offset added before truncating rounded it up)."""
    x = np.nextafter(-0.5, -2.0)
    assert math.floor(64 * (x + 1.0) / 2.0) == 15
    h = _histograms(np.array([[0.0, 0.0], [x, 0.0], [0.0, x]]), 64, 1.0).reshape(3, 64)
    assert h[1, 15] == 1.0 and h[2, 15] == 1.0 and h[1, 16] == 0.0 and h[2, 16] == 0.0


def test_each_part_sums_to_100_valid_points_over_n_minus_1(rng):
    points, normals = random_cloud(rng, 301)
    h = extended_fpfh(points, normals).reshape(3, 45)
    np.testing.assert_allclose(h.sum(axis=1), 100.0 * 301 / 300, rtol=1e-12)


def test_histogram_is_unchanged_by_a_rigid_motion_and_a_permutation(rng):
    points, normals = random_cloud(rng)
    h = extended_fpfh(points, normals)
    R = Rotation.random(random_state=7).as_matrix()
    moved = extended_fpfh(points @ R.T + [0.3, -1.2, 0.7], normals @ R.T)
    order = rng.permutation(len(points))
    shuffled = extended_fpfh(points[order], normals[order])
    np.testing.assert_allclose(moved, h, atol=1e-9, rtol=0)
    np.testing.assert_allclose(shuffled, h, atol=1e-9, rtol=0)


@pytest.mark.parametrize("seed", range(16))
def test_equals_the_per_point_reference_definition_bin_for_bin(seed):
    """The vectorised closed form puts every point in the same bins as the plain per-point loop of
    PCL's computePairFeatures: identical counts, on clouds of 3-600 points and 1-64 bins per part;
    normals unit to rounding or up to 5e-5 off (renormalised), duplicated points, a symmetric cloud
    whose centroid is exactly one of its points (skipped by both), and normals pointing away from
    their mean (theta near +-pi)."""
    rng = np.random.default_rng(seed)
    n, bins = int(rng.integers(3, 600)), int(rng.choice([1, 2, 5, 8, 45, 64]))
    points, normals = random_cloud(rng, n)
    if seed % 4 == 1:
        normals *= 1.0 + rng.uniform(-5e-5, 5e-5, (n, 1))
    elif seed % 4 == 2:
        points[: n // 3] = points[n // 3: 2 * (n // 3)]
    elif seed % 4 == 3:  # dyadic +-p pairs and the origin: the centroid is exactly (0, 0, 0)
        half = rng.integers(-64, 65, (n // 2, 3)) / 64.0
        points = np.concatenate([half, -half, np.zeros((1, 3))])
        normals = random_cloud(rng, len(points))[1]
    h = extended_fpfh(points, normals, bins)
    reference = loop_extended_fpfh()(points, normals, bins)
    increment = 100.0 / (len(points) - 1)
    np.testing.assert_array_equal(np.rint(h / increment), np.rint(reference / increment))
    np.testing.assert_allclose(h, reference, atol=1e-9, rtol=0)


def test_equals_the_reference_on_bent_sheets_with_open3d_normals(rng):
    for bend in (-2.0, 0.5, 3.0):
        points = bent_sheet(bend, rng, (64, 32))
        normals = estimate_normals(points, 0.02, 30, np.array([0.0, -0.6, 1.4]))
        np.testing.assert_allclose(extended_fpfh(points, normals), loop_extended_fpfh()(points, normals),
                                   atol=1e-9, rtol=0)


def _cancelling_normals() -> np.ndarray:
    n = np.tile([[0.0, 0.6, 0.8]], (30, 1))
    n[1::2] *= -1.0
    return n


GOOD_POINTS = np.random.default_rng(3).uniform(-0.1, 0.1, (30, 3))
UP = np.tile([0.0, 0.0, 1.0], (30, 1))
TILT = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)


@pytest.mark.parametrize(("points", "normals", "message"), [
    (GOOD_POINTS[:2], UP[:2], "at least 3 points"),
    (GOOD_POINTS, np.where(np.arange(30)[:, None] == 4, np.nan, UP), "non-finite"),
    (np.where(np.arange(30)[:, None] == 4, np.inf, GOOD_POINTS), UP, "finite"),
    (GOOD_POINTS * 1e8, UP, "within"),
    (GOOD_POINTS, np.where(np.arange(30)[:, None] == 2, 0.0, UP), "normal 2 has length 0"),
    (GOOD_POINTS, 2.0 * UP, "unit vectors"),
    (GOOD_POINTS, _cancelling_normals(), "cancel"),
    (GOOD_POINTS, UP[:29], "differ in shape"),
    (GOOD_POINTS[:, :2], UP[:, :2], r"expected shape \(\*, 3\)"),
    ("abc", UP, "cannot convert to float64"),
    (np.zeros((30, 3)), UP, "no point of 30 has a defined pair feature"),  # every point at the centroid
    (np.c_[np.zeros((30, 2)), np.linspace(-0.1, 0.1, 30)], UP, "no point of 30"),  # all on the normal's line
    (np.linspace(-0.1, 0.1, 30)[:, None] * TILT, np.tile(TILT, (30, 1)), "no point of 30"),  # rounding off the line
])
def test_bad_clouds_raise_bad_input_naming_the_problem(points, normals, message):
    with pytest.raises(BadInput, match=message):
        extended_fpfh(points, normals)


def test_pca_round_trips_a_low_rank_set_and_refuses_more_components_than_it_has(rng):
    mean = rng.uniform(0, 5, 135)
    H = mean + rng.normal(size=(40, 5)) @ rng.normal(size=(5, 135))  # rank 5 around mean
    mu, basis = fit_pca(H, 5)
    np.testing.assert_allclose(basis @ basis.T, np.eye(5), atol=1e-12)
    x = (H - mu) @ basis.T  # x = Phi^T (h - mu) per row
    np.testing.assert_allclose(mu + x @ basis, H, atol=1e-9)
    with pytest.raises(BadInput, match="only 5 directions"):
        fit_pca(H, 6)
    with pytest.raises(BadInput, match="components \\+ 1 = 41"):
        fit_pca(H, 40)
    with pytest.raises(BadInput, match="at most 135"):
        fit_pca(H, 136)


def test_the_feature_needs_a_fit_keeps_it_across_reset_and_returns_finite_scores(rng):
    feature = FpfhPcaFeature(FpfhPcaConfig(components=3, pose=False))  # 000's feature
    assert (feature.dim, feature.point_dim, feature.unit) == (3, 1, "")
    sheets = [percept_of(bent_sheet(b, rng)) for b in np.linspace(-2.0, 2.0, 8)]
    with pytest.raises(NotFitted):
        feature(sheets[0])
    with pytest.raises(BadInput, match="components \\+ 1 = 4"):
        feature.fit(sheets[:3])
    feature.fit(sheets)
    feature.reset(ObjectInfo(kind="sheet"))
    s = feature(sheets[1])
    assert s.shape == (3,) and np.all(np.isfinite(s))
    np.testing.assert_allclose(s, feature.project(feature.histogram(sheets[1])), rtol=1e-12)
    with pytest.raises(BadInput, match="need 20"):
        feature(percept_of(bent_sheet(1.0, rng)[:10]))
    with pytest.raises(BadInput, match="frame"):
        feature(Percept(None, PointCloud(bent_sheet(1.0, rng))))
    with pytest.raises(BadInput, match="reads a Percept, got NoneType"):
        feature(None)
    with pytest.raises(BadInput, match="reads a Percept, got int"):
        feature.fit(list(range(4)))
    with pytest.raises(BadInput, match="histogram"):
        feature.project(np.zeros(5))
    with pytest.raises(BadInput, match="finite"):
        feature.project(np.full(135, np.nan))


def test_normals_are_oriented_towards_the_camera(rng):
    plane = bent_sheet(0.0, rng) * [1.0, 1.0, 0.0] + [0.0, 0.0, 0.5]
    below = estimate_normals(plane, 0.02, 30, np.zeros(3))
    above = estimate_normals(plane, 0.02, 30, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(below, np.tile([0.0, 0.0, -1.0], (len(plane), 1)), atol=1e-9)
    np.testing.assert_allclose(above, -below, atol=1e-9)
    with pytest.raises(BadInput, match="towards"):
        estimate_normals(plane, 0.02, 30, np.zeros(2))


def test_normals_of_lonely_points_are_the_default_and_a_sphere_s_are_radial(rng):
    """Points with fewer than three neighbours get (0, 0, 1) flipped to the camera; seen from its
    centre, a sphere's normals point inwards (known answers)."""
    lonely = estimate_normals(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0]]), 0.02, 30,
                              np.array([0.0, 0.0, -1.0]))
    np.testing.assert_array_equal(lonely, np.tile([0.0, 0.0, -1.0], (3, 1)))
    direction = rng.normal(size=(3000, 3))
    sphere = 0.1 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    normals = estimate_normals(sphere, 0.02, 30, np.zeros(3))
    assert np.min(np.einsum("ij,ij->i", normals, -sphere / 0.1)) > 0.99


@pytest.mark.parametrize("field", [
    {"bins": 0}, {"components": 0}, {"components": 136}, {"normal_radius": 0.0}, {"normal_max_nn": 2},
    {"min_points": 2}, {"seed": -1}, {"bins": 4.5}, {"bins": 10**8},
])
def test_config_checks_its_fields_when_built(field):
    with pytest.raises(BadInput, match=next(iter(field))):
        FpfhPcaConfig(**field)


@functools.cache
def fitted_feature() -> FpfhPcaFeature:
    feature = FpfhPcaFeature(FpfhPcaConfig(components=2, pose=False))  # these fit clouds stand still
    feature.fit([percept_of(bent_sheet(b, np.random.default_rng(0))) for b in (-1.0, 0.0, 1.0, 2.0)])
    return feature


@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(points=cloud_points(), T=poses())
def test_a_fitted_feature_returns_finite_scores_or_a_typed_error(points: Any, T: np.ndarray):
    """The registry fuzz fits on one percept, which fpfh-pca refuses; this reaches __call__."""
    try:
        percept = Percept(Frame(np.zeros((4, 4)), CameraIntrinsics.from_fovy(4, 4, 45.0), T), PointCloud(points))
        s = fitted_feature()(percept)
    except ShapeServoError:
        return
    assert s.shape == (2,) and s.dtype.kind == "f" and np.all(np.isfinite(s))
