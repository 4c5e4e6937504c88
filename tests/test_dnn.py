"""The online DNN inverse model (000 V) on analytic plants: a linear one it can invert exactly, a
nonlinear one whose online updates must lower its error, and the typed errors of bad input."""

import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models import dnn as dnn_module
from shapeservo.models.dnn import DnnConfig, DnnInverseModel
from shapeservo.types import ExplorationBatch

M_FEAT, N_ROBOT = 30, 6


@pytest.fixture
def J(rng):
    """The plant's Jacobian, ds = J du: (30, 6)."""
    return rng.normal(size=(M_FEAT, N_ROBOT))


def motions(rng, k):
    """k random robot velocities (k, 6) of up to 1 cm per axis, as a random exploration moves."""
    return rng.uniform(-0.01, 0.01, size=(k, N_ROBOT))


def fitted(J, rng, cfg=None):
    """A model fitted on 100 exploration samples of the linear plant ds = J du."""
    du = motions(rng, 100)
    model = DnnInverseModel(cfg)
    model.fit(ExplorationBatch.from_differences(du @ J.T, du))
    return model


def weights(model):
    return model._nn.w.clone()


def inverse_error(model, ds, du):
    """Relative error ||command(ds_i) - du_i|| / ||du_i|| over the held-out pairs ds (k, 30), du (k, 6)."""
    out = np.array([model.command(None, None, d) for d in ds])
    return float(np.linalg.norm(out - du) / np.linalg.norm(du))


def test_fit_recovers_the_inverse_of_a_linear_plant(J, rng):
    """Linear activations can represent J^+ exactly on the range of J: after the fit on 100
    samples, command(J du*) is du* within 5 % (measured 1.5 %)."""
    model = fitted(J, rng)
    want = motions(rng, 50)
    assert inverse_error(model, want @ J.T, want) < 0.05
    out = model.command(None, None, J @ want[0])
    assert out.dtype == np.float64 and out.shape == (N_ROBOT,)


def test_same_seed_same_commands_different_seed_different(J, rng):
    du = motions(rng, 100)
    batch = ExplorationBatch.from_differences(du @ J.T, du)
    online = motions(rng, 10)
    probe = J @ motions(rng, 1)[0]

    def run(seed):
        model = DnnInverseModel(DnnConfig(seed=seed, fit_epochs=30))
        model.fit(batch)
        for d in online:
            model.observe(None, None, J @ d, d)
        return weights(model), model.command(None, None, probe)

    (w0, c0), (w0b, c0b), (w1, c1) = run(0), run(0), run(1)
    assert torch.equal(w0, w0b)
    np.testing.assert_array_equal(c0, c0b)
    assert not torch.equal(w0, w1)
    assert np.abs(c0 - c1).max() > 1e-6


@pytest.mark.parametrize("activation", ["linear", "relu"])
def test_online_updates_reduce_the_error_on_a_nonlinear_plant(J, rng, activation):
    """Fitted on the linear plant ds = J du, then run on a stiffer nonlinear one,
    ds = 1.5 J du + 20 Q (du * du) (the quadratic term about 10 % of the linear one): 300 observes
    at least halve the inverse model's error on held-out motions of the new plant."""
    Q = rng.normal(size=(M_FEAT, N_ROBOT))

    def plant(du):
        return du @ (1.5 * J).T + 20.0 * (du * du) @ Q.T

    model = fitted(J, rng, DnnConfig(activation=activation))
    held_out = motions(rng, 50)
    before = inverse_error(model, plant(held_out), held_out)
    for du in motions(rng, 300):
        model.observe(None, None, plant(du[None])[0], du)
    after = inverse_error(model, plant(held_out), held_out)
    print(f"\n{activation}: inverse error on the nonlinear plant {before:.3f} before, {after:.3f} after 300 observes")
    assert after < 0.5 * before


@pytest.mark.parametrize("activation", ["linear", "relu"])
def test_written_out_steps_are_autograd_and_torch_rmsprop_bit_for_bit(rng, activation):
    """The network's forward, backward and RMSProp update without autograd: eight steps on random
    minibatches give exactly (torch.equal) the weights that torch.nn.Linear layers under the same
    seed, mse_loss, backward() and torch.optim.RMSprop give, and the same outputs."""
    from shapeservo.models.dnn import _Network

    cfg = DnnConfig(activation=activation, seed=7)
    net = _Network(cfg, M_FEAT, N_ROBOT, 1.0, np.ones(N_ROBOT))
    torch.manual_seed(7)
    sizes = (M_FEAT, *cfg.layers, N_ROBOT)
    modules = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        modules.append(torch.nn.Linear(a, b))
        if activation == "relu" and i < len(sizes) - 2:
            modules.append(torch.nn.ReLU())
    reference = torch.nn.Sequential(*modules)
    optim = torch.optim.RMSprop(reference.parameters(), lr=cfg.lr)
    for _ in range(8):
        x = torch.from_numpy(rng.normal(size=(cfg.batch_size, M_FEAT)).astype(np.float32))
        y = torch.from_numpy(rng.normal(size=(cfg.batch_size, N_ROBOT)).astype(np.float32))
        optim.zero_grad()
        torch.nn.functional.mse_loss(reference(x), y).backward()
        optim.step()
        net.step(x, y)
        assert torch.equal(net.w, torch.nn.utils.parameters_to_vector(reference.parameters()).detach())
    with torch.no_grad():
        assert torch.equal(net.forward(x), reference(x))


def test_relu_network_gives_finite_commands(J, rng):
    model = fitted(J, rng, DnnConfig(activation="relu", layers=(16,)))
    out = model.command(None, None, J @ motions(rng, 1)[0])
    assert out.shape == (N_ROBOT,) and np.all(np.isfinite(out))
    assert np.all(np.isfinite(model.command(None, None, np.zeros(M_FEAT))))


def test_replay_buffer_is_bounded_and_tiny_motions_are_skipped(J, rng):
    model = fitted(J, rng, DnnConfig(buffer=40, fit_epochs=5))
    assert model._nn.count == 40  # the exploration's newest 40 pairs
    before = weights(model)
    model.observe(None, None, rng.normal(size=M_FEAT), np.full(N_ROBOT, 1e-5))
    assert torch.equal(weights(model), before)
    for d in motions(rng, 50):
        model.observe(None, None, J @ d, d)
    assert model._nn.count == 40
    assert not torch.equal(weights(model), before)


def test_divergent_update_raises_and_restores_the_weights(J, rng):
    """A pair finite in float32 whose loss overflows: BadInput, and weights, buffer and commands
    stay as they were."""
    model = fitted(J, rng, DnnConfig(fit_epochs=5))
    probe = J @ motions(rng, 1)[0]
    before_w, before_c, before_n = weights(model), model.command(None, None, probe), model._nn.count
    before_rms = model._nn.square_avg.clone()
    with pytest.raises(BadInput, match="restored"):
        model.observe(None, None, np.full(M_FEAT, 1e30), np.full(N_ROBOT, 0.01))
    assert torch.equal(weights(model), before_w) and torch.equal(model._nn.square_avg, before_rms)
    assert model._nn.count == before_n
    np.testing.assert_array_equal(model.command(None, None, probe), before_c)
    d = motions(rng, 1)[0]
    model.observe(None, None, J @ d, d)  # and it keeps learning
    assert np.all(np.isfinite(model.command(None, None, probe)))


def test_not_fitted_before_fit():
    model = DnnInverseModel()
    with pytest.raises(NotFitted):
        model.command(None, None, np.zeros(M_FEAT))
    with pytest.raises(NotFitted):
        model.observe(None, None, np.zeros(M_FEAT), np.full(N_ROBOT, 0.01))


@pytest.mark.parametrize("call", [
    lambda m: m.observe(None, None, np.zeros(M_FEAT + 1), np.full(N_ROBOT, 0.01)),
    lambda m: m.observe(None, None, np.zeros(M_FEAT), np.full(N_ROBOT - 1, 0.01)),
    lambda m: m.observe(None, None, np.full(M_FEAT, np.nan), np.full(N_ROBOT, 0.01)),
    lambda m: m.observe(None, None, np.zeros(M_FEAT), np.full(N_ROBOT, np.inf)),
    lambda m: m.observe(None, None, np.full(M_FEAT, 1e300), np.full(N_ROBOT, 0.01)),
    lambda m: m.command(None, None, np.zeros(M_FEAT - 1)),
    lambda m: m.command(None, None, np.full(M_FEAT, np.nan)),
    lambda m: m.command(None, None, np.full(M_FEAT, 1e300)),
    lambda m: m.fit((np.zeros((5, M_FEAT)), np.zeros((5, N_ROBOT)))),
    lambda m: m.fit(ExplorationBatch(s=np.full((3, M_FEAT), 1e308) * [[-1], [1], [-1]], q=np.zeros((3, N_ROBOT)))),
])
def test_bad_inputs_raise_bad_input(J, rng, call):
    model = fitted(J, rng, DnnConfig(fit_epochs=2))
    probe = J @ motions(rng, 1)[0]
    before = model.command(None, None, probe)
    with pytest.raises(BadInput):
        call(model)
    np.testing.assert_array_equal(model.command(None, None, probe), before)


@pytest.mark.parametrize("field", [
    {"layers": ()}, {"layers": (16, 0)}, {"layers": [16, 8]}, {"layers": (16.5,)}, {"activation": "tanh"},
    {"lr": 0.0}, {"lr": float("nan")}, {"fit_epochs": 0}, {"batch_size": 0}, {"buffer": 0},
    {"steps_per_observe": -1}, {"min_motion": -1.0}, {"seed": -1}, {"seed": True},
])
def test_config_is_validated(field):
    with pytest.raises(BadInput):
        DnnConfig(**field)


def test_importing_shapeservo_does_not_import_torch():
    code = "import sys, shapeservo, shapeservo.models, shapeservo.registry; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_observe_and_command_time_is_printed(J, rng):
    """Per-tick cost of one observe plus one command, printed (pytest -s), never asserted."""
    model = fitted(J, rng, DnnConfig(fit_epochs=5))
    times = []
    for d in motions(rng, 200):
        start = time.perf_counter()
        model.observe(None, None, J @ d, d)
        model.command(None, None, J @ d)
        times.append(time.perf_counter() - start)
    print(f"\ndnn observe+command: median {1e3 * np.median(times):.2f} ms, "
          f"90th percentile {1e3 * np.percentile(times, 90):.2f} ms over {len(times)} ticks")


def test_calls_run_on_one_torch_thread_and_leave_the_callers_count(J, rng, monkeypatch):
    """fit, observe and command run torch with one intra-op thread (its second only spins against
    the loop's Open3D stages) and give the caller back its own count, also when they raise."""
    seen = []
    real_step = dnn_module._Network.step

    def step(self, x, y):
        seen.append(torch.get_num_threads())
        return real_step(self, x, y)

    monkeypatch.setattr(dnn_module._Network, "step", step)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        model = fitted(J, rng)
        du = motions(rng, 1)[0]
        model.observe(None, None, J @ du, du)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
        with pytest.raises(BadInput):
            model.command(None, None, np.full(M_FEAT, np.nan))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
