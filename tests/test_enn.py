"""The online neural Jacobian estimator (001's ENN baseline) on analytic plants: it starts at the
linear fit, online updates learn a state-dependent Jacobian the linear fit cannot, it is seeded,
a divergent update is undone, and bad input is typed."""

import numpy as np
import pytest
import torch

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.enn import EnnConfig, EnnJacobian
from shapeservo.models.jacobian import least_squares_jacobian
from shapeservo.types import ExplorationBatch

M_FEAT, N_ROBOT = 6, 3


class Plant:
    """s = f(q) = J0 q + B (q * q) / 2, so J(q) = J0 + B diag(q): (6, 3), about +-60 % over |q| < 0.3."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.J0 = rng.normal(size=(M_FEAT, N_ROBOT))
        self.B = 2.0 * rng.normal(size=(M_FEAT, N_ROBOT))

    def s(self, q: np.ndarray) -> np.ndarray:
        return q @ self.J0.T + 0.5 * (q * q) @ self.B.T


def exploration(rng, plant, k=100, amplitude=0.1):
    """k settled states of random motion within ``amplitude`` of q = 0."""
    q = np.vstack([np.zeros(N_ROBOT), rng.uniform(-amplitude, amplitude, (k, N_ROBOT))])
    return ExplorationBatch(s=plant.s(q), q=q)


def fitted(rng, plant, cfg=None):
    model = EnnJacobian(cfg)
    model.fit(exploration(rng, plant))
    return model


def weights(model):
    return torch.nn.utils.parameters_to_vector(model._nn.params).detach().clone()


def prediction_error(jacobian, plant, q, du):
    """||ds_i - J(s_i, q_i) du_i|| over ||ds_i||, all pairs, at the midpoints q (k, 3) of motions du (k, 3)."""
    ds = plant.s(q + du / 2) - plant.s(q - du / 2)
    pred = np.array([jacobian(plant.s(qi), qi) @ d for qi, d in zip(q, du)])
    return float(np.linalg.norm(ds - pred) / np.linalg.norm(ds))


def servo_walk(rng, plant, model, steps, reach=0.3):
    """``steps`` observes of motions towards random targets in |q| < reach (a new one every 20),
    up to 2 cm per axis plus noise. -> their (ds, du) pairs."""
    q, pairs = np.zeros(N_ROBOT), []
    for i in range(steps):
        if i % 20 == 0:
            target = rng.uniform(-reach, reach, N_ROBOT)
        du = np.clip(0.2 * (target - q), -0.02, 0.02) + rng.uniform(-0.005, 0.005, N_ROBOT)
        ds = plant.s(q + du) - plant.s(q)
        q = q + du
        model.observe(plant.s(q), q, ds, du)
        pairs.append((ds, du))
    return pairs


def test_online_updates_learn_the_state_dependence(rng):
    """Explored within 0.1 of the start, then 500 observes over |q| < 0.3 where J varies about
    +-60 %: on 200 held-out (state, du) pairs there the ENN's relative prediction error is below
    a third of the exploration's least-squares fit (measured 0.043 against 0.251, ratio 0.17;
    0.12 after the fit alone) and of the best constant Jacobian, the least-squares fit to every
    pair it saw (0.252)."""
    plant = Plant(rng)
    batch = exploration(rng, plant)
    model = EnnJacobian()
    model.fit(batch)
    q, du = rng.uniform(-0.3, 0.3, (200, N_ROBOT)), rng.uniform(-0.01, 0.01, (200, N_ROBOT))
    linear = least_squares_jacobian(batch.ds, batch.du)
    pairs = servo_walk(rng, plant, model, 500)
    every = least_squares_jacobian(np.vstack([batch.ds, [p[0] for p in pairs]]),
                                   np.vstack([batch.du, [p[1] for p in pairs]]))
    err_linear = prediction_error(lambda s, q: linear, plant, q, du)
    err_every = prediction_error(lambda s, q: every, plant, q, du)
    err_enn = prediction_error(model.jacobian, plant, q, du)
    print(f"\nenn: held-out prediction error {err_enn:.3f} after 500 observes, least squares {err_linear:.3f} "
          f"(exploration), {err_every:.3f} (every pair); ratio {err_enn / err_linear:.2f}")
    assert err_enn < err_linear / 3
    assert err_enn < err_every / 3


def test_starts_at_the_least_squares_fit(rng):
    """With no training epochs J(s, q) is the exploration's least-squares Jacobian (ridge 1e-6
    relative to the motions' mean energy per axis) at every state, to float32 precision."""
    plant = Plant(rng)
    batch = exploration(rng, plant)
    model = EnnJacobian(EnnConfig(fit_epochs=0))
    model.fit(batch)
    want = least_squares_jacobian(batch.ds, batch.du, 1e-6 * np.sum(batch.du**2) / N_ROBOT)
    for q in (np.zeros(N_ROBOT), np.full(N_ROBOT, 0.5)):
        out = model.jacobian(plant.s(q), q)
        assert out.shape == (M_FEAT, N_ROBOT) and out.dtype == np.float64
        np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-6 * np.abs(want).max())


def test_fit_training_lowers_the_exploration_error(rng):
    """50 epochs on the exploration pairs fit them far better than the linear start (relative
    error measured 0.0027 against 0.039)."""
    plant = Plant(rng)
    batch = exploration(rng, plant)
    mid = (batch.q[:-1] + batch.q[1:]) / 2

    def train_error(model):
        pred = np.array([model.jacobian(plant.s(q), q) @ d for q, d in zip(mid, batch.du)])
        return float(np.linalg.norm(batch.ds - pred) / np.linalg.norm(batch.ds))

    start, trained = EnnJacobian(EnnConfig(fit_epochs=0)), EnnJacobian(EnnConfig(fit_epochs=50))
    start.fit(batch)
    trained.fit(batch)
    assert train_error(trained) < 0.2 * train_error(start)


def test_same_seed_same_weights_different_seed_different(rng):
    plant = Plant(rng)
    batch = exploration(rng, plant)
    probe_q = np.full(N_ROBOT, 0.05)

    def run(seed):
        model = EnnJacobian(EnnConfig(seed=seed, fit_epochs=5))
        model.fit(batch)
        servo_walk(np.random.default_rng(9), plant, model, 10)
        return weights(model), model.jacobian(plant.s(probe_q), probe_q)

    (w0, j0), (w0b, j0b), (w1, j1) = run(0), run(0), run(1)
    assert torch.equal(w0, w0b)
    np.testing.assert_array_equal(j0, j0b)
    assert not torch.equal(w0, w1)
    assert np.abs(j0 - j1).max() > 1e-6


def test_command_inverts_the_estimate(rng):
    plant = Plant(rng)
    model = fitted(rng, plant, EnnConfig(fit_epochs=5, damping=1e-9))
    q = np.full(N_ROBOT, 0.05)
    du = rng.uniform(-0.01, 0.01, N_ROBOT)
    J = model.jacobian(plant.s(q), q)
    out = model.command(plant.s(q), q, J @ du)
    assert out.shape == (N_ROBOT,) and out.dtype == np.float64
    np.testing.assert_allclose(out, du, atol=1e-6)


def test_replay_buffer_is_bounded_and_tiny_motions_are_skipped(rng):
    plant = Plant(rng)
    model = fitted(rng, plant, EnnConfig(buffer=40, fit_epochs=2))
    assert model._nn.count == 40  # the exploration's newest 40 pairs
    before = weights(model)
    q = np.zeros(N_ROBOT)
    model.observe(plant.s(q), q, rng.normal(size=M_FEAT), np.full(N_ROBOT, 1e-4))  # |du| < 1 mm
    assert torch.equal(weights(model), before)
    servo_walk(rng, plant, model, 50)
    assert model._nn.count == 40
    assert not torch.equal(weights(model), before)


def test_divergent_update_raises_and_restores_the_weights(rng):
    """A pair finite in float32 whose loss overflows: BadInput, and weights, buffer and Jacobian
    stay as they were; the model keeps learning after it."""
    plant = Plant(rng)
    model = fitted(rng, plant, EnnConfig(fit_epochs=2))
    q = np.full(N_ROBOT, 0.05)
    before_w, before_j, before_n = weights(model), model.jacobian(plant.s(q), q), model._nn.count
    before_buf = model._nn.ds.clone()
    with pytest.raises(BadInput, match="restored"):
        model.observe(plant.s(q), q, np.full(M_FEAT, 1e30), np.full(N_ROBOT, 0.01))
    assert torch.equal(weights(model), before_w)
    assert model._nn.count == before_n and torch.equal(model._nn.ds, before_buf)
    np.testing.assert_array_equal(model.jacobian(plant.s(q), q), before_j)
    servo_walk(rng, plant, model, 3)
    assert np.all(np.isfinite(model.jacobian(plant.s(q), q)))


def test_not_fitted_before_fit():
    model = EnnJacobian()
    s, q = np.zeros(M_FEAT), np.zeros(N_ROBOT)
    for call in (lambda: model.jacobian(s, q), lambda: model.command(s, q, s),
                 lambda: model.observe(s, q, s, np.full(N_ROBOT, 0.01))):
        with pytest.raises(NotFitted):
            call()


@pytest.mark.parametrize("call", [
    lambda m, s, q: m.jacobian(s[:-1], q),
    lambda m, s, q: m.jacobian(s, np.full_like(q, np.nan)),
    lambda m, s, q: m.jacobian(s, np.full_like(q, 1e300)),
    lambda m, s, q: m.command(s, q, np.zeros(M_FEAT + 1)),
    lambda m, s, q: m.command(s, q, np.full(M_FEAT, np.inf)),
    lambda m, s, q: m.observe(s, q, np.zeros(M_FEAT + 1), np.full(N_ROBOT, 0.01)),
    lambda m, s, q: m.observe(s, q, np.zeros(M_FEAT), np.full(N_ROBOT - 1, 0.01)),
    lambda m, s, q: m.observe(s, q, np.full(M_FEAT, np.nan), np.full(N_ROBOT, 0.01)),
    lambda m, s, q: m.observe(s, q, np.full(M_FEAT, 1e300), np.full(N_ROBOT, 0.01)),
    lambda m, s, q: m.observe(s, q, np.zeros(M_FEAT), np.full(N_ROBOT, np.inf)),
    lambda m, s, q: m.fit((np.zeros((5, M_FEAT)), np.zeros((5, N_ROBOT)))),
    lambda m, s, q: m.fit(ExplorationBatch(s=np.full((3, M_FEAT), 1e308) * [[-1], [1], [-1]],
                                           q=np.zeros((3, N_ROBOT)))),
    lambda m, s, q: m.fit(ExplorationBatch(s=np.zeros((2, M_FEAT)), q=np.zeros((2, N_ROBOT)))),  # 1 pair, 3 axes
])
def test_bad_inputs_raise_bad_input(rng, call):
    plant = Plant(rng)
    model = fitted(rng, plant, EnnConfig(fit_epochs=2))
    q = np.full(N_ROBOT, 0.05)
    before_w, before_j = weights(model), model.jacobian(plant.s(q), q)
    with pytest.raises(BadInput):
        call(model, plant.s(q), q)
    assert torch.equal(weights(model), before_w)
    np.testing.assert_array_equal(model.jacobian(plant.s(q), q), before_j)


@pytest.mark.parametrize("field", [
    {"layers": ()}, {"layers": (32, 0)}, {"layers": [32, 32]}, {"layers": (8.5,)}, {"lr": 0.0},
    {"lr": float("nan")}, {"fit_epochs": -1}, {"batch_size": 0}, {"buffer": 0}, {"steps_per_observe": -1},
    {"ridge": -1.0}, {"min_motion": -1.0}, {"damping": -1.0}, {"seed": -1}, {"seed": True},
])
def test_config_is_validated(field):
    with pytest.raises(BadInput):
        EnnConfig(**field)
