"""Coherent Point Drift: known transforms and warps recovered, outliers survived, pycpd and probreg matched."""

import re

import numpy as np
import pycpd
import pytest
from probreg import cpd as probreg_cpd
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput
from shapeservo.tracking import cpd
from shapeservo.tracking.cpd import PARAMETER_LIMIT, initial_sigma2, nonrigid_cpd, rigid_cpd


def rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def cloud(n: int, seed: int) -> np.ndarray:
    """(n, 3) points of a curved 20 x 10 cm sheet, uniformly at random."""
    u = np.random.default_rng(seed).uniform(-1, 1, size=(n, 2))
    return np.column_stack([0.1 * u[:, 0], 0.05 * u[:, 1], 0.02 * np.cos(2 * u[:, 0]) * u[:, 1]])


def grid(n: int) -> np.ndarray:
    """(n^2, 3) a flat n x n grid over 20 x 20 cm."""
    a = np.linspace(-0.1, 0.1, n)
    u, v = np.meshgrid(a, a)
    return np.column_stack([u.ravel(), v.ravel(), np.zeros(n * n)])


def smooth_warp(points: np.ndarray) -> np.ndarray:
    """A known smooth displacement (K, 3) of at most ~1.5 cm: a bend and a slight shear."""
    x, y = points[:, 0], points[:, 1]
    return np.column_stack([0.004 * np.sin(10 * y), 0.003 * x / 0.1, 0.015 * np.cos(8 * x) * np.cos(6 * y)])


@pytest.mark.parametrize("scale", [False, True])
def test_rigid_cpd_recovers_a_known_transform_from_noise_free_data(scale):
    source = cloud(300, 0)
    rotation = Rotation.from_rotvec([0.3, -0.2, 0.4]).as_matrix()
    translation = np.array([0.03, -0.02, 0.05])
    s = 1.2 if scale else 1.0
    target = (s * source @ rotation.T + translation)[np.random.default_rng(1).permutation(300)]
    r = rigid_cpd(target, source, scale=scale)
    assert r.converged
    np.testing.assert_allclose(r.rotation, rotation, atol=1e-6)
    np.testing.assert_allclose(r.translation, translation, atol=1e-6)
    assert abs(r.scale - s) < 1e-6
    np.testing.assert_allclose(r.transform(source), r.moved, atol=1e-12)
    # the argmax correspondences undo the permutation
    np.testing.assert_allclose(target[r.matches], s * source @ rotation.T + translation, atol=1e-9)


def test_nonrigid_cpd_recovers_a_known_smooth_warp_of_a_grid():
    source = grid(15)
    target = source + smooth_warp(source)
    r = nonrigid_cpd(target, source, beta=0.05, lamb=0.5, normalize=False)
    assert rms(r.moved, target) < 5e-4  # the grid lands on its own warped copy, point for point
    # and the displacement field holds between the grid points too (half a spacing off the nodes)
    between = grid(14) * (14 - 1) / (15 - 1) * (1 - 1 / 15)
    assert rms(r.warp(between), between + smooth_warp(between)) < 1.5e-3
    assert np.max(np.abs(smooth_warp(source))) > 0.014  # the warp is not small against that


def test_an_outlier_weight_keeps_cpd_on_the_object_among_20_percent_uniform_outliers():
    rng = np.random.default_rng(2)
    source = cloud(400, 3)
    rotation = Rotation.from_rotvec([0.1, 0.2, -0.25]).as_matrix()
    translation = np.array([0.01, 0.02, -0.015])
    clean = source @ rotation.T + translation
    outliers = rng.uniform(-0.2, 0.2, size=(100, 3))  # 20 % of the target
    target = np.vstack([clean, outliers])
    with_w = rigid_cpd(target, source, w=0.2, scale=False)
    without = rigid_cpd(target, source, w=0.0, scale=False)
    assert rms(with_w.moved, clean) < 1e-4
    assert rms(without.moved, clean) > 3 * rms(with_w.moved, clean)
    warped = source + smooth_warp(source)
    nonrigid = [nonrigid_cpd(np.vstack([warped, outliers]), source, beta=1.0, lamb=2.0, w=w) for w in (0.2, 0.0)]
    assert rms(nonrigid[0].moved, warped) < 1e-3 and rms(nonrigid[1].moved, warped) > 0.01


def test_cpd_matches_pycpd_iteration_for_iteration():
    rng = np.random.default_rng(4)
    target = cloud(500, 5)
    source = (cloud(200, 6) @ Rotation.from_rotvec([0.05, 0.1, 0.2]).as_matrix().T + 0.01
              + rng.normal(scale=0.002, size=(200, 3)))
    ours = rigid_cpd(target, source, w=0.1, tolerance=0.0, max_iterations=30, normalize=False)
    theirs, _ = pycpd.RigidRegistration(X=target, Y=source, w=0.1, tolerance=0.0, max_iterations=30).register()
    assert rms(ours.moved, theirs) < 1e-7  # float32 E-step against pycpd's float64 (the issue asks 1 mm)
    ours = nonrigid_cpd(target, source, beta=0.05, lamb=2.0, w=0.1, tolerance=0.0, max_iterations=30,
                        normalize=False)
    reg = pycpd.DeformableRegistration(X=target, Y=source, beta=0.05, alpha=2.0, w=0.1, tolerance=0.0,
                                       max_iterations=30)
    theirs, _ = reg.register()
    assert rms(ours.moved, theirs) < 1e-7
    assert abs(ours.sigma2 - reg.sigma2) < 1e-5 * reg.sigma2


def test_cpd_matches_probreg():
    """probreg's kernel width is beta^2 in our terms (its exp(-d^2 / 2 beta)); it floors sigma^2 and
    the posterior's denominators differently, so it agrees to a fraction of a millimetre."""
    rng = np.random.default_rng(4)
    target = cloud(500, 5)
    source = (cloud(200, 6) @ Rotation.from_rotvec([0.05, 0.1, 0.2]).as_matrix().T + 0.01
              + rng.normal(scale=0.002, size=(200, 3)))
    theirs = probreg_cpd.registration_cpd(source, target, "rigid", w=0.1, maxiter=30, tol=0.0)
    ours = rigid_cpd(target, source, w=0.1, tolerance=0.0, max_iterations=30, normalize=False)
    assert rms(ours.moved, theirs.transformation.transform(source)) < 1e-6  # measured 5e-9 m
    theirs = probreg_cpd.registration_cpd(source, target, "nonrigid", w=0.1, maxiter=30, tol=0.0, beta=0.05**2,
                                          lmd=2.0)
    ours = nonrigid_cpd(target, source, beta=0.05, lamb=2.0, w=0.1, tolerance=0.0, max_iterations=30, normalize=False)
    assert rms(ours.moved, theirs.transformation.transform(source)) < 1e-3  # the bound; measured 0.14 mm


def test_normalised_cpd_gives_the_same_registration_in_metres_and_millimetres():
    source = grid(12)
    target = source + smooth_warp(source) + 0.02
    metres = nonrigid_cpd(target, source, beta=0.5, lamb=0.5, w=0.1)
    millimetres = nonrigid_cpd(1e3 * target, 1e3 * source, beta=0.5, lamb=0.5, w=0.1)
    # equal up to the float32 rounding of the E-step: 10 um on a 20 cm grid
    assert rms(1e3 * metres.moved, millimetres.moved) < 1e-2
    assert abs(1e6 * metres.sigma2 - millimetres.sigma2) < 1e-3 * millimetres.sigma2
    np.testing.assert_allclose(1e3 * metres.warp(source[:5] + 0.003), millimetres.warp(1e3 * source[:5] + 3.0),
                               atol=1e-2)
    rigid_m, rigid_mm = rigid_cpd(target, source, w=0.1), rigid_cpd(1e3 * target, 1e3 * source, w=0.1)
    np.testing.assert_allclose(rigid_m.rotation, rigid_mm.rotation, atol=1e-6)
    np.testing.assert_allclose(1e3 * rigid_m.translation, rigid_mm.translation, atol=1e-3)


def test_the_low_rank_kernel_approaches_the_full_one():
    source = grid(15)
    target = source + smooth_warp(source)
    full = nonrigid_cpd(target, source, beta=0.05, lamb=0.5, tolerance=0.0, max_iterations=40)
    coarse = nonrigid_cpd(target, source, beta=0.05, lamb=0.5, tolerance=0.0, max_iterations=40, low_rank=40)
    fine = nonrigid_cpd(target, source, beta=0.05, lamb=0.5, tolerance=0.0, max_iterations=40, low_rank=150)
    assert rms(fine.moved, full.moved) < rms(coarse.moved, full.moved) and rms(fine.moved, full.moved) < 1e-4


def test_initial_sigma2_is_the_mean_squared_distance_over_all_pairs():
    x, y = cloud(50, 7), cloud(30, 8)
    brute = np.sum((x[None] - y[:, None]) ** 2) / (3 * 50 * 30)
    assert abs(initial_sigma2(x, y) - brute) < 1e-15


@pytest.mark.parametrize("target, source, kwargs", [
    (np.zeros((0, 3)), cloud(10, 0), {}),  # empty
    (cloud(10, 0), cloud(3, 1), {}),  # fewer than D + 1 points
    (cloud(10, 0), cloud(10, 1)[:, :2], {}),  # dimensions differ
    (np.full((10, 3), np.nan), cloud(10, 1), {}),  # non-finite
    (cloud(10, 0), cloud(10, 1), {"w": 1.0}),
    (cloud(10, 0), cloud(10, 1), {"max_iterations": 0}),
    (cloud(10, 0), cloud(10, 1), {"sigma2": -1.0}),
])
def test_bad_clouds_and_parameters_are_typed_errors(target, source, kwargs):
    with pytest.raises(BadInput):
        rigid_cpd(target, source, **kwargs)
    with pytest.raises(BadInput):
        nonrigid_cpd(target, source, **kwargs)


@pytest.mark.parametrize("kwargs", [{"beta": 0.0}, {"lamb": -1.0}, {"low_rank": 0}, {"low_rank": 11}])
def test_bad_nonrigid_parameters_are_typed_errors(kwargs):
    with pytest.raises(BadInput):
        nonrigid_cpd(cloud(10, 0), cloud(10, 1), **kwargs)


@pytest.mark.parametrize("normalize", [True, False])
def test_a_source_of_one_repeated_point_is_a_typed_error_for_rigid_cpd(normalize):
    """No rotation or scale moves a single point: s = tr(A R) / 0 without normalising."""
    with pytest.raises(BadInput, match="all source points coincide"):
        rigid_cpd(cloud(40, 0), np.zeros((40, 3)), normalize=normalize)


def test_clouds_too_far_apart_for_sigma2_are_a_typed_error():
    with pytest.raises(BadInput, match="no target point is explained"):
        rigid_cpd(cloud(50, 0) + 100.0, cloud(50, 1), sigma2=1e-6, w=0.5)


def test_results_move_valid_points_as_before():
    source = grid(8)
    target = source + smooth_warp(source)
    nonrigid = nonrigid_cpd(target, source, beta=0.5, lamb=0.5)
    np.testing.assert_allclose(nonrigid.warp(source), nonrigid.moved, atol=1e-12)  # the full kernel: exact
    np.testing.assert_array_equal(nonrigid.warp(source[:3].tolist()), nonrigid.warp(source[:3]))
    rigid = rigid_cpd(target, source)
    expected = rigid.scale * source[:3] @ rigid.rotation.T + rigid.translation
    np.testing.assert_array_equal(rigid.transform(source[:3].tolist()), expected)


@pytest.mark.parametrize("points, message", [
    (np.zeros(3), r"expected shape \(\*, 3\), got \(3,\)"),
    (np.zeros((4, 2)), r"expected shape \(\*, 3\), got \(4, 2\)"),
    (np.array([[0.0, 0.0, 0.0], [0.0, np.nan, 0.0]]), "coordinates must be finite and each within \\+-1e\\+06, "
                                                       "point 1 is"),
    (np.full((2, 3), np.inf), "must be finite"),
    (np.zeros((2, 3)) + 1j, "complex values"),
    ("abc", "cannot convert to float64"),
])
def test_results_refuse_points_that_are_not_finite_k_by_d(points, message):
    source = grid(6)
    with pytest.raises(BadInput, match=f"cpd warp: points: .*{message}"):
        nonrigid_cpd(source + 0.01, source).warp(points)
    with pytest.raises(BadInput, match=f"rigid cpd transform: points: .*{message}"):
        rigid_cpd(source + 0.01, source).transform(points)


@pytest.mark.parametrize("name, value", [("beta", 1e300), ("beta", 1e-300), ("beta", 10**400), ("lamb", 1e300),
                                         ("lamb", 1e-13), ("lamb", np.inf), ("beta", np.nan)])
def test_beta_and_lamb_beyond_the_parameter_limit_are_typed_errors(name, value):
    """beta = 1e300 overflowed beta^2 in gaussian_kernel (a raw OverflowError)."""
    with pytest.raises(BadInput, match=f"cpd {name} must be a finite number >= 1e-12 and <= 1e\\+12"):
        nonrigid_cpd(cloud(20, 0), cloud(20, 1), **{name: value})


@pytest.mark.parametrize("beta", [PARAMETER_LIMIT, 1 / PARAMETER_LIMIT])
def test_beta_at_the_parameter_limit_registers(beta):
    source = grid(6)
    r = nonrigid_cpd(source + 0.01, source, beta=beta)
    assert np.all(np.isfinite(r.moved)) and rms(r.moved, source + 0.01) < 1e-3


def test_a_singular_m_step_is_a_typed_error(monkeypatch):
    def singular(*args, **kwargs):
        raise np.linalg.LinAlgError("2-th leading minor of the array is not positive definite")

    monkeypatch.setattr(cpd, "cho_factor", singular)
    with pytest.raises(BadInput, match="nonrigid cpd: the M-step's system is singular at iteration 1 .*raise lamb"):
        nonrigid_cpd(cloud(20, 0), cloud(20, 1), low_rank=5)


@pytest.mark.parametrize("normalize", [True, False])
def test_coordinates_beyond_max_coordinate_are_refused_before_sigma2_overflows(normalize):
    """Around 1e154 the initial sigma^2 overflowed, reported as "single identical points"."""
    for target, source, which in [(cloud(20, 0) * 1e154, cloud(20, 1), "target"),
                                  (cloud(20, 0), cloud(20, 1) + [0.0, 0.0, 2e6], "source")]:
        for registration in (rigid_cpd, nonrigid_cpd):
            with pytest.raises(BadInput, match=f"cpd {which}: coordinates must be finite and each within \\+-1e\\+06"):
                registration(target, source, normalize=normalize)


def test_an_overflowing_starting_sigma2_is_named_as_such():
    """A target 1e-160 across with the source 1 away: 1e160 target radii, sigma^2 ~ 1e320 overflows."""
    for registration in (rigid_cpd, nonrigid_cpd):
        with pytest.raises(BadInput, match=r"cpd: the starting sigma2 overflows \(inf\)"):
            registration(cloud(20, 0) * 1e-160, cloud(20, 1))


def test_the_stages_configs_refuse_the_kernel_parameters_cpd_refuses():
    """Refused when the config is made, not as a lost track on every frame."""
    from shapeservo.features.keypoints import TrackedKeypointsConfig
    from shapeservo.models.teach_library import TeachLibraryConfig
    from shapeservo.tracking.cpd_tracker import CPDTrackerConfig

    for make, name in ((lambda v: CPDTrackerConfig(beta=v), "cpd-tracker.beta"),
                       (lambda v: CPDTrackerConfig(lamb=v), "cpd-tracker.lamb"),
                       (lambda v: TeachLibraryConfig(beta=v), "model.beta"),
                       (lambda v: TrackedKeypointsConfig(cpd_lamb=v), "keypoints-tracked.cpd_lamb")):
        for bad in (1e-13, 1e13):
            with pytest.raises(BadInput, match=f"{re.escape(name)} must be a finite number >= 1e-12 and <= 1e"):
                make(bad)
        make(1e-12), make(1e12)  # the limits themselves pass
