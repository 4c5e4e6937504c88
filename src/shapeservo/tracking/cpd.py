"""Coherent Point Drift (Myronenko and Song, 2010; paper 002 III): rigid and non-rigid registration.

Roles as in pycpd: the ``source`` Y (M, D), the centroids of a Gaussian mixture, moves onto the
``target`` X (N, D), the data. One EM iteration:

- E-step (002 eqs. 2-4, 7): the posterior that target point n came from centroid m,
  P[m, n] = exp(-|x_n - T(y_m)|^2 / 2 sigma^2) / (sum_k exp(-|x_n - T(y_k)|^2 / 2 sigma^2) + c),
  c = (2 pi sigma^2)^(D/2) w / (1 - w) M / N, where w is the weight of the uniform outlier
  component (002's mu). Computed column by column relative to each column's nearest centroid, so
  a small sigma^2 underflows to a clean 0 instead of 0 / 0.
- M-step, rigid: T(y) = s R y + t by weighted Procrustes on the centred clouds, A = X^T P^T Y,
  R = U diag(1, .., det(U V^T)) V^T from A = U S V^T, s = tr(A^T R) / tr(Y^T d(P 1) Y) (1 unless
  ``scale``), then sigma^2 = (tr(X^T d(P^T 1) X) - 2 s tr(A^T R) + s^2 tr(Y^T d(P 1) Y)) / (N_P D).
- M-step, non-rigid (002 eqs. 8-9): T(Y) = Y + G W with the Gaussian kernel
  G[i, j] = exp(-|y_i - y_j|^2 / 2 beta^2) and (d(P 1) G + lamb sigma^2 I) W = P X - d(P 1) Y,
  sigma^2 = (tr(X^T d(P^T 1) X) - 2 tr((P X)^T T) + tr(T^T d(P 1) T)) / (N_P D). ``low_rank`` = k
  replaces G by its k leading eigenpairs Q L Q^T and solves the system by the Woodbury identity
  (Myronenko and Song's fast variant), O(M k^2) instead of O(M^3) per iteration, in the form
  (lamb sigma^2 I + L^1/2 Q^T d(P 1) Q L^1/2) that stays well conditioned however small L gets.

Units: with ``normalize`` (the default, as Myronenko and Song's code) both clouds are first moved
by one similarity, the target's centroid to the origin and its RMS radius to 1, so ``beta``,
``lamb`` and ``w`` mean the same for a rope in metres and a scan in millimetres (the uniform
outlier density is 1 per unit volume: without normalisation a cloud in metres makes outliers so
unlikely that the mixture widens to explain them). Results and ``sigma2`` are in the clouds' own
units either way. pycpd does not normalise; ``normalize=False`` is its convention.

sigma^2 starts at sum_{m,n} |x_n - y_m|^2 / (D M N) unless given. The EM stops after
``max_iterations`` or once sigma^2 changes by less than ``tolerance`` of itself (relative, so the
same for millimetres and metres); sigma^2 never falls below ``SIGMA2_FLOOR`` of its start, so an
exact fit stops one iteration after it reaches that floor.
pycpd stops on an absolute change (of its objective when rigid, of sigma^2 when not); with
``tolerance=0`` both run exactly ``max_iterations`` iterations and agree.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from scipy.linalg import cho_factor, cho_solve, eigh
from scipy.spatial.distance import cdist
from threadpoolctl import ThreadpoolController

from shapeservo.cloud_ops import MAX_COORDINATE
from shapeservo.errors import BadInput
from shapeservo.types import as_array, check_number

# sigma^2 stops at this fraction of its start (sigma at 1e-3 of the clouds' spread), where the
# float32 E-step stops resolving P
SIGMA2_FLOOR = 1e-6
# beta and lamb lie in [1 / PARAMETER_LIMIT, PARAMETER_LIMIT]: no registration has a use beyond (a
# kernel that spans one point or all of them, a smoothness weight of nothing or of everything), and
# far beyond it beta^2 or lamb sigma^2 leave float64 (beta = 1e300 overflowed the kernel)
PARAMETER_LIMIT = 1e12


Registration = TypeVar("Registration", bound=Callable)


@functools.cache
def _pools() -> ThreadpoolController:
    return ThreadpoolController()


def one_blas_thread(registration: Registration) -> Registration:
    """Run ``registration`` with BLAS on one thread: its products are small (M x N with N up to a
    few thousand), and a pool of threads spends longer waking than computing (CPD tracking of a
    rope on 2 cores: 49 ms per cloud on one thread, 165 ms on two)."""

    @functools.wraps(registration)
    def limited(*args, **kwargs):
        with _pools().limit(limits=1, user_api="blas"):
            return registration(*args, **kwargs)

    return limited  # type: ignore[return-value]


@dataclass(frozen=True)
class CPDResult:
    """What both registrations return. moved: (M, D) the source after registration; probabilities:
    (M, N) the last E-step's posteriors P[m, n]; sigma2: the mixture's final variance (units^2);
    iterations: EM iterations run; converged: stopped by ``tolerance`` rather than by
    ``max_iterations``."""

    moved: np.ndarray
    probabilities: np.ndarray
    sigma2: float
    iterations: int
    converged: bool

    @property
    def matches(self) -> np.ndarray:
        """(M,) for each source point the index of its most probable target point."""
        return np.argmax(self.probabilities, axis=1)


@dataclass(frozen=True)
class RigidCPDResult(CPDResult):
    """moved = scale * source @ rotation.T + translation; rotation (D, D), translation (D,)."""

    rotation: np.ndarray
    translation: np.ndarray
    scale: float

    def transform(self, points: np.ndarray) -> np.ndarray:
        """``points`` (K, D) moved by the registration; BadInput unless they are as the clouds must be."""
        points = _points("rigid cpd transform: points", points, len(self.rotation), copy=False)
        return self.scale * points @ self.rotation.T + self.translation


@dataclass(frozen=True)
class NonrigidCPDResult(CPDResult):
    """The displacement field v(z) = sum_m exp(-|z - y_m|^2 / 2 beta^2) W_m (002 eq. 8), with
    ``source`` Y (M, D), ``coefficients`` W (M, D) and ``beta`` in the clouds' units, is defined
    everywhere, so :meth:`warp` moves points that were not in the source (moved = warp(source),
    exactly with the full kernel)."""

    source: np.ndarray
    coefficients: np.ndarray
    beta: float

    def warp(self, points: np.ndarray) -> np.ndarray:
        """``points`` (K, D) + v(points): the registration's displacement field applied to them;
        BadInput unless they are as the clouds must be."""
        points = _points("cpd warp: points", points, self.source.shape[1], copy=False)
        return points + gaussian_kernel(points, self.source, self.beta) @ self.coefficients


def gaussian_kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """(K, M) exp(-|a_k - b_m|^2 / 2 beta^2) for ``a`` (K, D) and ``b`` (M, D)."""
    return np.exp(cdist(a, b, "sqeuclidean") / (-2.0 * beta**2))


def initial_sigma2(target: np.ndarray, source: np.ndarray) -> float:
    """sum_{m,n} |x_n - y_m|^2 / (D M N), in O(M + N)."""
    (n, d), m = target.shape, len(source)
    total = (n * np.sum(source**2) + m * np.sum(target**2) - 2.0 * target.sum(axis=0) @ source.sum(axis=0))
    return float(total / (d * m * n))


# exp(-80) is a normal float32; below it exp gives subnormals, which cost x86 cores some 100x per
# operation in every later pass (and P that small is 0 for every purpose: the column's largest is 1)
EXP_FLOOR = -80.0


@dataclass(frozen=True)
class _Posterior:
    """The E-step's sums P1 = P 1 (M,), Pt1 = P^T 1 (N,), PX = P X (M, D), N_P, and P itself (M, N,
    float32) when asked for."""

    p1: np.ndarray
    pt1: np.ndarray
    px: np.ndarray
    n_p: float
    p: np.ndarray | None = None


@dataclass(frozen=True)
class _Target:
    """The target X (N, D) and what every E-step reuses: its centroid c, the float32 rows
    [x - c, 1, |x - c|^2] (N, D + 2) and [x - c, 1] (N, D + 1), and an (M, N) float32 work array."""

    x: np.ndarray
    centre: np.ndarray
    rows: np.ndarray
    ones: np.ndarray
    work: np.ndarray

    @classmethod
    def of(cls, x: np.ndarray, m: int) -> _Target:
        centre = x.mean(axis=0)
        xc = x - centre
        ones = np.column_stack([xc, np.ones(len(x))]).astype(np.float32)
        rows = np.column_stack([xc, np.ones(len(x)), np.sum(xc**2, axis=1)]).astype(np.float32)
        return cls(x, centre, rows, ones, np.empty((m, len(x)), dtype=np.float32))


def posterior(target: _Target, moved: np.ndarray, sigma2: float, w: float, keep: bool = False) -> _Posterior:
    """The E-step (002 eqs. 2-4) for centroids ``moved`` (M, D) and data ``target`` (N, D); P (M, N)
    itself only when ``keep``.

    q = -|x - y|^2 / 2 sigma^2 comes from one float32 product [2k y, -k|y|^2, -k] [x, 1, |x|^2]^T
    (k = 1 / 2 sigma^2, both centred on the target), each column is shifted by its largest (its
    closest centroid), exponentiated, and P 1 and P X come from one more product with the columns
    scaled by 1 / (column sum + outlier term): P is never divided out. float32 halves the memory
    traffic of float64 and doubles the exp rate; its rounding blurs the exponent by about
    1e-7 |x - c|^2 / sigma^2, immaterial until sigma falls below ~3e-4 of the cloud's radius. The
    M-step's sums come back in float64."""
    (n, d), m = target.x.shape, len(moved)
    k = 0.5 / sigma2
    yc = moved - target.centre
    a = np.column_stack([2.0 * k * yc, -k * np.sum(yc**2, axis=1), np.full(m, -k)]).astype(np.float32)
    q = np.matmul(a, target.rows.T, out=target.work)
    top = q.max(axis=0)
    q -= top
    np.maximum(q, EXP_FLOOR, out=q)
    np.exp(q, out=q)
    column = q.sum(axis=0, dtype=np.float64)
    outlier = 0.0
    if w > 0:  # relative to each column's closest centroid
        with np.errstate(over="ignore"):  # a column far from every centroid: its outlier term inf, its P 0
            outlier = (2 * np.pi * sigma2) ** (d / 2) * w / (1 - w) * m / n * np.exp(-top.astype(np.float64))
    inverse = 1.0 / (column + outlier)
    sums = (q @ (target.ones * inverse[:, None].astype(np.float32))).astype(np.float64)
    p1 = sums[:, d]
    n_p = float(p1.sum())
    if not n_p > 1e-12 * n:
        raise BadInput(f"cpd: no target point is explained by the source (sum of posteriors {n_p:.3g}); the "
                       "clouds are too far apart for sigma2 or w is too close to 1")
    px = sums[:, :d] + p1[:, None] * target.centre
    p = q * inverse[None, :].astype(np.float32) if keep else None
    return _Posterior(p1, column * inverse, px, n_p, p)


def check_parameter(name: str, value: float) -> None:
    """BadInput naming ``name`` unless ``value`` (non-rigid CPD's beta or lamb, in a stage's config
    too) lies in [1 / PARAMETER_LIMIT, PARAMETER_LIMIT]."""
    check_number(name, value, at_least=1.0 / PARAMETER_LIMIT, at_most=PARAMETER_LIMIT)


def _points(name: str, value: object, dim: int | None = None, copy: bool = True) -> np.ndarray:
    """``value`` as a read-only float (K, ``dim``) array (any D when None; ``copy`` as ``as_array``);
    BadInput naming ``name`` unless every coordinate is finite with |x| <= MAX_COORDINATE (in the
    clouds' units: beyond it the float32 E-step and sigma^2 overflow)."""
    pts = as_array(name, value, (None, dim), copy=copy)
    inside = np.abs(pts) <= MAX_COORDINATE  # NaN is not
    if not np.all(inside):
        bad = int(np.flatnonzero(~np.all(inside, axis=1))[0])
        raise BadInput(f"{name}: coordinates must be finite and each within +-{MAX_COORDINATE:g}, "
                       f"point {bad} is {pts[bad]}")
    return pts


def _clouds(target: object, source: object) -> tuple[np.ndarray, np.ndarray]:
    x = _points("cpd target", target)
    y = _points("cpd source", source)
    if x.shape[1] != y.shape[1] or x.shape[1] < 1:
        raise BadInput(f"cpd: target and source must share a dimension >= 1, got {x.shape} and {y.shape}")
    need = x.shape[1] + 1
    if len(x) < need or len(y) < need:
        raise BadInput(f"cpd: {len(x)} target and {len(y)} source points, need at least {need} of each")
    return x, y


@dataclass(frozen=True)
class _Units:
    """The normalising similarity z -> (z - centre) / unit (see the module docstring)."""

    centre: np.ndarray
    unit: float

    @classmethod
    def of(cls, target: np.ndarray, normalize: bool) -> _Units:
        if not normalize:
            return cls(np.zeros(target.shape[1]), 1.0)
        centre = target.mean(axis=0)
        unit = float(np.sqrt(np.mean(np.sum((target - centre) ** 2, axis=1))))
        if not unit > 0:
            raise BadInput("cpd: all target points coincide; nothing to register")
        return cls(centre, unit)

    def into(self, points: np.ndarray) -> np.ndarray:
        return (points - self.centre) / self.unit

    def back(self, points: np.ndarray) -> np.ndarray:
        return points * self.unit + self.centre


def _check_em(w: float, max_iterations: int, tolerance: float, sigma2: float | None) -> None:
    check_number("cpd w", w, at_least=0.0)
    if not w < 1.0:
        raise BadInput(f"cpd w must be below 1 (the outlier share), got {w!r}")
    check_number("cpd max_iterations", max_iterations, integer=True, at_least=1)
    check_number("cpd tolerance", tolerance, at_least=0.0)
    if sigma2 is not None:
        check_number("cpd sigma2", sigma2, above=0.0)


def _start(x: np.ndarray, y: np.ndarray, sigma2: float | None) -> float:
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused below
        s2 = initial_sigma2(x, y) if sigma2 is None else float(sigma2)
    if not np.isfinite(s2):
        raise BadInput(f"cpd: the starting sigma2 overflows ({s2}): the source is too far from the target "
                       "for the target's spread")
    if not s2 > 0:
        raise BadInput("cpd: the target and source are single identical points; nothing to register")
    return s2


def _done(previous: float, sigma2: float, tolerance: float) -> bool:
    return abs(previous - sigma2) <= tolerance * previous


@one_blas_thread
def rigid_cpd(target: np.ndarray, source: np.ndarray, w: float = 0.0, scale: bool = True,
              max_iterations: int = 100, tolerance: float = 1e-6, sigma2: float | None = None,
              normalize: bool = True) -> RigidCPDResult:
    """Rigid CPD: the similarity (``scale``) or rigid transform T(y) = s R y + t moving ``source``
    (M, D) onto ``target`` (N, D) (Myronenko and Song, Fig. 2); ``sigma2`` the starting variance
    in the clouds' units^2. BadInput on clouds that are not (K, D) arrays of at least D + 1 points
    with finite coordinates, |x| <= MAX_COORDINATE, or on parameters out of range."""
    x, y = _clouds(target, source)
    _check_em(w, max_iterations, tolerance, sigma2)
    if not np.any(y != y[0]):  # no rotation or scale of a single point is defined
        raise BadInput("rigid cpd: all source points coincide; no rotation to find")
    units = _Units.of(x, normalize)
    x, y = units.into(x), units.into(y)
    s2 = start = _start(x, y, None if sigma2 is None else sigma2 / units.unit**2)
    data = _Target.of(x, len(y))
    d = x.shape[1]
    rotation, translation, s = np.eye(d), np.zeros(d), 1.0
    moved = y.copy()
    converged, iterations = False, 0
    while not converged and iterations < max_iterations:
        iterations += 1
        e = posterior(data, moved, s2, w)
        mu_x, mu_y = e.pt1 @ x / e.n_p, e.p1 @ y / e.n_p
        y_hat = y - mu_y
        a = (e.px - np.outer(e.p1, mu_x)).T @ y_hat  # X^T P^T Y on centred clouds, (D, D)
        u, _, vt = np.linalg.svd(a)
        c = np.ones(d)
        c[-1] = np.linalg.det(u @ vt)
        rotation = (u * c) @ vt
        tr_ar = float(np.sum(a * rotation))
        x_px = float(e.pt1 @ np.sum((x - mu_x) ** 2, axis=1))
        y_py = float(e.p1 @ np.sum(y_hat**2, axis=1))
        s = tr_ar / y_py if scale else 1.0
        translation = mu_x - s * rotation @ mu_y
        moved = s * y @ rotation.T + translation
        previous = s2
        s2 = max((x_px - 2.0 * s * tr_ar + s * s * y_py) / (e.n_p * d), SIGMA2_FLOOR * start)
        converged = _done(previous, s2, tolerance)
    e = posterior(data, moved, s2, w, keep=True)
    translation = units.back(translation) - s * rotation @ units.centre  # z -> s R z + t in the clouds' units
    return RigidCPDResult(units.back(moved), e.p, s2 * units.unit**2, iterations, converged, rotation,
                          translation, s)


@one_blas_thread
def nonrigid_cpd(target: np.ndarray, source: np.ndarray, beta: float = 2.0, lamb: float = 2.0, w: float = 0.0,
                 max_iterations: int = 100, tolerance: float = 1e-6, sigma2: float | None = None,
                 low_rank: int | None = None, normalize: bool = True) -> NonrigidCPDResult:
    """Non-rigid CPD (002 eqs. 8-9; Myronenko and Song, Fig. 4): T(Y) = Y + G W moving ``source``
    (M, D) onto ``target`` (N, D), ``beta`` the kernel width (in normalised units when
    ``normalize``, else the clouds'), ``lamb`` the weight of smoothness, ``low_rank`` = k the number
    of kernel eigenpairs kept (None: the full kernel). BadInput as :func:`rigid_cpd`, for ``beta``
    or ``lamb`` outside [1 / PARAMETER_LIMIT, PARAMETER_LIMIT], or where the M-step's system is
    singular."""
    x, y = _clouds(target, source)
    _check_em(w, max_iterations, tolerance, sigma2)
    for name, value in (("cpd beta", beta), ("cpd lamb", lamb)):
        check_parameter(name, value)
    m, d = y.shape
    if low_rank is not None:
        check_number("cpd low_rank", low_rank, integer=True, at_least=1, at_most=m)
    units = _Units.of(x, normalize)
    source, x, y = y, units.into(x), units.into(y)
    s2 = start = _start(x, y, None if sigma2 is None else sigma2 / units.unit**2)
    data = _Target.of(x, len(y))
    g = gaussian_kernel(y, y, beta)
    if low_rank is not None:
        values, vectors = eigh(g, subset_by_index=(m - low_rank, m - 1))
        root = np.sqrt(np.maximum(values, 0.0))  # the kernel is positive semi-definite
    coefficients = np.zeros((m, d))
    moved = y.copy()
    x_px_total = np.sum(x**2, axis=1)
    converged, iterations = False, 0
    while not converged and iterations < max_iterations:
        iterations += 1
        e = posterior(data, moved, s2, w)
        rhs = e.px - e.p1[:, None] * y
        try:
            if low_rank is None:
                coefficients = np.linalg.solve(e.p1[:, None] * g + lamb * s2 * np.eye(m), rhs)
                moved = y + g @ coefficients
            else:  # Woodbury: z = L Q^T W = L^1/2 (lamb s2 I + L^1/2 S L^1/2)^-1 L^1/2 Q^T rhs, S = Q^T d(P1) Q
                dq = e.p1[:, None] * vectors
                inner = root[:, None] * (vectors.T @ dq) * root + lamb * s2 * np.eye(low_rank)
                z = root[:, None] * cho_solve(cho_factor(inner), root[:, None] * (vectors.T @ rhs))
                coefficients = (rhs - dq @ z) / (lamb * s2)
                moved = y + vectors @ z
        except np.linalg.LinAlgError as exc:  # a kernel as wide as the cloud with lamb near 0
            raise BadInput(f"nonrigid cpd: the M-step's system is singular at iteration {iterations} ({exc}); "
                           f"raise lamb ({lamb:g}) or lower beta ({beta:g})") from exc
        previous = s2
        s2 = (e.pt1 @ x_px_total - 2.0 * np.sum(moved * e.px) + e.p1 @ np.sum(moved**2, axis=1)) / (e.n_p * d)
        s2 = max(float(s2), SIGMA2_FLOOR * start)
        converged = _done(previous, s2, tolerance)
    e = posterior(data, moved, s2, w, keep=True)
    # the same field in the clouds' units: kernel width beta * unit, displacements * unit
    return NonrigidCPDResult(units.back(moved), e.p, s2 * units.unit**2, iterations, converged, source,
                             coefficients * units.unit, float(beta) * units.unit)
