"""Known answers for the Gaussian-process inverse model on an analytic linear plant ds = J du."""

import subprocess
import sys
import time

import numpy as np
import pytest

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.gp import GaussianProcessInverse, GpConfig
from shapeservo.types import ExplorationBatch

M, N = 8, 3


@pytest.fixture
def J_true():
    return np.random.default_rng(7).normal(size=(M, N))


def exploration(J, samples=60, seed=0):
    du = np.random.default_rng(seed).uniform(-0.01, 0.01, size=(samples, N))
    return ExplorationBatch.from_differences(du @ J.T, du)


def fitted(J, **cfg):
    model = GaussianProcessInverse(GpConfig(**cfg))
    model.fit(exploration(J))
    return model


def test_command_inverts_a_linear_plant(J_true):
    """After 60 random motions the GP mean for ds_wanted = J du* is du* to 1 % (relative) for
    du* inside the explored box."""
    model = fitted(J_true)
    rng = np.random.default_rng(1)
    for _ in range(20):
        du_star = rng.uniform(-0.005, 0.005, size=N)
        du = model.command(None, None, J_true @ du_star)
        assert du.shape == (N,) and du.dtype == np.float64
        assert np.linalg.norm(du - du_star) < 0.01 * np.linalg.norm(du_star)
    assert model.last_fit_s > 0


def test_same_seed_same_model(J_true):
    ds_wanted = J_true @ np.array([0.003, -0.002, 0.001])
    a, b = (fitted(J_true, n_restarts_optimizer=2, seed=3) for _ in range(2))
    np.testing.assert_array_equal(a.command(None, None, ds_wanted), b.command(None, None, ds_wanted))
    assert str(a._gp.kernel_) == str(b._gp.kernel_)


def test_observe_slides_the_window(J_true):
    model = fitted(J_true, window=10, refit_every=1)
    batch = exploration(J_true)
    ds0, du0 = model.window()
    np.testing.assert_array_equal(du0, batch.du[-10:])
    np.testing.assert_array_equal(ds0, batch.ds[-10:])
    new = np.random.default_rng(2).uniform(-0.01, 0.01, size=(3, N))
    for du in new:
        model.observe(None, None, J_true @ du, du)
    ds1, du1 = model.window()
    assert model.window_size == 10
    np.testing.assert_array_equal(du1[:7], batch.du[-7:])  # the 3 oldest are gone
    np.testing.assert_allclose(du1[7:], new)
    np.testing.assert_allclose(ds1[7:], new @ J_true.T)


def test_tiny_motions_are_skipped(J_true):
    model = fitted(J_true, window=10, refit_every=1, min_motion=1e-3)
    before = model.window()
    model.observe(None, None, np.ones(M), np.full(N, 1e-5))
    np.testing.assert_array_equal(model.window()[1], before[1])
    assert model.n_fits == 1


def test_refit_cadence(J_true):
    """fit optimises once; then a refit every 3 accepted pairs, every 2nd of them optimised."""
    model = fitted(J_true, refit_every=3, optimize_every=2)
    assert (model.n_fits, model.n_optimized) == (1, 1)
    rng = np.random.default_rng(4)
    counts = []
    for _ in range(12):
        du = rng.normal(size=N)
        du *= 0.01 / np.linalg.norm(du)  # well above min_motion
        model.observe(None, None, J_true @ du, du)
        model.observe(None, None, J_true @ du, np.zeros(N))  # skipped: does not count
        counts.append((model.n_fits, model.n_optimized))
    assert counts[2] == (2, 1) and counts[5] == (3, 2) and counts[8] == (4, 2) and counts[11] == (5, 3)
    assert counts[0] == counts[1] == (1, 1)


def test_per_iteration_time(J_true):
    model = fitted(J_true)
    rng = np.random.default_rng(5)
    times = []
    for _ in range(40):
        du = rng.uniform(-0.01, 0.01, size=N)
        t0 = time.perf_counter()
        model.observe(None, None, J_true @ du, du)
        model.command(None, None, J_true @ du)
        times.append(time.perf_counter() - t0)
        assert model.last_observe_s >= 0 and model.last_command_s >= 0
    print(f"\ngp (m={M}, n={N}, window=100, refit_every=5, optimize_every=10): median observe+command "
          f"{1e3 * np.median(times):.2f} ms, max {1e3 * max(times):.1f} ms, last refit {1e3 * model.last_fit_s:.1f} ms")


def noisy_feature_plant(noise):
    """A 39-D feature, 6-D command, as fpfh-pca with its pose block: ds = J du plus Gaussian noise of
    ``noise`` times the clean ds's standard deviation; 100 random motions of up to 1 cm per axis."""
    J = np.random.default_rng(3).normal(size=(39, 6))
    du = np.random.default_rng(0).uniform(-0.01, 0.01, size=(100, 6))
    ds = du @ J.T
    ds += np.random.default_rng(5).normal(scale=noise * ds.std(), size=ds.shape)
    return J, ExplorationBatch.from_differences(ds, du)


def median_relative_error(model, J):
    """The median over 20 wanted changes J du* (du* inside half the explored box) of
    |command - du*| / |du*|."""
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(20):
        du_star = rng.uniform(-0.005, 0.005, size=6)
        errors.append(np.linalg.norm(model.command(None, None, J @ du_star) - du_star) / np.linalg.norm(du_star))
    return float(np.median(errors))


def test_the_length_scale_starts_at_the_datas_spacing():
    """Regression (towel-bend's gp commanded its window's mean du, 0.09 mm/s, on every tick): the
    initial RBF length scale was one standard deviation of the standardised inputs, where every
    kernel value between 39-D samples is about exp(-39); the optimizer found no gradient and kept
    it, and the mean was the prior's everywhere. Started at the median distance between samples
    (length_scale 1) it finds the plant's inverse through noise as large as the signal; started at
    a tenth of it, as before, it does not."""
    J, batch = noisy_feature_plant(noise=1.0)
    model = GaussianProcessInverse()
    model.fit(batch)
    assert median_relative_error(model, J) < 0.35
    stuck = GaussianProcessInverse(GpConfig(length_scale=0.1))
    stuck.fit(batch)
    assert median_relative_error(stuck, J) > 0.9  # the prior's mean: no motion


def test_not_fitted():
    model = GaussianProcessInverse()
    with pytest.raises(NotFitted):
        model.command(None, None, np.zeros(M))
    with pytest.raises(NotFitted):
        model.observe(None, None, np.zeros(M), np.ones(N))


def test_bad_input(J_true, monkeypatch):
    model = fitted(J_true, window=10, refit_every=1)
    before = model.window()
    bad_pairs = [
        (np.full(M, np.nan), np.ones(N) * 0.01),
        (np.ones(M), np.array([0.01, np.inf, 0.0])),
        (np.ones(M + 1), np.ones(N) * 0.01),
        (np.ones(M), np.ones(N + 1) * 0.01),
    ]
    for ds, du in bad_pairs:
        with pytest.raises(BadInput):
            model.observe(None, None, ds, du)
    np.testing.assert_array_equal(model.window()[0], before[0])
    for ds_wanted in (np.ones(M - 1), np.full(M, np.nan), "x"):
        with pytest.raises(BadInput):
            model.command(None, None, ds_wanted)
    with pytest.raises(BadInput):
        model.fit(ExplorationBatch.from_differences(np.ones((1, M)), np.ones((1, N))))  # 1 sample
    with pytest.raises(BadInput):
        model.fit((np.ones((5, M)), np.ones((5, N))))  # not a batch
    huge = np.random.default_rng(6).normal(size=(20, M)) * 1e160  # finite, but their variance is not
    with pytest.raises(BadInput, match="too large to standardise"):
        model.fit(ExplorationBatch.from_differences(huge, np.random.default_rng(6).normal(size=(20, N))))
    np.testing.assert_array_equal(model.window()[0], before[0])
    monkeypatch.setattr(model._gp, "predict", lambda x: np.full((1, N), np.nan))
    with pytest.raises(BadInput, match="not finite"):
        model.command(None, None, np.zeros(M))


@pytest.mark.parametrize("field,value", [("window", 1), ("refit_every", 0), ("optimize_every", 1.5),
                                         ("length_scale", 0.0), ("noise_level", -1.0), ("min_motion", np.nan),
                                         ("n_restarts_optimizer", -1), ("seed", True)])
def test_bad_config(field, value):
    with pytest.raises(BadInput, match=field):
        GpConfig(**{field: value})


def test_import_shapeservo_does_not_import_sklearn():
    code = "import sys, shapeservo, shapeservo.models.gp; assert 'sklearn' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_wanted_change_that_overflows_the_standardised_input_is_a_typed_error():
    """Regression (fuzz, gain-servo on gp): ds_wanted of 1e308 overflowed (x - mean) / scale and
    scikit-learn raised a bare ValueError."""
    import numpy as np
    import pytest

    from shapeservo.errors import BadInput
    from shapeservo.models.gp import GaussianProcessInverse
    from shapeservo.types import ExplorationBatch

    rng = np.random.default_rng(0)
    du = rng.uniform(-0.01, 0.01, size=(20, 2))
    model = GaussianProcessInverse()
    model.fit(ExplorationBatch.from_differences(du @ rng.normal(size=(3, 2)).T * 1e-3, du))
    with pytest.raises(BadInput, match="overflows"):
        model.command(None, None, np.full(3, 1e308))
