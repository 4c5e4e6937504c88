"""fpfh-pca: the extended FPFH of the whole cloud, projected on its principal components (000 IV).

The extended FPFH (000 IV-A) is the centroid-relative part of PCL's Viewpoint Feature Histogram:
one global (3 bins,) histogram of the pair features (3) between the cloud's centroid and every
point. PCA fitted on the exploration's histograms maps it to K scores, x = Phi^T (h - mu)
(000 IV-B). scikit-learn (the ``shapeservo[learn]`` extra) is imported only by ``fit``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shapeservo.cloud_ops import MAX_COORDINATE, estimate_normals
from shapeservo.errors import BadInput, NotFitted
from shapeservo.extras import require
from shapeservo.types import ObjectInfo, Percept, as_array, check_number

# Normals must be unit vectors to this tolerance (float32 normals pass); they are renormalised.
NORMAL_TOLERANCE = 1e-4
# Normals whose squared lengths are all within this of 1 are unit to rounding (Open3D's: 1e-15) and
# used as they are: dividing them by their lengths would move them by at most half of it.
UNIT_ROUNDING = 1e-14
# Below this length the mean of unit normals has cancelled: its direction is rounding noise.
MIN_MEAN_NORMAL = 1e-6
# A principal component whose variance is below this fraction of the first one's is not in the data.
MIN_RELATIVE_VARIANCE = 1e-10
# A point whose squared distance from the centroid's normal line, s^2 |dp|^2, is below this share of
# the cloud's largest |dp|^2 lies on that line (its pair undefined): rounding leaves some 1e-16 there.
ON_LINE = 1e-12
# The most bins a part: 000 uses 45; beyond this the histogram is mostly empty bins (and memory).
MAX_BINS = 10_000


def _pair_features(work: np.ndarray, source_normal: Sequence[float]) -> np.ndarray:
    """PCL's ``computePairFeatures`` of (the centroid c, unit ``source_normal`` n_s (3,)) against
    every (p_i, unit n_i): (theta, alpha, phi) as rows (3, M) of the M points whose pair is defined.

    ``work`` (14, N) holds n_i in rows 0-2 and dp_i = p_i - c in rows 3-5 on entry; rows 6-13 are
    overwritten with n_s x n_i (3 rows), g = n_s . n_i, a = n_s . dp, b = n_i . dp, |dp|^2 and
    T = dp . (n_s x n_i), from one matrix product and one einsum.

    PCL: d = dp / |dp|; swap source and target when the target's normal makes the smaller angle
    with the line (|n_i . d| > |n_s . d|, the order acos gives), so that u = the source's normal,
    t = the target's, d -> -d; then (3) in 000 with v = d x u / |d x u|, w = u x v: alpha = v . t,
    phi = u . d, theta = atan2(w . t, u . t); undefined (the point skipped) where p_i is at c or d
    is parallel to u.

    Computed in closed form, which for unit vectors is the same: with (c, c') = (a, b) unswapped,
    (-b, -a) swapped (PCL's test |a| < |b|), s|dp| = |d x u| |dp| = sqrt(|dp|^2 - c^2):
    alpha = T / (s|dp|), phi = c / |dp|, theta = atan2(c' - c g, g s|dp|) (atan2's arguments scaled
    by |dp| > 0). Defined: (s|dp|)^2 above ON_LINE times the largest |dp|^2 (exactly on the line,
    rounding would leave a few ulps), which also excludes p_i at c. Equal to PCL's steps to rounding
    (the same bins but within rounding of a bin edge); at theta = +-pi exactly (w . t an exact zero
    with u . t < 0, which only constructed symmetric clouds give) the sign of that zero picks the
    end bin, and the two orders of operations may give it differently.
    """
    count = work.shape[1]
    x, y, z = source_normal
    # rows: [n_s]_x (so that [n_s]_x n_i = n_s x n_i), then n_s . n_i and n_s . dp
    frame = np.array([0.0, -z, y, 0.0, 0.0, 0.0, z, 0.0, -x, 0.0, 0.0, 0.0, -y, x, 0.0, 0.0, 0.0, 0.0,
                      x, y, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, x, y, z]).reshape(5, 6)
    np.matmul(frame, work[0:6], out=work[6:11])
    np.einsum("kvn,vn->kn", work[0:9].reshape(3, 3, count), work[3:6], out=work[11:14])  # dp . [n_i, dp, n_s x n_i]
    g, ab, dist2, triple = work[9], work[10:12], work[12], work[13]
    magnitude = np.abs(ab)
    c, c_other = np.where(magnitude[0] < magnitude[1], np.negative(ab)[::-1], ab)
    roots = np.empty((2, count))  # s|dp| and |dp|
    np.multiply(c, c, out=roots[0])
    np.subtract(dist2, roots[0], out=roots[0])
    roots[1] = dist2
    valid = None  # every pair defined, the common case
    floor = ON_LINE * np.maximum.reduce(dist2)
    if not np.minimum.reduce(roots[0]) > floor:
        valid = roots[0] > floor
        roots[:, ~valid] = 1.0  # any positive value: these points are dropped below
    np.sqrt(roots, out=roots)
    features = np.empty((3, count))
    np.multiply(c, g, out=features[1])
    np.subtract(c_other, features[1], out=features[1])
    np.multiply(g, roots[0], out=features[2])
    np.arctan2(features[1], features[2], out=features[0])
    np.divide(triple, roots[0], out=features[1])
    np.divide(c, roots[1], out=features[2])
    return features if valid is None else features[:, valid]


@functools.cache
def _bin_map(bins: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_histograms`' (3, 1) scales bins / (high - low) and the integer offsets of the three
    parts' slots, for ``bins`` bins a part (read-only)."""
    scale = np.array([[bins / (2.0 * np.pi)], [bins / 2.0], [bins / 2.0]])
    offset = (bins + 1) * np.arange(3, dtype=np.intp)[:, None]
    scale.setflags(write=False)
    offset.setflags(write=False)
    return scale, offset


def _histograms(features: np.ndarray, bins: int, increment: float) -> np.ndarray:
    """(theta, alpha, phi) rows (3, M) -> [theta | alpha | phi] (3 bins,), ``increment`` per point in
    bin floor(bins (x - low) / (high - low)) clipped to [0, bins - 1], as PCL's VFH bins.

    low = -pi, -1, -1 is -(high - low) / 2, so the bin is floor(y) with y = x bins / (high - low)
    + bins / 2. Every value is within rounding of its range, so -1 < y <= bins: truncation towards
    zero is floor clipped at 0, and y = bins (x at its high end) lands in a spare bin per part that
    is added to bin bins - 1. The parts' offsets are added to the truncated integers (added to y
    before truncation, a larger sum would round more values just under a bin edge up into the
    next bin). All three parts in one bincount. ``features`` is overwritten.
    """
    scale, offset = _bin_map(bins)
    features *= scale
    features += bins / 2.0
    index = features.astype(np.intp)
    index += offset  # each part gets a spare bin past its end for y = bins, folded back below
    counts = np.bincount(index.ravel(), minlength=3 * (bins + 1)).reshape(3, bins + 1)
    counts[:, bins - 1] += counts[:, bins]
    return (counts[:, :bins] * increment).ravel()


def extended_fpfh(points: np.ndarray, normals: np.ndarray, bins: int = 45) -> np.ndarray:
    """The extended FPFH (000 IV-A, Fig. 4): points, normals (N, 3) -> h (3 bins,).

    Source: the centroid c = mean(p_i) with n_c = mean(n_i) / |mean(n_i)|; target: every point.
    Each pair's (theta, alpha, phi) are (3) in 000 as PCL's ``computePairFeatures`` computes them
    (see :func:`_pair_features`, including its swap of source and target). h = [theta | alpha | phi],
    ``bins`` bins each: theta over [-pi, pi], alpha and phi over [-1, 1] (the original VFH; PCL 1.13
    bins alpha and phi over [-pi, pi] instead), values at or past an end in the end bin. Every point
    adds 100 / (N - 1) to its bin of each histogram, as PCL's VFH does; a point whose pair features
    are undefined (at c, or on the line through c along the normal) adds nothing, so each part sums
    to 100 (valid points) / (N - 1). Float64 throughout (PCL: float32; in float32 a point near a
    bin edge moves to the next bin in about 3 % of 2048-point bent sheets); normals are renormalised
    unless they are unit to rounding (UNIT_ROUNDING). Vectorised: a fixed sequence of about 50 array
    operations over all points, no Python loop per point (0.1 ms at 2048 points,
    benchmarks/fpfh_speed.py).

    Raises BadInput: fewer than 3 points, shapes that differ, coordinates non-finite or beyond
    MAX_COORDINATE m, normals non-finite or not of unit length (NORMAL_TOLERANCE), normals whose
    mean cancels (n_c undefined), no point with a defined pair feature, bins above MAX_BINS.
    """
    check_number("extended_fpfh: bins", bins, integer=True, at_least=1, at_most=MAX_BINS)
    pts = as_array("extended_fpfh: points", points, (None, 3), copy=False)  # copied into work below
    nrm = as_array("extended_fpfh: normals", normals, (None, 3), copy=False)
    if nrm.shape != pts.shape:
        raise BadInput(f"extended_fpfh: normals {nrm.shape} and points {pts.shape} differ in shape")
    count = len(pts)
    if count < 3:
        raise BadInput(f"extended_fpfh: needs at least 3 points, got {count}")
    work = np.empty((14, count))  # columns; rows 0-2 n_i, 3-5 p_i, then see _pair_features
    unit, dp = work[0:3], work[3:6]
    unit[...] = nrm.T
    dp[...] = pts.T
    if not (np.minimum.reduce(dp, axis=None) >= -MAX_COORDINATE
            and np.maximum.reduce(dp, axis=None) <= MAX_COORDINATE):  # NaN fails both
        raise BadInput(f"extended_fpfh: point coordinates must be finite and within {MAX_COORDINATE:g} m")
    length2 = np.add.reduce(np.square(unit), axis=0)
    shortest, longest = np.minimum.reduce(length2), np.maximum.reduce(length2)
    # |n|^2 - 1 ~ 2 (|n| - 1); NaN fails both
    if not (shortest >= 1.0 - 2.0 * NORMAL_TOLERANCE and longest <= 1.0 + 2.0 * NORMAL_TOLERANCE):
        bad = int(np.flatnonzero(~(np.abs(length2 - 1.0) <= 2.0 * NORMAL_TOLERANCE))[0])
        if not np.all(np.isfinite(nrm[bad])):
            raise BadInput(f"extended_fpfh: normals contain non-finite values (first at point {bad})")
        raise BadInput(f"extended_fpfh: normals must be unit vectors, normal {bad} has length "
                       f"{np.sqrt(length2[bad]):g}")
    if not (shortest >= 1.0 - UNIT_ROUNDING and longest <= 1.0 + UNIT_ROUNDING):
        unit /= np.sqrt(length2)
    means = np.add.reduce(work[0:6], axis=1, keepdims=True)  # count mean(n_i), count c
    means /= count
    mean_normal = means[0:3, 0].tolist()
    mean_length = math.hypot(*mean_normal)
    if not mean_length >= MIN_MEAN_NORMAL:
        raise BadInput(f"extended_fpfh: the normals cancel in their mean (length {mean_length:g}), "
                       "the centroid has no normal")
    dp -= means[3:6]
    features = _pair_features(work, [m / mean_length for m in mean_normal])
    if not features.shape[1]:
        raise BadInput(f"extended_fpfh: no point of {count} has a defined pair feature (every one at the centroid "
                       "or on the line through it along its normal); the histogram would be empty")
    return _histograms(features, bins, 100.0 / (count - 1))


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
    require("fpfh-pca", "sklearn")
    from sklearn.decomposition import PCA

    pca = PCA(n_components=components, random_state=seed).fit(h)
    variance = pca.explained_variance_
    supported = int(np.sum(variance > MIN_RELATIVE_VARIANCE * variance[0])) if variance[0] > 0 else 0
    if supported < components:
        raise BadInput(f"fpfh-pca: the {m} histograms vary along only {supported} directions, which cannot "
                       f"support {components} principal components; explore more shapes or lower "
                       "fpfh-pca's components (--set feature.components=K)")
    return pca.mean_.copy(), pca.components_.copy()


# the fit's clouds must move their centroid (m) and second moments (m^2) at least this much (RMS)
# for the pose block to have a scale
MIN_POSE_SPREAD = (1e-4, 1e-7)
_UPPER = np.triu_indices(3)  # xx, xy, xz, yy, yz, zz


def pose_moments(points: np.ndarray) -> np.ndarray:
    """(9,) the cloud's pose: its centroid (3,) in m, then the upper triangle of its covariance
    (xx, xy, xz, yy, yz, zz) in m^2, which turns with the object where the histogram cannot."""
    centre = points.mean(axis=0)
    d = points - centre
    cov = d.T @ d / len(points)
    return np.concatenate([centre, cov[_UPPER]])


@dataclass(frozen=True)
class FpfhPcaConfig:
    """``bins`` per angle (3 bins in all), ``components`` K of the PCA; normals from at most
    ``normal_max_nn`` neighbours within ``normal_radius`` m; clouds of fewer than ``min_points``
    points refused; ``seed`` the PCA's random_state. ``pose``: append the cloud's pose moments (9,):
    centroid and covariance, :func:`pose_moments`, each block scaled on the fit's percepts so that
    its spread equals the PCA scores' (a departure from 000: the extended FPFH is invariant to
    moving or turning the object rigidly, so without them the servo cannot see, and drifts along,
    every gripper motion that moves the whole object; False gives 000's feature)."""

    bins: int = 45
    components: int = 30
    normal_radius: float = 0.02
    normal_max_nn: int = 30
    min_points: int = 20
    pose: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        check_number("fpfh-pca.bins", self.bins, integer=True, at_least=1, at_most=MAX_BINS)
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
    learned = True
    point_dim = 1
    unit = ""

    def __init__(self, cfg: FpfhPcaConfig | None = None) -> None:
        self.cfg = cfg or FpfhPcaConfig()
        self.dim = self.cfg.components + (9 if self.cfg.pose else 0)
        self._mean: np.ndarray | None = None
        self._basis: np.ndarray | None = None
        self._pose = np.zeros(9)  # the fit's mean pose moments and the scales that match their spread
        self._pose_scale = np.ones(9)

    @staticmethod
    def fit_needs(cfg: FpfhPcaConfig) -> tuple[int, str, str]:
        """(the fewest percepts ``fit`` accepts, what for, the setting that asks for less):
        components + 1 (see :func:`fit_pca`)."""
        return cfg.components + 1, f"{cfg.components} principal components", "feature.components"

    def reset(self, info: ObjectInfo) -> None:
        """Start an episode: nothing to forget, the fitted PCA stays."""

    def histogram(self, percept: Percept) -> np.ndarray:
        """The percept's cloud (N, 3) -> its extended FPFH h (3 bins,), normals facing the camera."""
        if not isinstance(percept, Percept):
            raise BadInput(f"fpfh-pca reads a Percept, got {type(percept).__name__}")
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
        mean, basis = fit_pca(histograms, self.cfg.components, self.cfg.seed)
        if self.cfg.pose:
            poses = np.stack([pose_moments(p.cloud.points) for p in percepts])
            scores = (histograms - mean) @ basis.T
            target = float(np.sqrt(np.mean(scores**2)))
            scale = np.empty(9)
            for block, floor in zip((slice(0, 3), slice(3, 9)), MIN_POSE_SPREAD):
                spread = float(np.sqrt(np.mean((poses[:, block] - poses[:, block].mean(axis=0)) ** 2)))
                if not spread > floor:
                    raise BadInput(f"fpfh-pca: the fit's clouds never move or turn (pose spread {spread:.2g}, "
                                   f"need {floor}); no scale for the pose block (pose=false?)")
                scale[block] = target / spread
            self._pose, self._pose_scale = poses.mean(axis=0), scale
        self._mean, self._basis = mean, basis

    def _pca(self) -> tuple[np.ndarray, np.ndarray]:
        """(mu (3 bins,), Phi^T (K, 3 bins)), or NotFitted."""
        if self._mean is None or self._basis is None:
            raise NotFitted("fpfh-pca: call fit(percepts) on the exploration's percepts first")
        return self._mean, self._basis

    def project(self, histogram: np.ndarray) -> np.ndarray:
        """h (3 bins,) -> x = Phi^T (h - mu) (K,) (000 IV-B); BadInput on another shape or non-finite values."""
        mean, basis = self._pca()
        return basis @ (as_array("fpfh-pca: histogram", histogram, mean.shape, finite=True) - mean)

    def __call__(self, percept: Percept) -> np.ndarray:
        """(K,) PCA scores, then (pose) the scaled pose moments' offset (9,)."""
        mean, basis = self._pca()  # before the normals: an unfitted feature fails fast
        x = basis @ (self.histogram(percept) - mean)
        if not self.cfg.pose:
            return x
        return np.concatenate([x, self._pose_scale * (pose_moments(percept.cloud.points) - self._pose)])
