"""fpfh-pca: the extended FPFH of the whole cloud, projected on its principal components (000 IV).

The extended FPFH (000 IV-A) is the centroid-relative part of PCL's Viewpoint Feature Histogram:
one global (3 bins,) histogram of the pair features (3) between the cloud's centroid and every
point. PCA fitted on the exploration's histograms maps it to K scores, x = Phi^T (h - mu)
(000 IV-B). scikit-learn (the ``shapeservo[learn]`` extra) is imported only by ``fit``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shapeservo.cloud_ops import MAX_COORDINATE, estimate_normals
from shapeservo.errors import BadInput, NotFitted
from shapeservo.types import ObjectInfo, Percept, as_array, check_number

# Normals must be unit vectors to this tolerance (float32 normals pass); they are renormalised.
NORMAL_TOLERANCE = 1e-4
# Below this length the mean of unit normals has cancelled: its direction is rounding noise.
MIN_MEAN_NORMAL = 1e-6
# Ranges of theta, alpha, phi binned (the original VFH): [-pi, pi], [-1, 1], [-1, 1].
BIN_LOW = np.array([[-np.pi], [-1.0], [-1.0]])
BIN_SPAN = np.array([[2 * np.pi], [2.0], [2.0]])
# A principal component whose variance is below this fraction of the first one's is not in the data.
MIN_RELATIVE_VARIANCE = 1e-10


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Column-wise a . b of (3, N) arrays -> (N,)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def pair_features(
    source: np.ndarray, source_normal: np.ndarray, points: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """PCL's ``computePairFeatures`` of (source (3,), unit source_normal n_s (3,)) against every
    (p_i, n_i) of ``points``, unit ``normals`` given as columns (3, N): (theta, alpha, phi, valid),
    each (N,).

    PCL: d = (p_i - source) / |p_i - source|; swap source and target when the target's normal
    makes the smaller angle with the line (|n_i . d| > |n_s . d|, the order acos gives), so that
    u = the source's normal, t = the target's, d -> -d; then (3) in 000 with v = d x u / |d x u|,
    w = u x v: alpha = v . t, phi = u . d, theta = atan2(w . t, u . t); false (``valid`` False)
    where p_i is at the source or d is parallel to u.

    Computed in closed form, which for unit vectors is the same: with a = n_s . d, b = n_i . d,
    g = n_s . n_i, T = d . (n_s x n_i) and (c, c') = (a, b) unswapped, (-b, -a) swapped, so that
    s = |d x u| = sqrt(1 - c^2): alpha = T / s, phi = c, theta = atan2(c' - c g, g s) (atan2's
    arguments scaled by s > 0). Everything but phi is homogeneous in |p_i - source|, so it runs
    on the unnormalised difference; one pass of 1-d operations, no cross products. valid: s > 0,
    which also excludes p_i at the source.
    """
    n_s = source_normal
    dp = points - source[:, None]
    dist2 = _dot(dp, dp)
    # n_s . n_i and the rows of n_s x n_i, in one product
    frame = np.array([n_s, [0.0, -n_s[2], n_s[1]], [n_s[2], 0.0, -n_s[0]], [-n_s[1], n_s[0], 0.0]]) @ normals
    g = frame[0]
    a = n_s @ dp
    b = _dot(normals, dp)
    swap = np.abs(a) < np.abs(b)
    c = np.where(swap, -b, a)
    other = np.where(swap, -a, b)
    s2 = dist2 - c * c  # |d x u|^2 |p_i - source|^2
    valid = s2 > 0
    s = np.sqrt(np.where(valid, s2, 1.0))
    alpha = _dot(dp, frame[1:]) / s
    theta = np.arctan2(other - c * g, g * s)
    phi = c / np.sqrt(np.where(valid, dist2, 1.0))
    return theta, alpha, phi, valid


def _histograms(features: np.ndarray, valid: np.ndarray, bins: int, increment: float) -> np.ndarray:
    """(theta, alpha, phi) rows (3, N) -> [theta | alpha | phi] (3 bins,): floor(bins (x - low) /
    (high - low)) clipped to [0, bins - 1] as PCL's VFH bins, ``increment`` per valid point."""
    scale = bins / BIN_SPAN
    index = np.floor(features * scale - BIN_LOW * scale)
    np.clip(index, 0.0, bins - 1, out=index)
    index += bins * np.arange(3.0)[:, None]
    index = np.where(valid, index, 3 * bins).astype(np.intp)  # invalid points go to a spare bin, dropped
    return np.bincount(index.ravel(), minlength=3 * bins + 1)[:-1] * increment


def extended_fpfh(points: np.ndarray, normals: np.ndarray, bins: int = 45) -> np.ndarray:
    """The extended FPFH (000 IV-A, Fig. 4): points, normals (N, 3) -> h (3 bins,).

    Source: the centroid c = mean(p_i) with n_c = mean(n_i) / |mean(n_i)|; target: every point.
    Each pair's (theta, alpha, phi) are (3) in 000 as PCL's ``computePairFeatures`` computes them
    (see :func:`pair_features`, including its swap of source and target). h = [theta | alpha | phi],
    ``bins`` bins each: theta over [-pi, pi], alpha and phi over [-1, 1] (the original VFH; PCL 1.13
    bins alpha and phi over [-pi, pi] instead), values at or past an end in the end bin. Every point
    adds 100 / (N - 1) to its bin of each histogram, as PCL's VFH does; a point whose pair features
    are undefined (at c, or on the line through c along the normal) adds nothing, so each part sums
    to 100 (valid points) / (N - 1). Float64 throughout (PCL: float32); normals are renormalised.

    Raises BadInput: fewer than 3 points, shapes that differ, coordinates non-finite or beyond
    MAX_COORDINATE m, normals non-finite or not of unit length (NORMAL_TOLERANCE), normals whose
    mean cancels (n_c undefined).
    """
    check_number("extended_fpfh: bins", bins, integer=True, at_least=1)
    pts = as_array("extended_fpfh: points", points, (None, 3))
    nrm = as_array("extended_fpfh: normals", normals, (None, 3))
    if nrm.shape != pts.shape:
        raise BadInput(f"extended_fpfh: normals {nrm.shape} and points {pts.shape} differ in shape")
    if len(pts) < 3:
        raise BadInput(f"extended_fpfh: needs at least 3 points, got {len(pts)}")
    pts, nrm = np.ascontiguousarray(pts.T), np.ascontiguousarray(nrm.T)  # columns (3, N)
    if not (pts.min() >= -MAX_COORDINATE and pts.max() <= MAX_COORDINATE):  # NaN fails both
        raise BadInput(f"extended_fpfh: point coordinates must be finite and within {MAX_COORDINATE:g} m")
    length2 = _dot(nrm, nrm)
    if not np.all(np.abs(length2 - 1.0) <= 2.0 * NORMAL_TOLERANCE):  # |n|^2 - 1 ~ 2 (|n| - 1); NaN fails
        bad = np.flatnonzero(~(np.abs(length2 - 1.0) <= 2.0 * NORMAL_TOLERANCE))[0]
        if not np.all(np.isfinite(nrm[:, bad])):
            raise BadInput(f"extended_fpfh: normals contain non-finite values (first at point {bad})")
        raise BadInput(f"extended_fpfh: normals must be unit vectors, normal {bad} has length "
                       f"{np.sqrt(length2[bad]):g}")
    nrm = nrm / np.sqrt(length2)  # a new array: the caller's normals stay as they are
    count = pts.shape[1]
    mean_normal = nrm.sum(axis=1) / count
    mean_length = float(np.linalg.norm(mean_normal))
    if not mean_length >= MIN_MEAN_NORMAL:
        raise BadInput(f"extended_fpfh: the normals cancel in their mean (length {mean_length:g}), "
                       "the centroid has no normal")
    theta, alpha, phi, valid = pair_features(pts.sum(axis=1) / count, mean_normal / mean_length, pts, nrm)
    return _histograms(np.stack([theta, alpha, phi]), valid, bins, 100.0 / (count - 1))


def fit_pca(histograms: np.ndarray, components: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """PCA of ``histograms`` (M, D) to K = ``components`` (000 IV-B): (mu (D,), Phi^T (K, D)), so
    x = Phi^T (h - mu). scikit-learn's PCA (``seed``: its random_state, used by its randomized
    solver when it picks it), components in decreasing variance with its deterministic signs.

    Raises BadInput unless M >= K + 1 (M centred samples span at most M - 1 directions), K <= D,
    and the K-th component carries variance (MIN_RELATIVE_VARIANCE of the first): K components the
    data do not support would be arbitrary directions, so the feature is never padded.
    """
    check_number("fpfh-pca: components", components, integer=True, at_least=1)
    h = np.asarray(histograms, dtype=np.float64)
    if h.ndim != 2 or not np.all(np.isfinite(h)):
        raise BadInput(f"fpfh-pca: histograms must be a finite (M, D) array, got shape {h.shape}")
    m, dim = h.shape
    if components > dim:
        raise BadInput(f"fpfh-pca: {components} components from {dim}-bin histograms; at most {dim}")
    if m < components + 1:
        raise BadInput(f"fpfh-pca: {m} histograms cannot support {components} principal components; "
                       f"fit needs at least components + 1 = {components + 1}")
    try:
        from sklearn.decomposition import PCA
    except ImportError as exc:
        raise ImportError("fpfh-pca needs scikit-learn: pip install 'shapeservo[learn]'") from exc
    pca = PCA(n_components=components, random_state=seed).fit(h)
    variance = pca.explained_variance_
    supported = int(np.sum(variance > MIN_RELATIVE_VARIANCE * variance[0])) if variance[0] > 0 else 0
    if supported < components:
        raise BadInput(f"fpfh-pca: the {m} histograms vary along only {supported} directions, which cannot "
                       f"support {components} principal components; explore more shapes or lower "
                       "fpfh-pca.components")
    return pca.mean_.copy(), pca.components_.copy()


@dataclass(frozen=True)
class FpfhPcaConfig:
    """``bins`` per angle (3 bins in all), ``components`` K of the PCA; normals from at most
    ``normal_max_nn`` neighbours within ``normal_radius`` m; clouds of fewer than ``min_points``
    points refused; ``seed`` the PCA's random_state."""

    bins: int = 45
    components: int = 30
    normal_radius: float = 0.02
    normal_max_nn: int = 30
    min_points: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        check_number("fpfh-pca.bins", self.bins, integer=True, at_least=1)
        check_number("fpfh-pca.components", self.components, integer=True, at_least=1, at_most=3 * self.bins)
        check_number("fpfh-pca.normal_radius", self.normal_radius, above=0)
        check_number("fpfh-pca.normal_max_nn", self.normal_max_nn, integer=True, at_least=3)
        check_number("fpfh-pca.min_points", self.min_points, integer=True, at_least=3)
        check_number("fpfh-pca.seed", self.seed, integer=True, at_least=0, at_most=2**32 - 1)


class FpfhPcaFeature:
    """s: (K,) PCA scores x = Phi^T (h - mu) of the cloud's extended FPFH h (000 IV), K = components.

    Normals come from Open3D (:func:`~shapeservo.cloud_ops.estimate_normals`), oriented towards the
    frame's camera, as a depth camera sees the surface; a cloud's own normals are not read. ``fit``
    on the exploration's percepts (at least components + 1, varied enough: see :func:`fit_pca`)
    learns mu and Phi; the feature is unusable (NotFitted) before. ``reset(info)`` keeps them: the
    PCA belongs to the exploration, not to an episode, and nothing passes from frame to frame.
    """

    config_class = FpfhPcaConfig
    point_dim = 1
    unit = ""

    def __init__(self, cfg: FpfhPcaConfig | None = None) -> None:
        self.cfg = cfg or FpfhPcaConfig()
        self.dim = self.cfg.components
        self._mean: np.ndarray | None = None
        self._basis: np.ndarray | None = None

    def reset(self, info: ObjectInfo) -> None:
        """Start an episode: nothing to forget, the fitted PCA stays."""

    def histogram(self, percept: Percept) -> np.ndarray:
        """The percept's cloud (N, 3) -> its extended FPFH h (3 bins,), normals facing the camera."""
        if percept.cloud is None or percept.frame is None:
            raise BadInput("fpfh-pca needs a percept with a cloud and its frame (the camera orients the normals)")
        points = percept.cloud.points
        if len(points) < self.cfg.min_points:
            raise BadInput(f"fpfh-pca: {len(points)} points, need {self.cfg.min_points}")
        normals = estimate_normals(points, self.cfg.normal_radius, self.cfg.normal_max_nn,
                                   percept.frame.camera_position)
        return extended_fpfh(points, normals, self.cfg.bins)

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Fit mu and Phi on the percepts' histograms; on BadInput the previous fit stays."""
        percepts = list(percepts)
        need = self.cfg.components + 1
        if len(percepts) < need:
            raise BadInput(f"fpfh-pca: {len(percepts)} percepts cannot support {self.cfg.components} principal "
                           f"components; fit needs at least components + 1 = {need}")
        histograms = np.stack([self.histogram(p) for p in percepts])
        self._mean, self._basis = fit_pca(histograms, self.cfg.components, self.cfg.seed)

    def _pca(self) -> tuple[np.ndarray, np.ndarray]:
        """(mu (3 bins,), Phi^T (K, 3 bins)), or NotFitted."""
        if self._mean is None or self._basis is None:
            raise NotFitted("fpfh-pca: call fit(percepts) on the exploration's percepts first")
        return self._mean, self._basis

    def project(self, histogram: np.ndarray) -> np.ndarray:
        """h (3 bins,) -> x = Phi^T (h - mu) (K,) (000 IV-B)."""
        mean, basis = self._pca()
        return basis @ (histogram - mean)

    def __call__(self, percept: Percept) -> np.ndarray:
        mean, basis = self._pca()  # before the normals: an unfitted feature fails fast
        return basis @ (self.histogram(percept) - mean)
