"""The linear inverse model (000 Table I's LM) on the linear plant ds = J du: its fit is J^+ on the
plant's range, its command inverts the plant, its window forgets, and bad input is typed."""

import numpy as np
import pytest

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.lm import LinearInverseConfig, LinearInverseModel
from shapeservo.registry import MODELS
from shapeservo.types import ExplorationBatch

M_FEAT, N_ROBOT = 24, 6


def plant(rng):
    """A plant Jacobian J (24, 6), ds = J du."""
    return rng.normal(size=(M_FEAT, N_ROBOT))


def motions(rng, k):
    """k robot motions (k, 6) of up to 1 cm per axis."""
    return rng.uniform(-0.01, 0.01, size=(k, N_ROBOT))


def fitted(J, du, cfg=None):
    model = LinearInverseModel(cfg)
    model.fit(ExplorationBatch.from_differences(du @ J.T, du))
    return model


def test_registered_as_lm():
    assert MODELS.factory("lm") is LinearInverseModel


def test_fit_is_the_pseudo_inverse_on_the_range_of_the_plant(rng):
    """ds spans only the 6 directions of range(J): A = J^+ there (relative ridge 1e-6) and A maps
    the orthogonal complement, which no sample excites, to zero."""
    J = plant(rng)
    model = fitted(J, motions(rng, 60))
    pinv = np.linalg.pinv(J)
    assert model.A.shape == (N_ROBOT, M_FEAT)
    np.testing.assert_allclose(model.A @ J, np.eye(N_ROBOT), atol=1e-4)
    np.testing.assert_allclose(model.A, pinv, atol=1e-4 * np.abs(pinv).max())
    normal = np.linalg.svd(J)[0][:, N_ROBOT:]  # (24, 18) orthonormal basis of range(J)'s complement
    assert np.abs(model.A @ normal).max() < 1e-4 * np.abs(pinv).max()


def test_command_reproduces_the_motion(rng):
    J = plant(rng)
    model = fitted(J, motions(rng, 60))
    want = motions(rng, 20)
    out = np.array([model.command(None, None, J @ d) for d in want])
    np.testing.assert_allclose(out, want, atol=1e-7)
    du = model.command(np.zeros(M_FEAT), np.zeros(N_ROBOT), J @ want[0])
    assert du.dtype == np.float64 and du.shape == (N_ROBOT,)


def test_the_fit_does_not_depend_on_the_feature_unit(rng):
    """The ridge is relative to the samples' energy: a feature in mm instead of m gives A / 1000."""
    J, du = plant(rng), motions(rng, 60)
    np.testing.assert_allclose(fitted(1000 * J, du).A, fitted(J, du).A / 1000, rtol=1e-6, atol=1e-12)


def test_window_slides_and_forgets_the_old_plant(rng):
    """Fitted on plant J1, then ``window`` observations of plant J2. While the last J1 pair is in
    the window A reproduces it (it spans a direction of its own); once it slides out, A is J2^+.
    Observations shorter than ``min_motion`` are skipped."""
    J1, J2 = plant(rng), plant(rng)
    old = motions(rng, 40)
    model = fitted(J1, old, LinearInverseConfig(window=40))
    for d in motions(rng, 39):
        model.observe(None, None, J2 @ d, d)
    np.testing.assert_allclose(model.command(None, None, J1 @ old[-1]), old[-1], atol=1e-6)
    model.observe(None, None, J2 @ np.full(N_ROBOT, 0.005), np.full(N_ROBOT, 0.005))
    pinv = np.linalg.pinv(J2)
    np.testing.assert_allclose(model.A, pinv, atol=1e-4 * np.abs(pinv).max())
    assert np.abs(model.command(None, None, J1 @ old[-1]) - old[-1]).max() > 1e-3
    before = model.A.copy()
    model.observe(None, None, J1 @ np.full(N_ROBOT, 1e-4), np.full(N_ROBOT, 1e-4))  # |du| < 1 mm
    np.testing.assert_array_equal(model.A, before)


def test_fit_keeps_only_the_last_window_samples(rng):
    J1, J2 = plant(rng), plant(rng)
    du1, du2 = motions(rng, 50), motions(rng, 30)
    model = LinearInverseModel(LinearInverseConfig(window=30))
    model.fit(ExplorationBatch.from_differences(np.vstack([du1 @ J1.T, du2 @ J2.T]), np.vstack([du1, du2])))
    np.testing.assert_allclose(model.A @ J2, np.eye(N_ROBOT), atol=1e-4)


def test_fewer_pairs_than_features_still_fit(rng):
    """The ridge determines A from any number of pairs: 3 pairs of 24 components are reproduced."""
    J, du = plant(rng), motions(rng, 3)
    model = fitted(J, du)
    np.testing.assert_allclose([model.command(None, None, J @ d) for d in du], du, atol=1e-7)


def test_before_fit_not_fitted():
    model = LinearInverseModel()
    with pytest.raises(NotFitted):
        model.command(None, None, np.zeros(M_FEAT))
    with pytest.raises(NotFitted):
        model.observe(None, None, np.zeros(M_FEAT), np.zeros(N_ROBOT))


@pytest.mark.parametrize("field, value", [("window", 1), ("window", 2.5), ("min_motion", -1.0),
                                          ("ridge", 0.0), ("ridge", float("nan")), ("window", True)])
def test_bad_config_is_typed(field, value):
    with pytest.raises(BadInput, match=f"lm.{field}"):
        LinearInverseConfig(**{field: value})


def test_bad_input_is_typed_and_leaves_the_model(rng):
    J = plant(rng)
    model = fitted(J, motions(rng, 60))
    A = model.A.copy()
    bad = [
        lambda: model.fit((J @ np.ones(N_ROBOT), np.ones(N_ROBOT))),  # not a batch
        lambda: model.fit(ExplorationBatch.from_differences(np.zeros((40, M_FEAT)), motions(rng, 40))),  # ds = 0
        lambda: model.fit(ExplorationBatch.from_differences(np.full((40, M_FEAT), 1e200), motions(rng, 40))),
        lambda: model.command(None, None, np.zeros(M_FEAT + 1)),
        lambda: model.command(None, None, np.full(M_FEAT, np.nan)),
        lambda: model.command(None, None, "abc"),
        lambda: model.observe(None, None, np.zeros(M_FEAT), np.zeros(N_ROBOT + 1)),
        lambda: model.observe(None, None, np.full(M_FEAT, np.inf), np.full(N_ROBOT, 0.01)),
        lambda: model.observe(None, None, np.full(M_FEAT, 1e200), np.full(N_ROBOT, 0.01)),
    ]
    for call in bad:
        with pytest.raises(BadInput):
            call()
    np.testing.assert_array_equal(model.A, A)


def test_the_online_dnn_predicts_a_noisy_nonlinear_plant_better_than_lm_after_200_samples():
    """Issue 6: ds = 1.5 J du + 20 Q (du * du) + 2 mm noise; both fitted on 100 exploration pairs, then
    200 online pairs: the DNN (linear activations, 000's default) keeps all of them in its replay
    buffer, LM its 60-pair window, and the DNN's held-out inverse error ends below LM's."""
    from shapeservo.models.dnn import DnnInverseModel

    rng = np.random.default_rng(7)
    J, Q = rng.normal(size=(30, 6)), rng.normal(size=(30, 6))

    def plant(du):
        return du @ (1.5 * J).T + 20.0 * (du * du) @ Q.T + rng.normal(0.0, 0.002, (len(du), 30))

    explore = rng.uniform(-0.01, 0.01, (100, 6))
    batch = ExplorationBatch.from_differences(plant(explore), explore)
    dnn, lm = DnnInverseModel(), LinearInverseModel()
    dnn.fit(batch)
    lm.fit(batch)
    for du in rng.uniform(-0.01, 0.01, (200, 6)):
        ds = plant(du[None])[0]
        dnn.observe(None, None, ds, du)
        lm.observe(None, None, ds, du)
    held = rng.uniform(-0.01, 0.01, (100, 6))
    ds_held = plant(held)

    def error(model):
        out = np.array([model.command(None, None, d) for d in ds_held])
        return float(np.linalg.norm(out - held) / np.linalg.norm(held))

    assert error(dnn) < error(lm)
