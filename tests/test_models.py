"""Known answers for the Jacobian models: a constant J recovered from random motions."""

import numpy as np
import pytest

from shapeservo.errors import BadInput, NotFitted, SingularJacobian
from shapeservo.models.broyden import BroydenConfig, BroydenJacobian
from shapeservo.models.jacobian import damped_solve, least_squares_jacobian
from shapeservo.models.linear import SlidingWindowConfig, SlidingWindowLinear


def rel_error(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.linalg.norm(A - B) / np.linalg.norm(B))


@pytest.fixture
def J_true(rng):
    return rng.normal(size=(24, 6))


def test_least_squares_recovers_exact_jacobian(J_true, rng):
    du = rng.uniform(-0.01, 0.01, size=(40, 6))
    assert rel_error(least_squares_jacobian(du @ J_true.T, du), J_true) < 1e-6


@pytest.mark.parametrize("make", [lambda: BroydenJacobian(), lambda: SlidingWindowLinear()])
def test_fit_on_exploration_recovers_jacobian(make, J_true, rng):
    du = rng.uniform(-0.01, 0.01, size=(100, 6))
    ds = du @ J_true.T + rng.normal(0, 1e-6, size=(100, 24))
    model = make()
    model.fit(ds, du)
    assert rel_error(model.jacobian(None, None), J_true) < 0.01


def test_broyden_updates_converge_from_a_wrong_start(J_true, rng):
    model = BroydenJacobian(BroydenConfig(step=1.0))
    du0 = rng.uniform(-0.01, 0.01, size=(6, 6))
    model.fit(du0 @ (J_true + rng.normal(0, 0.5, J_true.shape)).T, du0)
    assert rel_error(model.J, J_true) > 0.1
    for _ in range(300):
        du = rng.uniform(-0.01, 0.01, size=6)
        model.observe(None, None, J_true @ du, du)
    assert rel_error(model.J, J_true) < 0.01


def test_broyden_skips_tiny_motions(J_true, rng):
    model = BroydenJacobian(BroydenConfig(min_motion=1e-3))
    du = rng.uniform(-0.01, 0.01, size=(20, 6))
    model.fit(du @ J_true.T, du)
    before = model.J.copy()
    model.observe(None, None, rng.normal(size=24), np.full(6, 1e-5))
    np.testing.assert_array_equal(model.J, before)


def test_sliding_window_tracks_a_changed_jacobian(J_true, rng):
    model = SlidingWindowLinear(SlidingWindowConfig(window=30))
    du = rng.uniform(-0.01, 0.01, size=(30, 6))
    model.fit(du @ J_true.T, du)
    J_new = 2.0 * J_true
    for _ in range(30):
        d = rng.uniform(-0.01, 0.01, size=6)
        model.observe(None, None, J_new @ d, d)
    assert rel_error(model.J, J_new) < 0.01


def test_command_inverts_the_jacobian(J_true, rng):
    model = BroydenJacobian(BroydenConfig(damping=1e-9))
    du = rng.uniform(-0.01, 0.01, size=(40, 6))
    model.fit(du @ J_true.T, du)
    want = rng.uniform(-0.01, 0.01, size=6)
    np.testing.assert_allclose(model.command(None, None, J_true @ want), want, rtol=1e-5, atol=1e-9)


def test_bad_inputs_raise_typed_errors(J_true):
    with pytest.raises(NotFitted):
        BroydenJacobian().command(None, None, np.zeros(24))
    with pytest.raises(BadInput):
        least_squares_jacobian(np.zeros((3, 24)), np.zeros((3, 6)))  # fewer samples than columns
    with pytest.raises(BadInput):
        BroydenJacobian().fit(np.full((10, 24), np.nan), np.zeros((10, 6)))
    with pytest.raises(SingularJacobian):
        damped_solve(np.zeros((24, 6)), np.ones(24), damping=0.0)
    with pytest.raises(SingularJacobian):
        damped_solve(np.full((24, 6), np.inf), np.ones(24), damping=1e-2)
