"""Prescribed-performance control (PPC) of keypoint errors inside shrinking funnels, 001 IV-C (22)-(29).

Each error component e_u = s_u - s*_u (e: (3a,), keypoint by keypoint, axis u % 3) is kept inside
the funnel (22) of radius rho_u(t) (23) by servoing its transformed error eps_u (27), which grows
without bound at the funnel's edges, with the law (29) on a Jacobian model's J (m, n).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import expit

from shapeservo.control import saturate
from shapeservo.errors import BadInput, NotFitted, StagesMismatch
from shapeservo.models import DeformationModel
from shapeservo.models.jacobian import damped_solve
from shapeservo.types import as_array, check_number

Axes = tuple[float, float, float]


def funnel_radius(t: float, rho_0: np.ndarray, rho_inf: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """rho(t) and its rate rho_dot(t), both (m,), of the funnel (23) at time t since the start:
    rho = (rho_0 - rho_inf) exp(-tau t) + rho_inf. rho_0, rho_inf, tau: (m,)."""
    decay = (rho_0 - rho_inf) * np.exp(-tau * t)
    return decay + rho_inf, -tau * decay


def psi(eps: np.ndarray, d_lower: np.ndarray, d_upper: np.ndarray) -> np.ndarray:
    """(25): psi(eps) = (d_upper exp(eps) - d_lower) / (exp(eps) + 1), in (-d_lower, d_upper); the
    error is e = psi(eps) rho (24). All (m,); written with logistic functions so no exp overflows."""
    return d_upper * expit(eps) - d_lower * expit(-eps)


def epsilon(e: np.ndarray, rho: np.ndarray, d_lower: np.ndarray, d_upper: np.ndarray) -> np.ndarray:
    """(27): the transformed error eps = ln(e + d_lower rho) - ln(d_upper rho - e), the inverse of
    (24)-(25). All (m,); e must lie strictly inside the funnel (-d_lower rho, d_upper rho)."""
    return np.log(e + d_lower * rho) - np.log(d_upper * rho - e)


def error_rate_gain(e: np.ndarray, rho: np.ndarray, d_lower: np.ndarray, d_upper: np.ndarray) -> np.ndarray:
    """r (m,) of (28), eps_dot = r (rho e_dot - rho_dot e): r = (d_lower + d_upper) /
    ((d_lower rho + e)(d_upper rho - e)), positive inside the funnel."""
    return (d_lower + d_upper) / ((d_lower * rho + e) * (d_upper * rho - e))


def _check_axes(name: str, value: Sequence[float], above: float) -> Axes:
    """``value`` as three floats, each > ``above``; BadInput naming ``name`` otherwise."""
    if not (isinstance(value, tuple | list) and len(value) == 3):
        raise BadInput(f"{name} must be three numbers (x, y, z), got {value!r}")
    for i, v in enumerate(value):
        check_number(f"{name}[{i}]", v, above=above)
    return (float(value[0]), float(value[1]), float(value[2]))


@dataclass(frozen=True)
class PpcConfig:
    """Gains and funnels of 001 (29), (23); defaults from 001 V-D task 1 and V-A.

    k1, k2: the gains of (29) (k1 I, k2 I), 1/s and m/s. mu: mu_u in [0, 1] of (22)/(26), how far
    (as a fraction of rho) an error may overshoot past zero. Funnels per keypoint axis (x, y, z):
    rho_0 (m) at the start, or None for Remark 3's "slightly larger than the initial errors":
    rho_0_margin * max over keypoints |e_u(0)| + rho_0_floor on each axis, and never below rho_inf;
    rho_inf (m) the final radius; tau (1/s) the decay rate. The margin is 2: the funnel's guarantee
    assumes unsaturated commands, and an arm at its 0.04 rad/s bound shrinks an error no faster
    than it can move (with 1.2, sponge-shape-v0 seed 7's tool-end error met its funnel after 6 s
    of saturated joints; 001 V-D's task 1 funnel starts at 0.16 m). An explicit rho_0 must be >= rho_inf
    (equal: a constant funnel). damping: relative Tikhonov damping of J^+, the damped_solve
    damping is ``damping`` * ||J||_F^2 / n (the mean squared column norm), so it scales with J's
    units. max_speed: the saturation of max |u_i| (001 V-A: 0.04 rad/s per joint). boundary: an
    error within boundary * rho of its funnel's edge, or past it, is evaluated at that distance
    inside, so eps stays finite."""

    k1: float = 0.12
    k2: float = 0.01
    mu: float = 1.0
    rho_0: Axes | None = None
    rho_0_margin: float = 2.0
    rho_0_floor: float = 1e-3
    rho_inf: Axes = (0.01, 0.01, 0.01)
    tau: Axes = (0.05, 0.07, 0.07)
    damping: float = 1e-4
    max_speed: float = 0.04
    boundary: float = 1e-6

    def __post_init__(self) -> None:
        check_number("ppc.k1", self.k1, above=0)
        check_number("ppc.k2", self.k2, above=0)
        check_number("ppc.mu", self.mu, at_least=0, at_most=1)
        check_number("ppc.rho_0_margin", self.rho_0_margin, at_least=1)
        check_number("ppc.rho_0_floor", self.rho_0_floor, at_least=0)
        check_number("ppc.damping", self.damping, at_least=0)
        check_number("ppc.max_speed", self.max_speed, above=0)
        check_number("ppc.boundary", self.boundary, above=0, at_most=0.1)
        rho_inf = _check_axes("ppc.rho_inf", self.rho_inf, above=0)
        object.__setattr__(self, "rho_inf", rho_inf)
        object.__setattr__(self, "tau", _check_axes("ppc.tau", self.tau, above=0))
        if self.rho_0 is not None:
            rho_0 = _check_axes("ppc.rho_0", self.rho_0, above=0)
            if any(r0 < ri for r0, ri in zip(rho_0, rho_inf)):
                raise BadInput(f"ppc.rho_0 {rho_0} must be >= ppc.rho_inf {rho_inf} on every axis")
            object.__setattr__(self, "rho_0", rho_0)


class PrescribedPerformance:
    """Controller: 001's PPC (29), u = -J^+ [-(rho_dot/rho) e + k1 eps/(r rho) + k2 tanh(eps)].

    Sign: (28) gives eps_dot = r (rho e_dot - rho_dot e) and e_dot = J u, so with J J^+ = I the law
    makes eps_dot = -k1 eps - r rho k2 tanh(eps) and V1 = |eps|^2 / 2 decreases,
    V1_dot = -k1 |eps|^2 - k2 sum_u r_u rho_u eps_u tanh(eps_u) <= 0 (r, rho > 0 inside the funnel):
    the paper's minus sign in (29) is right, and u = J^+ ds_wanted with ds_wanted = -[...].
    With m > n, J J^+ only projects the bracket on J's range, so this holds approximately and a
    one-sided funnel (mu near 0) can be left even on an exact plant.

    ``funnel_violations`` counts the ticks since ``reset`` with any error component at or past its
    funnel bound (22); ``last_error`` / ``last_transformed_error`` (m,) are the last tick's e, eps.
    The model must have ``jacobian(s, q) -> (m, n)`` (a JacobianDeformationModel); a model with an
    ``error_signal`` attribute (fuzzy) gets (30)'s adaptation signal R theta eps (m,) every tick.
    """

    config_class = PpcConfig
    needs_jacobian = True  # its law (29) reads the model's J: a model without ``jacobian`` cannot run with it

    def __init__(self, cfg: PpcConfig | None = None) -> None:
        self.cfg = cfg or PpcConfig()
        self._goal: np.ndarray | None = None
        self._t0 = 0.0
        self._rho_0 = self._rho_inf = self._tau = np.zeros(0)
        self._d_lower = self._d_upper = np.zeros(0)
        self.funnel_violations = 0
        self.last_error: np.ndarray | None = None
        self.last_transformed_error: np.ndarray | None = None

    def reset(self, s0: np.ndarray, s_goal: np.ndarray, t0: float) -> None:
        """s0, s_goal: (m,) finite stacked 3-d points (m = 3a, a >= 1); t0: the servo time at which
        the funnels start. Fixes rho_0 (Remark 3 when not configured) and the signs (26) from e(0)."""
        goal = as_array("s_goal", s_goal, (None,), finite=True)
        m = len(goal)
        if m == 0 or m % 3:
            raise BadInput(f"ppc: the feature must be stacked 3-d points (m a positive multiple of 3), got m = {m}")
        s0 = as_array("s0", s0, goal.shape, finite=True)
        check_number("ppc: t0", t0)
        with np.errstate(over="ignore", invalid="ignore"):
            e0 = s0 - goal
        if not np.all(np.isfinite(e0)):
            raise BadInput("ppc: the initial error s0 - s_goal overflows")
        a = m // 3
        rho_inf = np.array(self.cfg.rho_inf)
        if self.cfg.rho_0 is None:  # Remark 3 of 001: just above the largest initial error per axis
            rho_0 = self.cfg.rho_0_margin * np.abs(e0).reshape(a, 3).max(axis=0) + self.cfg.rho_0_floor
            rho_0 = np.maximum(rho_0, rho_inf)
        else:
            rho_0 = np.array(self.cfg.rho_0)
        positive = e0 >= 0  # (26) in 001
        self._d_lower = np.where(positive, self.cfg.mu, 1.0)
        self._d_upper = np.where(positive, 1.0, self.cfg.mu)
        self._rho_0, self._rho_inf = np.tile(rho_0, a), np.tile(rho_inf, a)
        self._tau = np.tile(np.array(self.cfg.tau), a)
        self._goal, self._t0 = goal, float(t0)
        self.funnel_violations = 0
        self.last_error = self.last_transformed_error = None

    def funnel(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The bounds (22) at servo time t: lower (m,) = -d_lower rho(t), upper (m,) = d_upper rho(t),
        in the error's units (m)."""
        rho, _ = self._radius(t)
        return -self._d_lower * rho, self._d_upper * rho

    def transformed_error(self, e: np.ndarray, t: float) -> np.ndarray:
        """eps (m,) of (27) for the error e (m,) at servo time t, as the controller uses it: e closer
        than boundary * rho to a bound, or past it, is taken at that distance inside."""
        rho, _ = self._radius(t)
        e = as_array("e", e, rho.shape, finite=True)
        return epsilon(self._inside(e, rho), rho, self._d_lower, self._d_upper)

    def __call__(self, s: np.ndarray, q: np.ndarray, t: float, model: DeformationModel) -> np.ndarray:
        """u (n,) for s (m,) and q (n,) at servo time t by (29), saturated to max_speed. StagesMismatch
        when the model has no ``jacobian``; SingularJacobian (from damped_solve) when J is zero or
        non-finite."""
        rho, rho_dot = self._radius(t)
        s = as_array("s", s, rho.shape, finite=True)
        q = as_array("q", q, (None,), finite=True)
        jacobian = getattr(model, "jacobian", None)
        if not callable(jacobian):
            raise StagesMismatch(f"ppc: needs a Jacobian model with jacobian(s, q); {type(model).__name__} has none")
        with np.errstate(over="ignore", invalid="ignore"):
            e = s - self._goal
        if not np.all(np.isfinite(e)):
            raise BadInput("ppc: the error s - s_goal overflows")
        lower, upper = -self._d_lower * rho, self._d_upper * rho
        self.funnel_violations += bool(np.any((e <= lower) | (e >= upper)))
        e_in = self._inside(e, rho)
        eps = epsilon(e_in, rho, self._d_lower, self._d_upper)
        r = error_rate_gain(e_in, rho, self._d_lower, self._d_upper)
        self.last_error, self.last_transformed_error = e, eps
        if hasattr(model, "error_signal"):  # a model adapting by (30) reads r_u rho_u eps_u
            model.error_signal = r * rho * eps
        J = as_array("J (the model's Jacobian)", jacobian(s, q), (len(s), len(q)))
        k = self.cfg
        # (29) in 001: u = -J^+ [-(rho_dot / rho) e + k1 eps / (r rho) + k2 tanh(eps)]
        bracket = -(rho_dot / rho) * e + k.k1 * eps / (r * rho) + k.k2 * np.tanh(eps)
        with np.errstate(over="ignore", invalid="ignore"):  # non-finite J: damped_solve raises
            damping = k.damping * float(np.sum(J * J)) / J.shape[1]
        return saturate(damped_solve(J, -bracket, damping), k.max_speed)

    def _radius(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """rho, rho_dot (m,) of (23) at servo time t >= t0."""
        if self._goal is None:
            raise NotFitted("ppc: call reset(s0, s_goal, t0) first")
        check_number("ppc: t", t, at_least=self._t0)
        return funnel_radius(float(t) - self._t0, self._rho_0, self._rho_inf, self._tau)

    def _inside(self, e: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """e (m,) clipped to boundary * rho inside the funnel (-d_lower rho, d_upper rho)."""
        b = self.cfg.boundary
        return np.clip(e, (b - self._d_lower) * rho, (self._d_upper - b) * rho)
