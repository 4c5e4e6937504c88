"""The gain servo on an analytic linear plant s = J q: exponential convergence, saturation."""

import numpy as np
import pytest

from shapeservo.control import saturate
from shapeservo.control.gain_servo import GainServo, GainServoConfig
from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.broyden import BroydenConfig, BroydenJacobian
from shapeservo.types import ExplorationBatch


def plant_model(J):
    model = BroydenJacobian(BroydenConfig(damping=1e-9))
    du = np.random.default_rng(0).uniform(-0.01, 0.01, size=(40, J.shape[1]))
    model.fit(ExplorationBatch.from_differences(du @ J.T, du))
    return model


@pytest.mark.parametrize("gain", [0.5, 1.0, 3.0])
def test_converges_exponentially_on_linear_plant(rng, gain):
    J = rng.normal(size=(24, 6))
    q_goal = rng.uniform(-0.1, 0.1, size=6)
    s_goal = J @ q_goal
    q = np.zeros(6)
    ctrl = GainServo(GainServoConfig(gain=gain, max_speed=10.0))
    ctrl.reset(J @ q, s_goal, 0.0)
    model = plant_model(J)
    dt = 0.01
    errors = []
    for k in range(400):
        u = ctrl(J @ q, q, k * dt, model)
        q = q + u * dt
        errors.append(np.linalg.norm(J @ q - s_goal))
    assert np.all(np.diff(errors) <= 1e-12)
    # de/dt = -gain e: after 4 s the error is exp(-4 gain) of its start, up to the Euler step
    e0 = np.linalg.norm(s_goal)
    assert errors[-1] <= e0 * (1 - gain * dt) ** 400 * 1.01 + 1e-12


def test_saturation_bounds_every_command(rng):
    J = rng.normal(size=(24, 6))
    ctrl = GainServo(GainServoConfig(gain=5.0, max_speed=0.05))
    ctrl.reset(np.zeros(24), J @ np.full(6, 1.0), 0.0)
    u = ctrl(np.zeros(24), np.zeros(6), 0.0, plant_model(J))
    assert np.max(np.abs(u)) == pytest.approx(0.05)


def test_saturate_keeps_direction():
    u = np.array([0.2, -0.1, 0.0])
    np.testing.assert_allclose(saturate(u, 0.1), [0.1, -0.05, 0.0])
    np.testing.assert_array_equal(saturate(np.array([0.01, 0.0]), 0.1), [0.01, 0.0])


def test_controller_bad_input():
    ctrl = GainServo()
    with pytest.raises(NotFitted):
        ctrl(np.zeros(3), np.zeros(6), 0.0, None)
    ctrl.reset(np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(BadInput):
        ctrl(np.zeros(4), np.zeros(6), 0.0, None)
    with pytest.raises(BadInput):
        ctrl(np.array([np.nan, 0, 0]), np.zeros(6), 0.0, None)
    with pytest.raises(BadInput):
        GainServoConfig(gain=-1.0)


def test_dither_adds_a_seeded_bounded_excitation_that_every_reset_restarts(rng):
    J = rng.normal(size=(24, 6))
    model = plant_model(J)
    q_goal = rng.uniform(-0.01, 0.01, size=6)
    plain = GainServo(GainServoConfig(gain=1.0, max_speed=1.0))
    dithered = GainServo(GainServoConfig(gain=1.0, max_speed=1.0, dither=0.01, seed=3))

    def commands(ctrl):
        ctrl.reset(np.zeros(24), J @ q_goal, 0.0)
        return np.array([ctrl(np.zeros(24), np.zeros(6), 0.1 * k, model) for k in range(200)])

    base, first = commands(plain), commands(dithered)
    np.testing.assert_allclose(base, np.broadcast_to(q_goal, base.shape), atol=1e-6)  # no dither: u = J^+ e
    np.testing.assert_array_equal(commands(GainServo(GainServoConfig(gain=1.0, max_speed=1.0, seed=5))), base)
    offset = first - base
    assert np.max(np.abs(offset)) <= 0.01
    assert np.max(np.abs(offset)) > 0.009 and np.all(np.abs(offset.mean(axis=0)) < 0.002)  # spans its width, centred
    assert np.linalg.matrix_rank(offset) == 6  # every axis excited
    np.testing.assert_array_equal(commands(dithered), first)  # a reset restarts the same stream
    other = GainServo(GainServoConfig(gain=1.0, max_speed=1.0, dither=0.01, seed=4))
    assert not np.allclose(commands(other), first)
    capped = GainServo(GainServoConfig(gain=1.0, max_speed=0.012, dither=0.01))
    assert np.max(np.abs(commands(capped))) <= 0.012 + 1e-15  # the saturation still bounds the sum


@pytest.mark.parametrize("bad", [{"gain": float("inf")}, {"gain": 0.0}, {"max_speed": float("nan")},
                                 {"max_speed": "fast"}, {"dither": -0.01}, {"seed": -1}])
def test_config_checks_its_fields(bad):
    with pytest.raises(BadInput, match=next(iter(bad))):
        GainServoConfig(**bad)


def test_bad_q_goal_and_model_outputs_raise_bad_input(rng):
    J = rng.normal(size=(24, 6))
    ctrl = GainServo()
    with pytest.raises(BadInput, match="no components"):
        ctrl.reset(np.zeros(0), np.zeros(0), 0.0)
    with pytest.raises(BadInput, match="s0"):
        ctrl.reset(np.zeros(23), np.zeros(24), 0.0)
    with pytest.raises(NotFitted):  # a rejected reset sets no goal
        ctrl(np.zeros(24), np.zeros(6), 0.0, plant_model(J))
    ctrl.reset(np.zeros(24), np.ones(24), 0.0)
    with pytest.raises(BadInput, match="q"):  # was passed on to the model unchecked
        ctrl(np.zeros(24), np.full(6, np.nan), 0.0, plant_model(J))

    class Broken:
        def __init__(self, u):
            self.u = u

        def command(self, s, q, ds_wanted):
            return self.u

    for u in (np.full(6, np.nan), np.zeros(5), "abc"):
        with pytest.raises(BadInput, match="model"):
            ctrl(np.zeros(24), np.zeros(6), 0.0, Broken(u))


def test_an_error_too_large_to_represent_raises():
    ctrl = GainServo()
    ctrl.reset(np.zeros(3), np.full(3, -1e308), 0.0)
    with pytest.raises(BadInput, match="ds_wanted"):  # s - s* overflows to inf
        ctrl(np.full(3, 1e308), np.zeros(6), 0.0, plant_model(np.ones((3, 6))))
