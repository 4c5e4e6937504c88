"""Known answers for the Jacobian models: a constant J recovered from random motions."""

import numpy as np
import pytest

from shapeservo.errors import BadInput, NotFitted, SingularJacobian
from shapeservo.models.broyden import BroydenConfig, BroydenJacobian
from shapeservo.models.jacobian import damped_solve, least_squares_jacobian
from shapeservo.models.linear import SlidingWindowConfig, SlidingWindowLinear
from shapeservo.types import ExplorationBatch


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
    """Settled states q (101, 6) around a start and their features s = J q + noise: the fit on
    the batch's differences recovers J."""
    q = rng.uniform(-0.01, 0.01, size=(101, 6))
    s = q @ J_true.T + rng.normal(0, 1e-6, size=(101, 24))
    model = make()
    model.fit(ExplorationBatch(s=s, q=q))
    assert rel_error(model.jacobian(None, None), J_true) < 0.01


def test_broyden_updates_converge_from_a_wrong_start(J_true, rng):
    model = BroydenJacobian(BroydenConfig(step=1.0))
    du0 = rng.uniform(-0.01, 0.01, size=(6, 6))
    model.fit(ExplorationBatch.from_differences(du0 @ (J_true + rng.normal(0, 0.5, J_true.shape)).T, du0))
    assert rel_error(model.J, J_true) > 0.1
    for _ in range(300):
        du = rng.uniform(-0.01, 0.01, size=6)
        model.observe(None, None, J_true @ du, du)
    assert rel_error(model.J, J_true) < 0.01


def test_broyden_skips_tiny_motions(J_true, rng):
    model = BroydenJacobian(BroydenConfig(min_motion=1e-3))
    du = rng.uniform(-0.01, 0.01, size=(20, 6))
    model.fit(ExplorationBatch.from_differences(du @ J_true.T, du))
    before = model.J.copy()
    model.observe(None, None, rng.normal(size=24), np.full(6, 1e-5))
    np.testing.assert_array_equal(model.J, before)


def test_sliding_window_tracks_a_changed_jacobian(J_true, rng):
    model = SlidingWindowLinear(SlidingWindowConfig(window=30))
    du = rng.uniform(-0.01, 0.01, size=(30, 6))
    model.fit(ExplorationBatch.from_differences(du @ J_true.T, du))
    J_new = 2.0 * J_true
    for _ in range(30):
        d = rng.uniform(-0.01, 0.01, size=6)
        model.observe(None, None, J_new @ d, d)
    assert rel_error(model.J, J_new) < 0.01


def test_command_inverts_the_jacobian(J_true, rng):
    model = BroydenJacobian(BroydenConfig(damping=1e-9))
    du = rng.uniform(-0.01, 0.01, size=(40, 6))
    model.fit(ExplorationBatch.from_differences(du @ J_true.T, du))
    want = rng.uniform(-0.01, 0.01, size=6)
    np.testing.assert_allclose(model.command(None, None, J_true @ want), want, rtol=1e-5, atol=1e-9)


def test_bad_inputs_raise_typed_errors(J_true):
    with pytest.raises(NotFitted):
        BroydenJacobian().command(None, None, np.zeros(24))
    with pytest.raises(BadInput):
        least_squares_jacobian(np.zeros((3, 24)), np.zeros((3, 6)))  # fewer samples than columns
    with pytest.raises(BadInput):
        BroydenJacobian().fit(ExplorationBatch.from_differences(np.full((10, 24), np.nan), np.zeros((10, 6))))
    with pytest.raises(SingularJacobian):
        damped_solve(np.zeros((24, 6)), np.ones(24), damping=0.0)
    with pytest.raises(SingularJacobian):
        damped_solve(np.full((24, 6), np.inf), np.ones(24), damping=1e-2)


@pytest.mark.parametrize("make", [
    lambda: BroydenConfig(step=0.0), lambda: BroydenConfig(step=1.5), lambda: BroydenConfig(min_motion=-1.0),
    lambda: BroydenConfig(damping=float("nan")), lambda: SlidingWindowConfig(window=1),
    lambda: SlidingWindowConfig(window=2.0), lambda: SlidingWindowConfig(ridge=-1e-6),
    lambda: SlidingWindowConfig(min_motion=float("inf")),
])
def test_configs_check_their_fields_when_built(make):
    with pytest.raises(BadInput):
        make()


@pytest.mark.parametrize("make", [BroydenJacobian, SlidingWindowLinear])
def test_an_overflowing_motion_is_rejected_and_the_jacobian_stays(make, J_true, rng):
    """Regression: du = 1e200 made Broyden's update (and the window's re-fit) overflow, and J
    became NaN for the rest of the episode."""
    model = make()
    du = rng.uniform(-0.01, 0.01, size=(40, 6))
    model.fit(ExplorationBatch.from_differences(du @ J_true.T, du))
    before = model.J.copy()
    with pytest.raises(BadInput):
        model.observe(None, None, rng.normal(size=24), np.full(6, 1e200))
    np.testing.assert_array_equal(model.J, before)
    d = np.full(6, 0.01)
    model.observe(None, None, J_true @ d, d)  # the next good sample updates as usual
    assert np.all(np.isfinite(model.J)) and not np.array_equal(model.J, before)


@pytest.mark.parametrize("make", [BroydenJacobian, SlidingWindowLinear])
def test_fit_on_overflowing_samples_raises(make, J_true, rng):
    """Regression: exploration motions of 1e200 overflowed the normal equations; J was all NaN."""
    du = rng.uniform(-1.0, 1.0, size=(40, 6)) * 1e200
    with pytest.raises(BadInput, match="overflow"):
        make().fit(ExplorationBatch.from_differences(rng.normal(size=(40, 24)), du))
    with pytest.raises(BadInput, match=">= 1 component"):
        make().fit(ExplorationBatch.from_differences(np.ones((10, 24)), np.ones((10, 0))))
    with pytest.raises(BadInput, match="ExplorationBatch"):
        make().fit((np.ones((10, 24)), np.ones((10, 6))))  # the old (ds, du) call


def test_sliding_window_rejects_a_sample_of_another_size(J_true, rng):
    """Regression: a du of another length went into the window; the re-fit's np.array of rows
    of two lengths raised a bare ValueError."""
    model = SlidingWindowLinear()
    with pytest.raises(NotFitted):
        model.observe(None, None, np.ones(24), np.full(6, 0.01))
    du = rng.uniform(-0.01, 0.01, size=(40, 6))
    model.fit(ExplorationBatch.from_differences(du @ J_true.T, du))
    with pytest.raises(BadInput, match="du"):
        model.observe(None, None, np.ones(24), np.full(4, 0.01))
    with pytest.raises(BadInput, match="ds"):
        model.observe(None, None, np.ones((2, 24)), np.full(6, 0.01))


def test_commands_that_overflow_raise(J_true, rng):
    """Regression: ds_wanted = 1e308 gave a NaN command. A Jacobian of 1e200 overflows J^T J,
    which now raises before LAPACK sees the infinities (it printed "illegal value")."""
    model = BroydenJacobian()
    du = rng.uniform(-0.01, 0.01, size=(40, 6))
    model.fit(ExplorationBatch.from_differences(du @ J_true.T, du))
    with pytest.raises(BadInput, match="ds_wanted"):
        model.command(None, None, np.full(24, 1e308))
    with pytest.raises(SingularJacobian, match="overflows"):
        damped_solve(J_true * 1e200, np.ones(24), damping=1e-2)
