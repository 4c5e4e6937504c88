"""Adaptive fuzzy Jacobian estimator (paper 001 IV-B): J-hat(delta) = sum_j phi_j(delta) W_j.

delta = [s; q] (m + n,) is the state. ``rules`` normalised Gaussian basis functions phi(delta)
(16)-(17) weight the rules' Jacobians W_j (m, n), so J-hat_uv = w_uv^T phi (18) with W of shape
(rules, m, n). Set-up as 001 V-D: the centres c_j are K-means centres of the exploration's states
and all rules share one width b (17) proportional to the mean distance between adjacent centres,
where "adjacent" is read as "nearest": b = width_factor * mean_j min_{k != j} ||c_j - c_k||.

The states are standardised per component by the fit batch's mean and standard deviation before
clustering and in phi (s in m and q in rad have different scales; a component with no spread gets
scale 1), so centres and width are in standard deviations. The product of m + n memberships in
(16) underflows for a long state: phi is computed as the softmax of the summed log-memberships,
-||z - c_j||^2 / b^2, which equals (16) exactly.

Every W_j starts at the exploration's least-squares Jacobian, so J-hat starts at the linear fit.
``observe`` applies the update law (30) in discrete form, one step per accepted motion du = q-dot dt,
with ``leakage`` (30)'s eta dt, which keeps W bounded. By default (``signal="prediction"``) sigma is
the prediction error ds - J-hat du, so the estimate converges to the plant's Jacobian under any
controller, with a normalised-LMS step that removes the fraction ``gain`` of that error whatever
the scale of du:

    W_j <- W_j + gain * phi_j sigma du^T / (|phi|^2 |du|^2) - leakage * W_j

001's (30) drives the law with PPC's transformed error sigma = R theta eps instead, which
``signal="funnel"`` reads from ``error_signal`` (set by the controller). That sigma is not a
feature velocity, so the LMS normalisation does not apply; the step is (30) as written:

    W_j <- W_j + funnel_gain * phi_j sigma du^T - leakage * W_j   (001: funnel_gain 1)

scikit-learn (the ``shapeservo[learn]`` extra) is imported only when the model fits.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput, NotFitted
from shapeservo.extras import require
from shapeservo.models.jacobian import damped_solve, least_squares_jacobian
from shapeservo.types import ExplorationBatch, as_array, check_number

SIGNALS = ("prediction", "funnel")


@dataclass(frozen=True)
class FuzzyConfig:
    """rules: n of 001 (V-D: 9). width_factor: b over the mean nearest-centre distance (1.5:
    neighbouring rules overlap, a rule's membership exp(-d^2 / b^2) is 0.64 at that distance).
    gain: the normalised step of the prediction-error law; funnel_gain: (30)'s rate with
    ``signal="funnel"`` (units ([s]/[q])^2, none for s and q in m; 001's is 1); leakage: (30)'s eta per update.
    signal: "prediction" or "funnel" (see ``FuzzyJacobian.error_signal``). ridge: of the initial
    least-squares Jacobian, relative to the motions' mean energy per axis. Motions shorter than
    ``min_motion`` are skipped; ``damping`` of the inversion. n_init, seed: K-means restarts and
    random_state."""

    rules: int = 9
    width_factor: float = 1.5
    gain: float = 0.5
    funnel_gain: float = 1.0
    leakage: float = 1e-4
    signal: str = "prediction"
    ridge: float = 1e-6
    min_motion: float = 1e-3
    damping: float = 1e-2
    n_init: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        check_number("fuzzy.rules", self.rules, integer=True, at_least=2)
        check_number("fuzzy.width_factor", self.width_factor, above=0)
        check_number("fuzzy.gain", self.gain, above=0, at_most=1)
        check_number("fuzzy.funnel_gain", self.funnel_gain, above=0)
        check_number("fuzzy.leakage", self.leakage, at_least=0, at_most=0.1)
        if self.signal not in SIGNALS:
            raise BadInput(f"fuzzy.signal must be one of {SIGNALS}, got {self.signal!r}")
        check_number("fuzzy.ridge", self.ridge, at_least=0)
        check_number("fuzzy.min_motion", self.min_motion, at_least=0)
        check_number("fuzzy.damping", self.damping, at_least=0)
        check_number("fuzzy.n_init", self.n_init, integer=True, at_least=1)
        check_number("fuzzy.seed", self.seed, integer=True, at_least=0, at_most=2**32 - 1)


class FuzzyJacobian:
    """JacobianDeformationModel with the state-dependent estimate J-hat(s, q) (m, n) of (18).

    After ``fit``: ``centres`` (rules, m + n) in standardised units, ``width`` b, ``W``
    (rules, m, n). ``error_signal``: sigma (m,) for ``signal="funnel"``, set by the controller
    before each ``observe`` (001: R theta eps); while it is None, observe uses the prediction error.
    """

    config_class = FuzzyConfig

    def __init__(self, cfg: FuzzyConfig | None = None) -> None:
        self.cfg = cfg or FuzzyConfig()
        self.centres: np.ndarray | None = None
        self.width: float | None = None
        self.W: np.ndarray | None = None
        self.error_signal: np.ndarray | None = None
        self._mean: np.ndarray | None = None
        self._scale: np.ndarray | None = None

    def fit(self, batch: ExplorationBatch) -> None:
        """Centres, width and standardisation from the batch's M + 1 states [s; q] (at least
        ``rules`` distinct ones), every W_j = the least-squares Jacobian of its differences
        ds (M, m), du (M, n). On error (BadInput) the model stays as it was."""
        if not isinstance(batch, ExplorationBatch):
            raise BadInput(f"fit needs an ExplorationBatch, got {type(batch).__name__}")
        rules = self.cfg.rules
        delta = np.hstack([batch.s, batch.q])
        if len(delta) < rules:
            raise BadInput(f"fuzzy: {len(delta)} states cannot place {rules} rules")
        with np.errstate(over="ignore", invalid="ignore"):  # huge states: refused as non-finite below
            ds = as_array("ds", batch.ds, (None, None), finite=True)
            du = as_array("du", batch.du, (len(ds), None), finite=True)
            mean = delta.mean(axis=0)
            scale = delta.std(axis=0)
            scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(delta).max(axis=0)), scale, 1.0)
            z = (delta - mean) / scale
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(mean)) and np.all(np.isfinite(scale))):
            raise BadInput(f"fuzzy: states up to {np.abs(delta).max():.3g} overflow their standardisation")
        J0 = least_squares_jacobian(ds, du, self.cfg.ridge * float(np.sum(du**2)) / du.shape[1])
        centres = self._cluster(z)
        gaps = np.linalg.norm(centres[:, None] - centres[None], axis=2)
        np.fill_diagonal(gaps, np.inf)
        if not gaps.min() > 1e-9:
            raise BadInput(f"fuzzy: K-means found fewer than {rules} distinct centres (the states hold fewer "
                           "distinct points)")
        self.centres, self.width = centres, self.cfg.width_factor * float(gaps.min(axis=1).mean())
        self._mean, self._scale = mean, scale
        self.W = np.repeat(J0[None], rules, axis=0)

    def phi(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The normalised basis functions phi (rules,) at state s (m,), q (n,): (16)-(17)."""
        return self._phi(self._delta(s, q))

    def jacobian(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """J-hat (m, n) = sum_j phi_j W_j at state s (m,), q (n,): (18)."""
        return np.einsum("j,jkv->kv", self.phi(s, q), self.W)

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        """du (n,) = J-hat(s, q)^+ ds_wanted (m,), damped."""
        J = self.jacobian(s, q)
        ds_wanted = as_array("ds_wanted", ds_wanted, (J.shape[0],), finite=True)
        return damped_solve(J, ds_wanted, self.cfg.damping)

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """One step of the update law (30) from the motion ds (m,), du (n,) that ended at state
        s (m,), q (n,); phi is taken at the motion's midpoint [s - ds/2; q - du/2]. sigma: the
        prediction error ds - J-hat du (normalised step), or ``error_signal`` with
        ``signal="funnel"`` once it is set (the step of (30)). Motions shorter than ``min_motion``
        are skipped; an update that is not finite raises BadInput and W stays."""
        delta = self._delta(s, q)
        m, n = self.W.shape[1:]
        ds = as_array("ds", ds, (m,), finite=True)
        du = as_array("du", du, (n,), finite=True)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused below
            norm2 = float(du @ du)
            if norm2 < self.cfg.min_motion**2 or norm2 == 0.0:
                return
            phi = self._phi(delta - np.concatenate([ds, du]) / 2)
            if self.cfg.signal == "funnel" and self.error_signal is not None:
                sigma = as_array("error_signal", self.error_signal, (m,), finite=True)
                step = self.cfg.funnel_gain
            else:
                sigma = ds - np.einsum("j,jkv->kv", phi, self.W) @ du
                step = self.cfg.gain / (float(phi @ phi) * norm2)
            W = (1.0 - self.cfg.leakage) * self.W + step * phi[:, None, None] * np.outer(sigma, du)[None]
        if not np.all(np.isfinite(W)):
            raise BadInput(f"fuzzy: the update from |du| up to {np.abs(du).max():.3g}, |ds| up to "
                           f"{np.abs(ds).max():.3g} is not finite; W stays")
        self.W = W

    def _cluster(self, z: np.ndarray) -> np.ndarray:
        """K-means centres (rules, m + n) of the standardised states z (M + 1, m + n)."""
        require("the fuzzy model", "sklearn")
        from sklearn.cluster import KMeans
        from sklearn.exceptions import ConvergenceWarning

        with warnings.catch_warnings():  # too few distinct states: duplicate centres, refused by fit
            warnings.simplefilter("ignore", ConvergenceWarning)
            km = KMeans(n_clusters=self.cfg.rules, n_init=self.cfg.n_init, random_state=self.cfg.seed).fit(z)
        return np.asarray(km.cluster_centers_, dtype=np.float64)

    def _delta(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The state [s; q] (m + n,) as a finite array of the fitted sizes."""
        if self.W is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        m, n = self.W.shape[1:]
        s = as_array("s", s, (m,), finite=True)
        q = as_array("q", q, (n,), finite=True)
        return np.concatenate([s, q])

    def _phi(self, delta: np.ndarray) -> np.ndarray:
        """phi (rules,) at the raw state delta (m + n,): softmax_j(-||z - c_j||^2 / b^2), z standardised."""
        with np.errstate(over="ignore", invalid="ignore"):
            z = (delta - self._mean) / self._scale
            logits = -np.sum((z - self.centres) ** 2, axis=1) / self.width**2
            e = np.exp(logits - logits.max())
            phi = e / e.sum()
        if not np.all(np.isfinite(phi)):
            raise BadInput(f"fuzzy: the state up to {np.abs(delta).max():.3g} overflows the memberships")
        return phi
