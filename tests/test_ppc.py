"""Prescribed-performance control (001 IV-C): the error transformation, the law on an analytic linear
plant s_dot = J q_dot, funnel violations, and bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shapeservo.control.ppc import (
    PpcConfig,
    PrescribedPerformance,
    epsilon,
    error_rate_gain,
    funnel_radius,
    psi,
)
from shapeservo.errors import BadInput, NotFitted, SingularJacobian, StagesMismatch

seeds = st.integers(0, 2**32 - 1)


class FixedJacobian:
    """A Jacobian model whose J (m, n) is constant: the true J of a linear plant."""

    def __init__(self, J: np.ndarray) -> None:
        self.J = J

    def jacobian(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        return self.J


class CommandOnly:
    """A DeformationModel without ``jacobian``."""

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        return np.zeros(len(q))


def well_conditioned(rng: np.random.Generator, m: int, n: int) -> np.ndarray:
    """J (m, n) = U diag(sv) V^T with singular values in [0.5, 2]."""
    U, _ = np.linalg.qr(rng.normal(size=(m, n)))
    V, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return U @ np.diag(rng.uniform(0.5, 2.0, size=n)) @ V.T


@settings(max_examples=200, deadline=None)
@given(seed=seeds, a=st.integers(1, 5), mu=st.floats(0.0, 1.0), t=st.floats(0.0, 200.0))
def test_transformation_27_inverts_24_25(seed, a, mu, t):
    rng = np.random.default_rng(seed)
    m = 3 * a
    rho = rng.uniform(1e-3, 1.0, size=m)
    positive = rng.random(m) < 0.5
    d_lower, d_upper = np.where(positive, mu, 1.0), np.where(positive, 1.0, mu)
    width = (d_lower + d_upper) * rho
    e = -d_lower * rho + width * rng.uniform(1e-6, 1 - 1e-6, size=m)
    eps = epsilon(e, rho, d_lower, d_upper)
    assert np.all(np.isfinite(eps))
    np.testing.assert_allclose(psi(eps, d_lower, d_upper) * rho, e, rtol=0, atol=1e-9)
    # the controller's own transformed_error agrees inside the funnel (24): e = psi(eps) rho(t)
    ctrl = PrescribedPerformance(PpcConfig(mu=mu))
    e0 = rng.uniform(-0.1, 0.1, size=m)
    ctrl.reset(e0, np.zeros(m), 3.0)
    lower, upper = ctrl.funnel(3.0 + t)
    e = lower + (upper - lower) * rng.uniform(1e-3, 1 - 1e-3, size=m)
    rho_t = np.maximum(np.abs(lower), np.abs(upper))
    d_lower, d_upper = -lower / rho_t, upper / rho_t
    np.testing.assert_allclose(psi(ctrl.transformed_error(e, 3.0 + t), d_lower, d_upper) * rho_t, e,
                               rtol=0, atol=1e-9)


def test_psi_and_epsilon_known_values():
    one, half = np.ones(1), np.full(1, 0.5)
    assert psi(np.zeros(1), one, one) == pytest.approx(0.0)  # symmetric funnel: eps = 0 is e = 0
    assert psi(np.zeros(1), half, one) == pytest.approx(0.25)  # (d_upper - d_lower) / 2
    assert psi(np.full(1, 1e4), half, one) == pytest.approx(1.0)  # no overflow towards the edges
    assert psi(np.full(1, -1e4), half, one) == pytest.approx(-0.5)
    # (27) with rho = 2, d = (1, 1): eps(1) = ln(3) - ln(1)
    assert epsilon(one, 2 * one, one, one) == pytest.approx(np.log(3.0))


def test_rate_gain_28_is_the_derivative_of_27(rng):
    """eps_dot = r (rho e_dot - rho_dot e) against a central difference of eps(e(t), rho(t))."""
    rho_0, rho_inf, tau = np.full(6, 0.2), np.full(6, 0.01), rng.uniform(0.05, 0.5, size=6)
    d_lower, d_upper = rng.uniform(0.1, 1.0, size=6), np.ones(6)
    e0, e_dot = rng.uniform(-0.05, 0.05, size=6), rng.uniform(-0.01, 0.01, size=6)

    def eps_at(t):
        return epsilon(e0 + e_dot * t, funnel_radius(t, rho_0, rho_inf, tau)[0], d_lower, d_upper)

    t, h = 1.5, 1e-6
    rho, rho_dot = funnel_radius(t, rho_0, rho_inf, tau)
    e = e0 + e_dot * t
    expected = error_rate_gain(e, rho, d_lower, d_upper) * (rho * e_dot - rho_dot * e)
    np.testing.assert_allclose((eps_at(t + h) - eps_at(t - h)) / (2 * h), expected, rtol=1e-6)


def test_funnel_23_remark_3_and_signs_26():
    cfg = PpcConfig(mu=0.5, rho_inf=(0.01, 0.02, 0.03), tau=(0.1, 0.2, 0.3))
    ctrl = PrescribedPerformance(cfg)
    e0 = np.array([0.05, -0.02, 0.0, -0.10, 0.01, 0.0])
    ctrl.reset(e0, np.zeros(6), 2.0)
    rho_0 = np.array([2.0 * 0.10 + 1e-3, 2.0 * 0.02 + 1e-3, 0.03])  # z: 2 * 0 + 1e-3 < rho_inf: rho_inf
    rho_0 = np.tile(rho_0, 2)
    d_lower = np.array([0.5, 1.0, 0.5, 1.0, 0.5, 0.5])  # e_u(0) >= 0: (-mu, 1); e_u(0) < 0: (-1, mu)
    d_upper = np.array([1.0, 0.5, 1.0, 0.5, 1.0, 1.0])
    lower, upper = ctrl.funnel(2.0)
    np.testing.assert_allclose(lower, -d_lower * rho_0)
    np.testing.assert_allclose(upper, d_upper * rho_0)
    assert np.all(lower < e0) and np.all(e0 < upper)
    rho_inf, tau = np.tile(cfg.rho_inf, 2), np.tile(cfg.tau, 2)
    lower, upper = ctrl.funnel(12.0)
    np.testing.assert_allclose(upper, d_upper * ((rho_0 - rho_inf) * np.exp(-tau * 10.0) + rho_inf))


def test_law_29_matches_a_hand_computation():
    """J = I (m = n = 3), no damping, symmetric funnel: u = -[-(rho_dot/rho) e + k1 eps/(r rho) + k2 tanh eps]
    with eps = ln((rho + e)/(rho - e)) and 1/r = (rho^2 - e^2)/2."""
    cfg = PpcConfig(rho_0=(0.2, 0.1, 0.1), tau=(0.1, 0.1, 0.1), damping=0.0, max_speed=1e3)
    ctrl = PrescribedPerformance(cfg)
    e = np.array([0.05, -0.03, 0.0])
    ctrl.reset(e, np.zeros(3), 0.0)
    t = 4.0
    rho = (np.array([0.2, 0.1, 0.1]) - 0.01) * np.exp(-0.1 * t) + 0.01
    rho_dot = -0.1 * (rho - 0.01)
    eps = np.log((rho + e) / (rho - e))
    expected = -(-(rho_dot / rho) * e + 0.12 * eps * (rho**2 - e**2) / (2 * rho) + 0.01 * np.tanh(eps))
    u = ctrl(e, np.zeros(3), t, FixedJacobian(np.eye(3)))
    np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-15)
    assert u[0] < 0 < u[1] and u[2] == 0.0  # drives each error towards zero
    adaptive = FixedJacobian(np.eye(3))
    adaptive.error_signal = None
    ctrl(e, np.zeros(3), t, adaptive)  # a model adapting by (30) gets r rho eps
    np.testing.assert_allclose(adaptive.error_signal, 2 * rho * eps / (rho**2 - e**2), rtol=1e-12)


@pytest.mark.parametrize("m, n, mu_min", [(12, 6, 0.5), (6, 6, 0.0)], ids=["a4-n6", "a2-square"])
@settings(max_examples=12, deadline=None)
@given(seed=seeds, fraction=st.floats(0.05, 0.9), mu_fraction=st.floats(0.0, 1.0), remark_3=st.booleans(),
       tau=st.sampled_from([(0.05, 0.07, 0.07), (1.0, 1.0, 1.0)]))
def test_errors_stay_inside_funnels_on_linear_plant(m, n, mu_min, seed, fraction, mu_fraction, remark_3, tau):
    """s = J q with the true J (a = m / 3 keypoints), Euler steps of 0.1 s for 80 s from an error J x0
    that fills ``fraction`` of its widest funnel; tau: 001 task 1's funnels, or funnels that shrink
    faster than k1, k2 alone would follow (there the rho_dot term of (29) keeps the errors inside).
    A one-sided funnel (mu -> 0) is held only when
    J J^+ = I (square J); with m > n the law is projected on J's range, so there mu >= 0.5.
    max_speed is raised out of the way: the funnel guarantee of 001 holds for unsaturated commands
    (001 V-A, footnote 4), and this plant's units are arbitrary."""
    rng = np.random.default_rng(seed)
    J = well_conditioned(rng, m, n)
    rho_0 = np.array([0.16, 0.08, 0.08])  # 001 V-D task 1
    e0 = J @ rng.normal(size=n)
    e0 *= fraction / np.max(np.abs(e0) / np.tile(rho_0, m // 3))
    mu = mu_min + (1.0 - mu_min) * mu_fraction
    cfg = PpcConfig(mu=mu, rho_0=None if remark_3 else tuple(rho_0), tau=tau, max_speed=1e3)
    ctrl = PrescribedPerformance(cfg)
    s_goal = rng.normal(size=m)
    q = np.zeros(n)
    ctrl.reset(s_goal + e0, s_goal, 0.0)
    model, dt = FixedJacobian(J), 0.1
    for k in range(800):
        t = k * dt
        e = J @ q + e0
        lower, upper = ctrl.funnel(t)
        assert np.all(lower < e) and np.all(e < upper), f"outside the funnel at t = {t:.1f} s"
        q = q + ctrl(s_goal + e, q, t, model) * dt
    assert ctrl.funnel_violations == 0
    assert np.all(np.abs(J @ q + e0) < np.array(cfg.rho_inf * (m // 3)))


@pytest.mark.parametrize("J", [np.zeros((6, 6)), np.full((6, 6), np.nan), np.full((6, 6), np.inf),
                               np.full((6, 6), 1e200)], ids=["zeros", "nan", "inf", "overflow"])
def test_singular_or_non_finite_jacobian_raises(J):
    ctrl = PrescribedPerformance()
    ctrl.reset(np.full(6, 0.01), np.zeros(6), 0.0)
    with pytest.raises(SingularJacobian):
        ctrl(np.full(6, 0.01), np.zeros(6), 0.5, FixedJacobian(J))


def test_model_without_jacobian_is_refused():
    """A mismatch of stages, not a bad input: the loop ends the episode on it instead of holding."""
    ctrl = PrescribedPerformance()
    ctrl.reset(np.full(3, 0.01), np.zeros(3), 0.0)
    with pytest.raises(StagesMismatch, match="CommandOnly"):
        ctrl(np.full(3, 0.01), np.zeros(3), 0.0, CommandOnly())


def test_error_outside_the_funnel_gives_finite_command_and_counts(rng):
    J = well_conditioned(rng, 6, 6)
    ctrl = PrescribedPerformance(PpcConfig(mu=0.5, max_speed=1e3))
    e0 = np.array([0.02, -0.01, 0.01, 0.0, 0.03, -0.02])
    ctrl.reset(e0, np.zeros(6), 0.0)
    model = FixedJacobian(J)
    ctrl(e0, np.zeros(6), 0.0, model)
    assert ctrl.funnel_violations == 0
    lower, upper = ctrl.funnel(1.0)
    for k, e in enumerate([e0 + np.eye(6)[0] * 2 * upper[0],  # far past the upper bound of x
                           np.where(np.arange(6) == 1, 3 * lower, e0),  # past the lower bound of y
                           np.where(np.arange(6) == 4, upper, e0)], start=1):  # exactly on a bound
        u = ctrl(e, np.zeros(6), 1.0, model)
        assert np.all(np.isfinite(u)) and np.all(np.isfinite(ctrl.last_transformed_error))
        assert ctrl.funnel_violations == k
    ctrl(e0, np.zeros(6), 1.0, model)  # back inside: no new violation
    assert ctrl.funnel_violations == 3
    # the command pushes the escaped component back: predicted ds_x = (J u)_x < 0
    e = e0 + np.eye(6)[0] * 2 * upper[0]
    assert (J @ ctrl(e, np.zeros(6), 1.0, model))[0] < 0
    ctrl.reset(e0, np.zeros(6), 0.0)
    assert ctrl.funnel_violations == 0 and ctrl.last_error is None


def test_reset_and_call_bad_input():
    ctrl = PrescribedPerformance()
    with pytest.raises(NotFitted):
        ctrl(np.zeros(6), np.zeros(6), 0.0, FixedJacobian(np.eye(6)))
    with pytest.raises(NotFitted):
        ctrl.funnel(0.0)
    with pytest.raises(NotFitted):
        ctrl.transformed_error(np.zeros(6), 0.0)
    for s0, goal in [(np.zeros(6), np.zeros(3)), (np.zeros(4), np.zeros(4)), (np.zeros(0), np.zeros(0)),
                     (np.full(3, np.nan), np.zeros(3)), (np.zeros(3), np.array([0.0, np.inf, 0.0])),
                     (np.zeros((2, 3)), np.zeros((2, 3))), (np.full(3, 1e308), np.full(3, -1e308))]:
        with pytest.raises(BadInput):
            ctrl.reset(s0, goal, 0.0)
    with pytest.raises(BadInput):
        ctrl.reset(np.zeros(3), np.zeros(3), float("nan"))
    ctrl.reset(np.full(3, 0.01), np.zeros(3), 1.0)
    model = FixedJacobian(np.eye(3))
    for s, q, t, m in [(np.zeros(6), np.zeros(3), 1.0, model), (np.full(3, np.nan), np.zeros(3), 1.0, model),
                       (np.zeros(3), np.array([np.inf, 0, 0]), 1.0, model), (np.zeros(3), np.zeros(3), 0.5, model),
                       (np.zeros(3), np.zeros(3), float("inf"), model),
                       (np.zeros(3), np.zeros(4), 1.0, model)]:  # J (3, 3) does not match q (4,)
        with pytest.raises(BadInput):
            ctrl(s, q, t, m)


@pytest.mark.parametrize("kwargs", [dict(k1=0.0), dict(k2=-1.0), dict(mu=1.5), dict(mu=-0.1), dict(tau=(0.1, 0.1)),
                                    dict(rho_inf=(0.01, 0.0, 0.01)), dict(rho_0=(0.1, 0.005, 0.1)),
                                    dict(rho_0=(0.1, float("nan"), 0.1)), dict(boundary=0.0), dict(boundary=0.5),
                                    dict(max_speed=0.0), dict(rho_0_margin=0.9), dict(damping=-1e-4)])
def test_config_validation(kwargs):
    with pytest.raises(BadInput):
        PpcConfig(**kwargs)


def test_same_inputs_same_output(rng):
    J = rng.normal(size=(9, 5))
    s0, goal, q = rng.normal(size=9) * 0.01, np.zeros(9), rng.normal(size=5)
    s = s0 * 0.7
    outs = []
    for _ in range(2):
        ctrl = PrescribedPerformance()
        ctrl.reset(s0, goal, 0.0)
        outs.append(ctrl(s, q, 2.0, FixedJacobian(J)))
        outs.append(ctrl(s, q, 2.0, FixedJacobian(J)))
    for u in outs[1:]:
        np.testing.assert_array_equal(u, outs[0])
