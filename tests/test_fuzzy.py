"""The adaptive fuzzy Jacobian estimator (001 IV-B) on analytic plants: its basis functions are
(16)-(17), it starts at the linear fit, its update law (30) converges to the plant's Jacobian and
stays bounded with leakage, and bad input is typed."""

import numpy as np
import pytest
from sklearn.cluster import KMeans

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.fuzzy import FuzzyConfig, FuzzyJacobian
from shapeservo.models.jacobian import least_squares_jacobian
from shapeservo.types import ExplorationBatch

M_FEAT, N_ROBOT = 12, 6


@pytest.fixture
def J(rng):
    """The plant's Jacobian, ds = J du: (12, 6)."""
    return rng.normal(size=(M_FEAT, N_ROBOT))


def exploration(rng, J, k=100, amplitude=0.02):
    """001 V-D: k settled states of random motion within ``amplitude`` of a start (s0, q0), with
    s - s0 = J (q - q0). -> the batch and the start."""
    q0 = rng.uniform(-0.5, 0.5, N_ROBOT)
    s0 = rng.normal(size=len(J))
    q = np.vstack([q0, q0 + rng.uniform(-amplitude, amplitude, (k, N_ROBOT))])
    return ExplorationBatch(s=s0 + (q - q0) @ J.T, q=q), s0, q0


def fitted(rng, J, cfg=None):
    batch, s0, q0 = exploration(rng, J)
    model = FuzzyJacobian(cfg)
    model.fit(batch)
    return model, s0, q0


def motion(rng, q, q0):
    """A random motion du (6,) of up to 1 cm per axis, pulled back towards q0 (the walk stays near
    the explored region as a servo's would)."""
    return rng.uniform(-0.01, 0.01, N_ROBOT) - 0.05 * (q - q0)


def test_estimate_converges_to_the_plant_jacobian(J, rng):
    """Fitted on an exploration of a different plant J' = J + 0.3 N(0, 1) (initial relative error
    measured 0.26), then 500 motions of the true plant with q += du, s += J du: the relative error
    ||J-hat(s, q) - J|| / ||J|| falls below 0.05 (measured 0.0097 at the end, 0.017 after 50
    motions), and its mean over the last 100 motions is below a tenth of that over the first 10."""
    model, s, q = fitted(rng, J + 0.3 * rng.normal(size=J.shape))
    q0 = q.copy()
    errors = []
    for _ in range(500):
        du = motion(rng, q, q0)
        q, s = q + du, s + J @ du
        model.observe(s, q, J @ du, du)
        errors.append(np.linalg.norm(model.jacobian(s, q) - J) / np.linalg.norm(J))
    print(f"\nfuzzy: relative Jacobian error {errors[0]:.3f} after 1 motion, {errors[49]:.4f} after 50, "
          f"{errors[-1]:.4f} after 500")
    assert errors[-1] < 0.05
    assert np.mean(errors[-100:]) < 0.1 * np.mean(errors[:10])


def test_starts_at_the_least_squares_fit(J, rng):
    """Before any observe J-hat is the batch's least-squares Jacobian at every state (ridge 1e-6
    relative to the motions' mean energy per axis)."""
    batch, s0, q0 = exploration(rng, J + 0.3 * rng.normal(size=J.shape))
    model = FuzzyJacobian()
    model.fit(batch)
    want = least_squares_jacobian(batch.ds, batch.du, 1e-6 * np.sum(batch.du**2) / N_ROBOT)
    for s, q in [(s0, q0), (s0 + 1.0, q0 - 0.3)]:
        np.testing.assert_allclose(model.jacobian(s, q), want, rtol=1e-12, atol=1e-12)
    assert model.W.shape == (9, M_FEAT, N_ROBOT)


def test_phi_is_the_normalised_product_of_gaussian_memberships(J, rng):
    """phi (9,) is positive, sums to 1 and equals (16)-(17) evaluated directly (standardised
    state z, centres c, common width b); near a centre its own rule dominates."""
    model, s0, q0 = fitted(rng, J)
    for s, q in [(s0, q0), (s0 + 0.01, q0 - 0.01)]:
        phi = model.phi(s, q)
        z = (np.concatenate([s, q]) - model._mean) / model._scale
        mu = np.exp(-(((z - model.centres) / model.width) ** 2))  # (rules, m + n) memberships (17)
        direct = mu.prod(axis=1) / mu.prod(axis=1).sum()  # (16)
        assert phi.shape == (9,) and np.all(phi > 0)
        assert phi.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(phi, direct, rtol=1e-9)
    centre = model.centres[3] * model._scale + model._mean
    assert np.argmax(model.phi(centre[:M_FEAT], centre[M_FEAT:])) == 3


def test_phi_of_a_long_state_does_not_underflow(rng):
    """m = 600: the product of 606 memberships (16) underflows to 0 / 0 at a state off the
    explored region; the log-sum-exp form stays a finite partition of unity."""
    J = rng.normal(size=(600, N_ROBOT))
    model, s0, q0 = fitted(rng, J, FuzzyConfig(n_init=1))
    s, q = s0 + 3.0 * rng.normal(size=600), q0 + 0.1
    z = (np.concatenate([s, q]) - model._mean) / model._scale
    with np.errstate(under="ignore"):
        assert np.all(np.exp(-(((z - model.centres) / model.width) ** 2)).prod(axis=1) == 0.0)
    phi = model.phi(s, q)
    assert np.all(np.isfinite(phi)) and phi.sum() == pytest.approx(1.0)


def test_centres_are_kmeans_of_the_standardised_states(J, rng):
    """The centres are scikit-learn's K-means (random_state = seed) on the states standardised by
    their mean and std, so the same seed gives the same centres; the width is width_factor times
    the mean distance from each centre to its nearest other centre."""
    batch, _, _ = exploration(rng, J)
    model = FuzzyJacobian(FuzzyConfig(seed=3))
    model.fit(batch)
    delta = np.hstack([batch.s, batch.q])
    z = (delta - delta.mean(axis=0)) / delta.std(axis=0)
    want = KMeans(n_clusters=9, n_init=10, random_state=3).fit(z).cluster_centers_
    np.testing.assert_allclose(model.centres, want, atol=1e-10)
    gaps = np.linalg.norm(want[:, None] - want[None], axis=2) + np.diag(np.full(9, np.inf))
    assert model.width == pytest.approx(1.5 * gaps.min(axis=1).mean())
    again = FuzzyJacobian(FuzzyConfig(seed=3))
    again.fit(batch)
    np.testing.assert_array_equal(again.centres, model.centres)
    other = FuzzyJacobian(FuzzyConfig(seed=4, n_init=1))
    other.fit(batch)
    assert not np.allclose(np.sort(other.centres, axis=0), np.sort(model.centres, axis=0))


def test_a_component_without_spread_gets_scale_one(J, rng):
    """A q axis the exploration never moved: scale 1, and phi stays finite."""
    batch, s0, q0 = exploration(rng, J)
    q = batch.q.copy()
    q[:, 2] = q0[2]
    model = FuzzyJacobian()
    model.fit(ExplorationBatch(s=batch.s, q=q))
    assert model._scale[M_FEAT + 2] == 1.0
    assert np.all(np.isfinite(model.phi(s0, q0)))


def test_one_prediction_step_removes_the_gain_of_the_error(J, rng):
    """Normalised LMS with leakage 0: after one observe the prediction error of that motion, at
    the same midpoint, is (1 - gain) of what it was, for motions of 1 mm and of 1 m alike."""
    model, s0, q0 = fitted(rng, J + 0.3 * rng.normal(size=J.shape), FuzzyConfig(leakage=0.0, gain=0.5))
    for size in (1e-3, 1.0):
        du = size * rng.uniform(-1, 1, N_ROBOT)
        s, q = s0 + J @ du, q0 + du
        mid_s, mid_q = s - J @ du / 2, q - du / 2
        before = np.linalg.norm(J @ du - model.jacobian(mid_s, mid_q) @ du)
        model.observe(s, q, J @ du, du)
        after = np.linalg.norm(J @ du - model.jacobian(mid_s, mid_q) @ du)
        assert after == pytest.approx(0.5 * before, rel=1e-6)


def test_funnel_signal_moves_the_weights_along_phi_du_sigma(J, rng):
    """signal="funnel": W_j changes by funnel_gain phi_j sigma du^T, (30) for the controller's
    sigma, whatever ds; without an error_signal it falls back to the prediction error."""
    cfg = FuzzyConfig(signal="funnel", leakage=0.0, gain=0.5, funnel_gain=2.0)
    model, s0, q0 = fitted(rng, J, cfg)
    du = rng.uniform(-0.01, 0.01, N_ROBOT)
    s, q = s0 + J @ du, q0 + du
    sigma = rng.normal(size=M_FEAT)
    phi = model.phi(s - J @ du / 2, q - du / 2)
    before = model.W.copy()
    model.error_signal = sigma
    model.observe(s, q, J @ du, du)
    want = 2.0 * phi[:, None, None] * np.outer(sigma, du)
    np.testing.assert_allclose(model.W - before, want, rtol=1e-9, atol=1e-12)

    batch = exploration(np.random.default_rng(5), J)[0]
    funnel, prediction = FuzzyJacobian(cfg), FuzzyJacobian(FuzzyConfig(leakage=0.0, gain=0.5))
    funnel.fit(batch)
    prediction.fit(batch)
    ds = J @ du + 0.01
    funnel.observe(s, q, ds, du)  # error_signal None: the prediction error
    prediction.observe(s, q, ds, du)
    np.testing.assert_array_equal(funnel.W, prediction.W)
    funnel.error_signal = np.zeros(M_FEAT + 1)
    with pytest.raises(BadInput):
        funnel.observe(s, q, ds, du)


def test_leakage_keeps_the_weights_bounded(J):
    """Under a persistent random error signal ||W|| obeys ||W_k+1|| <= (1 - eta) ||W_k|| + a, so it
    stays below max(||W_0||, a / eta) with a the largest step; without leakage it random-walks past
    that bound. With a zero signal W decays as (1 - eta)^k."""
    def run(leakage, signal_scale=1.0, steps=3000):
        cfg = FuzzyConfig(signal="funnel", leakage=leakage, funnel_gain=1e3)
        model, s, q = fitted(np.random.default_rng(7), J, cfg)
        walk = np.random.default_rng(8)
        start, norms, largest = np.linalg.norm(model.W), [], 0.0
        for _ in range(steps):
            du = walk.normal(size=N_ROBOT)
            du *= 0.01 / np.linalg.norm(du)
            q, s = q + du, s + J @ du
            sigma = walk.normal(size=M_FEAT)
            model.error_signal = signal_scale * sigma / np.linalg.norm(sigma)
            before = model.W * (1 - leakage)
            model.observe(s, q, J @ du, du)
            largest = max(largest, float(np.linalg.norm(model.W - before)))
            norms.append(np.linalg.norm(model.W))
        return start, np.array(norms), largest

    eta = 0.1
    start, norms, largest = run(eta)
    bound = max(start, largest / eta)
    assert norms.max() <= bound * (1 + 1e-9)
    _, free, _ = run(0.0)
    print(f"\nfuzzy: max ||W|| {norms.max():.0f} with leakage {eta} (bound {bound:.0f}), {free.max():.0f} without")
    assert free.max() > bound
    start, decay, _ = run(eta, signal_scale=0.0, steps=20)
    np.testing.assert_allclose(decay, start * (1 - eta) ** np.arange(1, 21), rtol=1e-9)


def test_command_inverts_the_estimate(J, rng):
    model, s0, q0 = fitted(rng, J, FuzzyConfig(damping=1e-9))
    du = rng.uniform(-0.01, 0.01, N_ROBOT)
    out = model.command(s0, q0, J @ du)
    assert out.shape == (N_ROBOT,) and out.dtype == np.float64
    np.testing.assert_allclose(out, du, atol=1e-6)


def test_tiny_motions_are_skipped(J, rng):
    model, s0, q0 = fitted(rng, J + 0.3 * rng.normal(size=J.shape))
    before = model.W.copy()
    model.observe(s0, q0, rng.normal(size=M_FEAT), np.full(N_ROBOT, 1e-4))  # |du| < 1 mm
    np.testing.assert_array_equal(model.W, before)


def test_non_finite_update_raises_and_the_weights_stay(J, rng):
    model, s0, q0 = fitted(rng, J, FuzzyConfig(signal="funnel", funnel_gain=1e10))
    before = model.W.copy()
    model.error_signal = np.full(M_FEAT, 1e308)
    with pytest.raises(BadInput, match="W stays"):
        model.observe(s0, q0, np.zeros(M_FEAT), np.full(N_ROBOT, 1e-3))
    np.testing.assert_array_equal(model.W, before)
    model.error_signal = None
    model.observe(s0, q0, J @ np.full(N_ROBOT, 0.01), np.full(N_ROBOT, 0.01))  # and it keeps learning
    assert np.all(np.isfinite(model.W)) and not np.array_equal(model.W, before)


def test_not_fitted_before_fit():
    model = FuzzyJacobian()
    for call in (lambda: model.jacobian(np.zeros(M_FEAT), np.zeros(N_ROBOT)),
                 lambda: model.command(np.zeros(M_FEAT), np.zeros(N_ROBOT), np.zeros(M_FEAT)),
                 lambda: model.observe(np.zeros(M_FEAT), np.zeros(N_ROBOT), np.zeros(M_FEAT), np.ones(N_ROBOT))):
        with pytest.raises(NotFitted):
            call()


@pytest.mark.parametrize("batch", [
    lambda rng, J: exploration(rng, J, k=7)[0],  # 8 states for 9 rules
    lambda rng, J: ExplorationBatch(s=np.ones((20, M_FEAT)), q=np.ones((20, N_ROBOT))),  # no motion
    lambda rng, J: ExplorationBatch(s=np.resize([0.0, 1.0], (20, 1)) * np.ones(M_FEAT),
                                    q=np.resize([0.0, 0.1], (20, 1)) * np.ones(N_ROBOT)),  # 2 distinct states
    lambda rng, J: (np.zeros((20, M_FEAT)), np.zeros((20, N_ROBOT))),
    lambda rng, J: ExplorationBatch(s=np.full((20, M_FEAT), 1e308) * np.resize([-1, 1], (20, 1)),
                                    q=rng.normal(size=(20, N_ROBOT))),
])
def test_bad_batches_raise_bad_input_and_keep_the_fit(J, rng, batch):
    model, s0, q0 = fitted(rng, J)
    before = model.jacobian(s0, q0)
    with pytest.raises(BadInput):
        model.fit(batch(rng, J))
    np.testing.assert_array_equal(model.jacobian(s0, q0), before)


@pytest.mark.parametrize("call", [
    lambda m, s, q: m.jacobian(s[:-1], q),
    lambda m, s, q: m.jacobian(s, np.append(q, 0.0)),
    lambda m, s, q: m.jacobian(np.full_like(s, np.nan), q),
    lambda m, s, q: m.jacobian(s, np.full_like(q, 1e300)),
    lambda m, s, q: m.command(s, q, np.zeros(M_FEAT - 1)),
    lambda m, s, q: m.command(s, q, np.full(M_FEAT, np.inf)),
    lambda m, s, q: m.observe(s, q, np.zeros(M_FEAT + 1), np.full(N_ROBOT, 0.01)),
    lambda m, s, q: m.observe(s, q, np.zeros(M_FEAT), np.full(N_ROBOT - 1, 0.01)),
    lambda m, s, q: m.observe(s, q, np.full(M_FEAT, np.nan), np.full(N_ROBOT, 0.01)),
    lambda m, s, q: m.observe(s, np.full_like(q, np.nan), np.zeros(M_FEAT), np.full(N_ROBOT, 0.01)),
    lambda m, s, q: m.observe(s, q, np.zeros(M_FEAT), np.full(N_ROBOT, 1e200)),
])
def test_bad_inputs_raise_bad_input(J, rng, call):
    model, s0, q0 = fitted(rng, J)
    before = model.W.copy()
    with pytest.raises(BadInput):
        call(model, s0, q0)
    np.testing.assert_array_equal(model.W, before)


@pytest.mark.parametrize("field", [
    {"rules": 1}, {"rules": 9.0}, {"width_factor": 0.0}, {"gain": 0.0}, {"gain": 1.5}, {"funnel_gain": 0.0},
    {"leakage": -1e-4}, {"leakage": float("nan")}, {"signal": "ppc"}, {"ridge": -1.0}, {"min_motion": -1.0},
    {"damping": -1.0}, {"n_init": 0}, {"seed": -1}, {"seed": True},
])
def test_config_is_validated(field):
    with pytest.raises(BadInput):
        FuzzyConfig(**field)
