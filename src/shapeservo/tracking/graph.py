"""A deformable object followed by a deformation graph (000 VI-A, after DynamicFusion [20]).

The deformation field is a graph of K nodes g_k, sampled uniformly on a reference cloud by
farthest-point sampling, each carrying a rigid transform T_k = (R_k, t_k) in the node-centred
convention of embedded deformation (Sumner et al. 2007, DynamicFusion):

    T_k p = R_k (p - g_k) + g_k + t_k,

so the identity is R_k = I, t_k = 0 and a global rigid motion (R, t) is R_k = R, t_k = R g_k + t - g_k.
A reference point p moves by eq. (6), p~ = sum_{k in S(p)} w_k T_k p over its ``k`` nearest nodes
S(p), with skinning weights w_k = exp(-|p - g_k|^2 / (2 sigma^2)) / Z.

A fit minimises eq. (7) plus one extra term (the departure below),

    E = lambda_data  sum_m (n_d^T (p~_m - p_d))^2                    point-to-plane, eq. (7)
      + lambda_point sum_m |p~_m - p_d|^2                             point-to-point (departure)
      + lambda_reg   sum_i sum_{j in N(i)} |T_i g_j - T_j g_j|^2      ARAP / embedded deformation, eq. (7)

by Gauss-Newton over 6K unknowns (a rotation increment omega_k, applied as R_k <- exp(omega_k) R_k,
and a translation increment per node). (p_d, n_d) is the live point nearest to p~_m and its normal;
correspondences are recomputed at every iteration and one farther than ``max_distance`` is
rejected, so that reference point counts as unseen. Unseen (occluded) parts follow through the
regulariser alone. Each iteration solves the damped normal equations (J^T J + damping I) dx = -J^T r.

Departure from the paper: point-to-plane residuals alone are blind to sliding along a surface
(a flat cloth translated in its own plane leaves every residual at zero), so the fit adds a
point-to-point term on the same correspondences with weight ``lambda_point`` (default 0.1, small
beside lambda_data = 1 so that the plane term dominates across the surface); ``lambda_point = 0``
gives the paper's energy exactly. What it costs: along the surface it converges only linearly, as
point-to-point ICP does, since nearest neighbours are the wrong points until the fit is close (a
5 degree, 1 cm jump of a curved sheet: 28 iterations, against 4 for lambda_point = 0; per-frame
motions of 1-2 mm: 3-4), and on a live cloud sampled anew it leaves a sampling bias (a rigid
jump: 0.5 mm after 40 iterations, against 0.05 mm for lambda_point = 0). What it buys: besides the
slide, the plane term alone leaves an almost flat sheet free to drift in its plane, which the
damping barely holds (a bent sheet seen in part drifted 14 cm off the cloud with lambda_point = 0).
Other choices the paper leaves open: one skinning width sigma for all nodes (the paper's sigma_k
are "predefined"), by default the mean distance from a node to its nearest other node; nearest-
neighbour correspondences, gated when the caller gives the live camera's depth image by
DynamicFusion's projective test (the paper follows DynamicFusion's projective correspondences):
a point the image does not show is unseen. Without that image, a nearest neighbour pairs a hidden
point within ``max_distance`` of where an occluder cuts the surface with that cut, and the
point-to-point term then drags the sheet towards the seen side.

Solving: J's sparsity is fixed by the skinning (each reference point's rows touch the 6k unknowns
of its k nodes, an unseen point's rows are zero), so J^T J is the sum of per-point (6k, 6k) blocks
J_m^T J_m, and points skinned to the same nodes add theirs as one product X^T X of their rows
stacked. A scipy.sparse summation matrix, built in ``reset``, scatters the blocks into the band of
the normal matrix, the unknowns ordered node by node by reverse Cuthill-McKee (a sheet's 384 x 384
matrix then has a band of about 125), which scipy.linalg.solveh_banded factorises. The two data
terms of a point are folded into three rows L_m (p~_m - p_d), L_m^2 = lambda_point I + lambda_data
n_d n_d^T (one row, sqrt(lambda_data) n_d^T, when lambda_point = 0): the same energy and normal
equations as the four rows written out. ``_sparse_system`` writes J out as a scipy.sparse matrix;
the tests check the assembly against it. The general route, J^T J by a scipy.sparse product and
scipy.sparse.linalg.spsolve, took 8 ms and 3 ms an iteration (M = 1600, on a loaded 2-core
machine) against about 1 ms and 0.6 ms this way. A whole fit of 10 iterations, K = 64 nodes onto
N = 2048 live points, took 35 / 45 / 51 ms for M = 1024 / 1600 / 2025 reference points on that
machine (2 vCPUs at a load average of 5.5), of which an iteration is about 0.6 ms of nearest
neighbours, 0.4 ms of warping, 0.8 ms of Jacobian rows and 1.9 ms of normal equations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, solveh_banded
from scipy.sparse.csgraph import reverse_cuthill_mckee
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from shapeservo.cloud_ops import checked_points, farthest_point_indices
from shapeservo.errors import BadInput, TrackLost
from shapeservo.tracking.cpd import one_blas_thread
from shapeservo.tracking.fusion import DepthView
from shapeservo.types import check_number

# the fewest reference / live points a graph or a fit accepts
MIN_POINTS = 4
# a fit in which fewer than this share of the reference points finds a correspondence has lost track
MIN_VISIBLE_SHARE = 0.1
# the neighbourhood that decides whether a reference point lies on its outline
OUTLINE_NEIGHBOURS = 16
# points with the same nodes are summed into the normal equations this many at a time
_CHUNK = 8


@dataclass(frozen=True)
class GraphConfig:
    """nodes: K, sampled by farthest-point sampling on the reference (min(nodes, distinct points));
    k: nearest nodes per point (S in eq. 6); sigma m: skinning width (None: the mean distance from a
    node to its nearest other node); neighbours: graph edges per node, its nearest other nodes (N(i)
    in eq. 7); lambda_data, lambda_reg: eq. (7)'s weights; lambda_point: the point-to-point weight
    (0: the paper's energy); robust m: a data residual longer than this weighs by Huber's rule,
    as if it grew linearly (None: least squares); max_distance m: farther correspondences are rejected; iterations:
    Gauss-Newton iterations per fit; damping: added to the normal equations' diagonal; tolerance:
    a fit stops once the largest translation (m) or rotation (rad) increment is below it; predict:
    how much of each node's motion over the last fit a fit starts from, beyond that fit's state
    (0: from the last state, as 000; 1: constant velocity, its rotation and translation repeated);
    outline, outline_reach_px: how a fit given the live camera's view (``fit(view=...)``) treats
    the reference's own outline. An inner reference point the view does not show (an occluder's
    pixels, or nothing there) is unseen, whatever live point lies near it: a nearest neighbour
    would pair the hidden part's points within ``max_distance`` of where the occluder cuts the
    surface with that cut, and slide the surface along itself toward the seen part frame after
    frame (a still cloth beside a sweeping box: 44 mm in 6 s). A point on the outline (its
    OUTLINE_NEIGHBOURS nearest reference points' centroid lies farther from it than ``outline`` times
    their mean distance) is unseen only beyond ``outline_reach_px`` pixels of every seen pixel: an
    outline that lags a moving cloth steps off the seen pixels at once, and without its pairs
    nothing would draw it back. The outline test assumes evenly spread points (a regular grid or
    a surface thinned to a voxel grid: none flagged inside a grid at 0.3). The share a fit needs
    to stay on track (MIN_VISIBLE_SHARE) counts pairs before the view's test."""

    nodes: int = 64
    k: int = 4
    sigma: float | None = None
    neighbours: int = 6
    lambda_data: float = 1.0
    lambda_reg: float = 30.0
    lambda_point: float = 0.1
    robust: float | None = None
    max_distance: float = 0.02
    iterations: int = 10
    damping: float = 1e-6
    tolerance: float = 1e-6
    predict: float = 0.0
    outline: float = 0.3
    outline_reach_px: int = 4

    def __post_init__(self) -> None:
        check_number("graph.nodes", self.nodes, integer=True, at_least=MIN_POINTS)
        check_number("graph.k", self.k, integer=True, at_least=1)
        if self.sigma is not None:
            check_number("graph.sigma", self.sigma, above=0)
        check_number("graph.neighbours", self.neighbours, integer=True, at_least=1)
        for name in ("lambda_data", "lambda_reg", "lambda_point"):
            check_number(f"graph.{name}", getattr(self, name), at_least=0)
        if not self.lambda_data + self.lambda_point > 0:
            raise BadInput("graph.lambda_data and graph.lambda_point are both 0: no term sees the live cloud")
        check_number("graph.max_distance", self.max_distance, above=0)
        if self.robust is not None:
            check_number("graph.robust", self.robust, above=0)
        check_number("graph.iterations", self.iterations, integer=True, at_least=1)
        # > 0: keeps the normal equations of an unseen node with collinear neighbours solvable
        check_number("graph.damping", self.damping, above=0)
        check_number("graph.tolerance", self.tolerance, at_least=0)
        check_number("graph.predict", self.predict, at_least=0, at_most=1)
        check_number("graph.outline", self.outline, above=0)
        if self.outline >= 1:
            raise BadInput(f"graph.outline must be below 1 (a neighbourhood's centroid is never farther than its "
                           f"mean distance, so no point would be on the outline), got {self.outline:g}")
        check_number("graph.outline_reach_px", self.outline_reach_px, integer=True, at_least=0)


def _transforms(rotations: np.ndarray, translations: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """rotations (K, 3, 3) and translations (K, 3) as finite float64 arrays; BadInput otherwise."""
    R = np.asarray(rotations, dtype=np.float64)
    t = np.asarray(translations, dtype=np.float64)
    if R.shape != (count, 3, 3) or t.shape != (count, 3):
        raise BadInput(f"graph warp: expected rotations ({count}, 3, 3) and translations ({count}, 3), "
                       f"got {R.shape} and {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise BadInput("graph warp: rotations and translations must be finite")
    return R, t


def _skew(a: np.ndarray) -> np.ndarray:
    """(..., 3, 3) the cross-product matrices [a]_x of a (..., 3): [a]_x b = a x b."""
    out = np.zeros(a.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -a[..., 2], a[..., 1]
    out[..., 1, 0], out[..., 1, 2] = a[..., 2], -a[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -a[..., 1], a[..., 0]
    return out


def _moved(local: np.ndarray, anchor: np.ndarray, weights: np.ndarray, idx: np.ndarray, R: np.ndarray,
           t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (6) on precomputed skinning: local (P, k, 3) = p - g_k, anchor (P, k, 3) = g_k, weights
    and idx (P, k). Returns the warped points (P, 3) and the rotated offsets a = R_k (p - g_k) (P, k, 3)."""
    a = np.matmul(R[idx], local[..., None])[..., 0]
    return np.einsum("pk,pki->pi", weights, a + anchor + t[idx]), a


@dataclass(frozen=True, eq=False)
class DeformationGraph:
    """The graph of eq. (6)-(7): nodes (K, 3) g_k; neighbours (K, n) indices of each node's nearest
    other nodes (N(i) of eq. 7); sigma m the skinning width; k the nodes each point is skinned to."""

    nodes: np.ndarray
    neighbours: np.ndarray
    sigma: float
    k: int
    _tree: cKDTree = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_tree", cKDTree(self.nodes))

    @classmethod
    def from_points(cls, points: np.ndarray, cfg: GraphConfig) -> DeformationGraph:
        """The graph of min(cfg.nodes, distinct points) nodes on ``points`` (M, 3), M >= 4 distinct."""
        pts = checked_points(points, "deformation graph: reference", MIN_POINTS)
        distinct = len(np.unique(pts, axis=0))
        if distinct < MIN_POINTS:
            raise BadInput(f"deformation graph: the reference has {distinct} distinct points, need {MIN_POINTS}")
        count = min(cfg.nodes, distinct)
        nodes = pts[farthest_point_indices(pts, count)]
        n = min(cfg.neighbours, count - 1)
        distance, index = cKDTree(nodes).query(nodes, k=n + 1)
        # nodes are distinct, so each node's nearest is itself (distance 0) and comes first
        neighbours = index[:, 1:]
        sigma = float(cfg.sigma) if cfg.sigma is not None else float(np.mean(distance[:, 1]))
        for arr in (nodes, neighbours):
            arr.setflags(write=False)
        return cls(nodes, neighbours, sigma, min(cfg.k, count))

    def __len__(self) -> int:
        return len(self.nodes)

    def skinning(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """S(p) and w_k of eq. (6) for ``points`` (P, 3): (P, k) node indices, nearest first, and
        (P, k) weights exp(-|p - g_k|^2 / (2 sigma^2)) / Z summing to 1."""
        pts = checked_points(points, "graph skinning: points", 0)
        if not len(pts):
            return np.zeros((0, self.k), dtype=np.intp), np.zeros((0, self.k))
        distance, idx = self._tree.query(pts, k=self.k)
        distance, idx = distance.reshape(len(pts), self.k), idx.reshape(len(pts), self.k).astype(np.intp)
        d2 = distance**2
        # shifted by the nearest node's d^2 (Z absorbs it): a point far from every node keeps finite weights
        w = np.exp(-(d2 - d2[:, :1]) / (2.0 * self.sigma**2))
        return idx, w / w.sum(axis=1, keepdims=True)

    def warp(self, points: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
             skin: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Eq. (6): ``points`` (P, 3) moved by the node transforms, rotations (K, 3, 3) and
        translations (K, 3); ``skin``: a precomputed ``skinning(points)``. Returns (P, 3)."""
        pts = checked_points(points, "graph warp: points", 0)
        R, t = _transforms(rotations, translations, len(self.nodes))
        idx, w = self.skinning(pts) if skin is None else (np.asarray(skin[0]), np.asarray(skin[1], dtype=float))
        if idx.shape != (len(pts), self.k) or w.shape != idx.shape:
            raise BadInput(f"graph warp: skin must be two ({len(pts)}, {self.k}) arrays, got {idx.shape}, {w.shape}")
        if len(pts) and (idx.dtype.kind not in "iu" or idx.min() < 0 or idx.max() >= len(self.nodes)):
            raise BadInput(f"graph warp: skin's node indices must be integers in [0, {len(self.nodes)})")
        # sum_k w_k (R_k (p - g_k) + g_k + t_k) = (sum_k w_k R_k) p + sum_k w_k c_k, c_k = g_k + t_k - R_k g_k:
        # the blended (R | c) per point is the sparse (P, K) skinning matrix times the nodes' (K, 12),
        # then three column products (46k voxels in about 3 ms, where a loop over the k slots took 14)
        c = self.nodes + t - np.einsum("kij,kj->ki", R, self.nodes)
        P, k = idx.shape
        skinning = sp.csr_matrix((w.reshape(-1), idx.reshape(-1), np.arange(0, P * k + 1, k)),
                                 shape=(P, len(self.nodes)))
        blend = skinning @ np.concatenate([R.reshape(-1, 9), c], axis=1)  # (P, 12): R row-major, then c
        return (blend[:, 9:] + blend[:, 0:9:3] * pts[:, :1] + blend[:, 1:9:3] * pts[:, 1:2]
                + blend[:, 2:9:3] * pts[:, 2:])

    def edge_residuals(self, rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """(K, n, 3) T_i g_j - T_j g_j for every edge j in N(i): eq. (7)'s regulariser, unweighted."""
        R, t = _transforms(rotations, translations, len(self.nodes))
        return self._edges(R, t)[0]

    def _edges(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The edge residuals (K, n, 3) and the rotated edges b_ij = R_i (g_j - g_i) (K, n, 3)."""
        g = self.nodes
        b = np.matmul(R[:, None], (g[self.neighbours] - g[:, None])[..., None])[..., 0]
        return b + (g + t)[:, None] - (g + t)[self.neighbours], b


@dataclass(frozen=True)
class GraphFit:
    """One fit: rotations (K, 3, 3) and translations (K, 3) the node transforms; warped (M, 3) the
    reference moved by eq. (6); visible (M,) whether each reference point had a correspondence at
    the final state; rms m over the visible points, of their distance to their correspondences;
    iterations the Gauss-Newton updates taken; energy: E (eq. 7 plus the point-to-point term) at
    the final state."""

    rotations: np.ndarray
    translations: np.ndarray
    warped: np.ndarray
    visible: np.ndarray
    rms: float
    iterations: int
    energy: float


def _summation(targets: np.ndarray, keep: np.ndarray, size: int) -> sp.csr_matrix:
    """(size, len(targets)) the 0/1 matrix that adds entry e of a vector into row targets[e] where
    keep[e], and drops it elsewhere."""
    n = len(targets)
    out = sp.csc_matrix((keep.astype(float), np.where(keep, targets, 0), np.arange(n + 1)), shape=(size, n)).tocsr()
    out.eliminate_zeros()
    return out


def _on_outline(points: np.ndarray, tree: cKDTree, ratio: float) -> np.ndarray:
    """(N,) whether each of ``points`` (N, 3) lies on the outline of its cloud: the centroid of its
    OUTLINE_NEIGHBOURS nearest other points lies farther from it than ``ratio`` times their mean
    distance (inside a surface the neighbours surround the point and their centroid is near it)."""
    k = min(OUTLINE_NEIGHBOURS, len(points) - 1)
    distance, idx = tree.query(points, k=k + 1)
    offset = np.linalg.norm(points[idx[:, 1:]].mean(axis=1) - points, axis=1)
    return offset > ratio * distance[:, 1:].mean(axis=1)


def _pairs(columns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (row, column) unknowns, each (P * c * c,), of the (c, c) blocks over the unknowns columns (P, c)."""
    P, c = columns.shape
    return np.repeat(columns, c, axis=1).reshape(-1), np.tile(columns, (1, c)).reshape(-1)


@dataclass(frozen=True)
class _Terms:
    """One iteration's linearisation: rows (M + 1, r, 6k), each point's r rows of J over its k
    nodes' unknowns (zero for an unseen point; the last, zero, pads the chunks), and residuals
    (M, r); the regulariser's rows (E, 3, 9) over (omega_i, delta_i, delta_j) and residuals (E, 3),
    E = K n edges."""

    rows: np.ndarray
    residuals: np.ndarray
    edge_rows: np.ndarray
    edge_residuals: np.ndarray

    @property
    def energy(self) -> float:
        return float(np.sum(self.residuals**2) + np.sum(self.edge_residuals**2))


class GraphTracker:
    """``reset(reference)`` builds the graph on the reference (M, 3) and sets every transform to the
    identity; ``fit(live, live_normals)`` moves the reference onto a live cloud, starting from the
    last fit's transforms, and keeps the result; ``warp(points)`` moves any reference-frame points
    by the current transforms. Deterministic: the same inputs give the same fits."""

    config_class = GraphConfig

    def __init__(self, cfg: GraphConfig | None = None) -> None:
        self.cfg = cfg or GraphConfig()
        self._graph: DeformationGraph | None = None
        self._reference: np.ndarray | None = None
        self._outline: np.ndarray | None = None  # (M,) the reference points on its own outline

    def _need(self) -> DeformationGraph:
        if self._graph is None:
            raise BadInput("graph tracker: no reference yet; call reset(reference) first")
        return self._graph

    @property
    def graph(self) -> DeformationGraph:
        """The deformation graph of the reference; BadInput before ``reset``."""
        return self._need()

    @property
    def reference(self) -> np.ndarray:
        """(M, 3) the reference points; BadInput before ``reset``."""
        self._need()
        return self._reference.copy()

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(rotations (K, 3, 3), translations (K, 3)): the current node transforms (copies)."""
        self._need()
        return self._rotations.copy(), self._translations.copy()

    def reset(self, reference: np.ndarray) -> None:
        """Take ``reference`` (M, 3), M >= 4 distinct points: build the graph, precompute the
        skinning of eq. (6) and the normal equations' summation, and set every transform to the identity."""
        ref = checked_points(reference, "graph tracker: reference", MIN_POINTS).copy()
        graph = DeformationGraph.from_points(ref, self.cfg)
        self._prepare(graph, ref)
        K = len(graph)
        self._rotations = np.tile(np.eye(3), (K, 1, 1))
        self._translations = np.zeros((K, 3))
        self._motion = (self._rotations.copy(), self._translations.copy())  # the last fit's, per node

    def _predicted(self) -> tuple[np.ndarray, np.ndarray]:
        """The state a fit starts from: each node's last transform with ``predict`` times its last
        motion applied again, R <- exp(predict log dR) R with dR = R_t R_{t-1}^T, and t <- t + predict dt."""
        R, t = self._rotations, self._translations
        if self.cfg.predict == 0:
            return R, t
        turn, shift = self._motion
        step = Rotation.from_matrix(turn).as_rotvec() * self.cfg.predict
        return np.matmul(Rotation.from_rotvec(step).as_matrix(), R), t + self.cfg.predict * shift

    def rebase(self, reference: np.ndarray) -> None:
        """Take ``reference`` (M, 3) in the same reference frame as the graph's (a reference grown
        by fusion, 000 VI-B), keeping the graph's nodes and their current transforms."""
        graph = self._need()
        self._prepare(graph, checked_points(reference, "graph tracker: reference", MIN_POINTS).copy())

    def _prepare(self, graph: DeformationGraph, ref: np.ndarray) -> None:
        """The skinning of ``ref`` (M, 3) on ``graph`` and the normal equations' summation."""
        idx, w = graph.skinning(ref)
        # each point's nodes in index order (eq. 6 is a sum, so the order is free): points with the
        # same nodes then have identical columns in J and their blocks J_m^T J_m add before scattering
        order = np.argsort(idx, axis=1, kind="stable")
        idx, w = np.take_along_axis(idx, order, axis=1), np.take_along_axis(w, order, axis=1)
        anchor = graph.nodes[idx]
        ref.setflags(write=False)
        K, (M, k), n = len(graph), idx.shape, graph.neighbours.shape[1]
        size = 6 * K
        # the unknowns (6k,) each point's rows touch, and those of each edge's rows: (omega_i, delta_i, delta_j)
        columns = (6 * idx[..., None] + np.arange(6)).reshape(M, 6 * k)
        edge_columns = np.concatenate([np.broadcast_to(6 * np.arange(K)[:, None, None] + np.arange(6), (K, n, 6)),
                                       6 * graph.neighbours[..., None] + np.arange(3, 6)], axis=2).reshape(K * n, 9)
        # points grouped by their node set, in chunks of at most CHUNK (padded with the zero row M)
        _, group = np.unique(idx, axis=0, return_inverse=True)
        by_group = np.argsort(group.reshape(-1), kind="stable")
        sorted_group = group.reshape(-1)[by_group]
        first = np.searchsorted(sorted_group, sorted_group)  # where each point's group starts
        rank = np.arange(M) - first
        chunk_of = np.cumsum(np.r_[True, (sorted_group[1:] != sorted_group[:-1]) | (rank[1:] % _CHUNK == 0)]) - 1
        chunks = np.full((chunk_of[-1] + 1, _CHUNK), M)
        chunks[chunk_of, rank % _CHUNK] = by_group
        self._chunks = chunks
        # the unknowns renumbered node by node in reverse Cuthill-McKee order of the graph's couplings
        # (nodes sharing a point or an edge), so that the normal matrix is banded
        point_rows, point_cols = _pairs(columns[chunks[:, 0]])
        edge_rows, edge_cols = _pairs(edge_columns)
        rows_all, cols_all = np.concatenate([point_rows, edge_rows]), np.concatenate([point_cols, edge_cols])
        coupled = sp.csr_matrix((np.ones(len(rows_all)), (rows_all // 6, cols_all // 6)), shape=(K, K))
        place = np.empty(K, dtype=np.intp)
        place[reverse_cuthill_mckee(coupled, symmetric_mode=True)] = np.arange(K)
        self._renumber = (6 * place[:, None] + np.arange(6)).reshape(-1)  # graph-order unknown -> banded order
        rows_all, cols_all = self._renumber[rows_all], self._renumber[cols_all]
        upper = rows_all <= cols_all
        self._band = int(np.max((cols_all - rows_all)[upper]))
        # the blocks' upper entries summed into the band (upper form of scipy.linalg.solveh_banded)
        flat = (self._band + rows_all - cols_all) * size + cols_all
        self._targets, where = np.unique(flat[upper], return_inverse=True)
        slot = np.zeros(len(flat), dtype=np.intp)
        slot[upper] = where
        count = len(point_rows)
        self._sum_points = _summation(slot[:count], upper[:count], len(self._targets))
        self._sum_edges = _summation(slot[count:], upper[count:], len(self._targets))
        self._columns, self._edge_columns = columns, edge_columns
        self._band_columns, self._band_edge_columns = self._renumber[columns], self._renumber[edge_columns]
        self._graph, self._reference = graph, ref
        self._outline = None  # found by the first fit given a view
        self._idx, self._weights, self._anchor, self._local = idx, w, anchor, ref[:, None, :] - anchor

    def warp(self, points: np.ndarray) -> np.ndarray:
        """``points`` (P, 3) in the reference frame moved by eq. (6) with the current transforms."""
        graph = self._need()
        return graph.warp(points, self._rotations, self._translations)

    def fit(self, live: np.ndarray, live_normals: np.ndarray, tree: cKDTree | None = None,
            view: DepthView | None = None) -> GraphFit:
        """Register the reference onto ``live`` (N, 3) with unit normals ``live_normals`` (N, 3):
        Gauss-Newton on eq. (7) (plus the point-to-point term) from the last fit's transforms;
        ``tree``: a cKDTree of ``live`` the caller built (and queries too), else one is built;
        ``view``: the live camera's depth image of ``live``; a warped reference point it does not
        show (:meth:`DepthView.shows`: an empty pixel, or hidden behind the seen surface by more
        than ``max_distance``) is unseen, whatever its nearest live point.
        BadInput on bad clouds, TrackLost when fewer than 10% of the reference points find a
        correspondence (counted before the view's test), or when the view shows none of them; the
        previous state then stands."""
        self._need()
        live = checked_points(live, "graph tracker: live", MIN_POINTS)
        normals = checked_points(live_normals, "graph tracker: live normals", 0)
        if normals.shape != live.shape:
            raise BadInput(f"graph tracker: live normals must have the live cloud's shape {live.shape}, "
                           f"got {normals.shape}")
        length = np.linalg.norm(normals, axis=1)
        if not np.all(length > 1e-12):
            raise BadInput("graph tracker: live normals contain zero vectors")
        if tree is not None and tree.n != len(live):
            raise BadInput(f"graph tracker: the tree holds {tree.n} points, the live cloud {len(live)}")
        if view is not None and not isinstance(view, DepthView):
            raise BadInput(f"graph tracker: view must be a DepthView, got {type(view).__name__}")
        return self._fit(live, normals / length[:, None], cKDTree(live) if tree is None else tree, view)

    @one_blas_thread
    def _fit(self, live: np.ndarray, normals: np.ndarray, tree: cKDTree, view: DepthView | None) -> GraphFit:
        c = self.cfg
        M = len(self._reference)
        needed = max(1, math.ceil(MIN_VISIBLE_SHARE * M))
        R, t = self._predicted()
        shown = None if view is None else self._shown_by(view)
        done, step = 0, math.inf
        while True:
            warped, a = _moved(self._local, self._anchor, self._weights, self._idx, R, t)
            distance, nearest = tree.query(warped, distance_upper_bound=c.max_distance)
            visible = np.isfinite(distance)
            if int(visible.sum()) < needed:
                raise TrackLost(f"graph tracker: lost track, {int(visible.sum())} of {M} reference points have a "
                               f"live point within {c.max_distance} m (need {needed}); the previous state stands")
            found = np.where(visible, nearest, 0)
            if shown is not None:
                visible &= shown(warped)
                if not visible.any():
                    raise TrackLost(f"graph tracker: lost track, the view shows none of the {M} reference points "
                                   "near a live point; the previous state stands")
            # an unseen point: correspondence at itself, so its residual is zero; its rows get zero weight
            target = np.where(visible[:, None], live[found], warped)
            final = done == c.iterations or step < c.tolerance
            terms = self._terms(visible, warped - target, normals[found], a, R, t, jacobian=not final)
            if final:
                break
            dx = self._solve(terms)
            R = np.matmul(Rotation.from_rotvec(dx[:, :3]).as_matrix(), R)  # R_k <- exp(omega_k) R_k
            t = t + dx[:, 3:]
            step = float(np.max(np.abs(dx)))
            done += 1
        diff = (warped - target)[visible]
        rms = float(np.sqrt(np.mean(np.sum(diff**2, axis=1))))
        self._motion = (np.matmul(R, self._rotations.transpose(0, 2, 1)), t - self._translations)
        self._rotations, self._translations = R, t
        out = GraphFit(R.copy(), t.copy(), warped, visible, rms, done, terms.energy)
        for arr in (out.rotations, out.translations, out.warped, out.visible):
            arr.setflags(write=False)
        return out

    def _shown_by(self, view: DepthView) -> Callable[[np.ndarray], np.ndarray]:
        """The projective test of a fit given ``view``: warped reference points (M, 3) -> (M,)
        whether the view shows each, the outline's points within ``outline_reach_px`` of its seen
        pixels (the outline found on the first fit given a view since the reference was set)."""
        c = self.cfg
        if self._outline is None:
            self._outline = _on_outline(self._reference, cKDTree(self._reference), c.outline)
        outline, wide = self._outline, view.widened(c.outline_reach_px)

        def shown(warped: np.ndarray) -> np.ndarray:
            out = view.shows(warped, c.max_distance)
            out[outline] = wide.shows(warped[outline], c.max_distance)
            return out
        return shown

    def _terms(self, visible: np.ndarray, diff: np.ndarray, n: np.ndarray, a: np.ndarray, R: np.ndarray,
               t: np.ndarray, jacobian: bool = True) -> _Terms:
        """The linearisation at the state (R, t): diff (M, 3) p~_m - p_d (0 where unseen), n (M, 3)
        the correspondences' normals, a (M, k, 3) the rotated offsets R_k (p_m - g_k); without
        ``jacobian`` the residuals alone (the final state's energy), its rows empty."""
        c = self.cfg
        w = self._weights * visible[:, None]  # (M, k): an unseen point's rows vanish
        M, k = w.shape
        if c.lambda_point == 0:
            L = math.sqrt(c.lambda_data) * n[:, None, :]  # (M, 1, 3): the plane row alone
        else:
            # L_m = sqrt(lp) I + (sqrt(lp + ld) - sqrt(lp)) n n^T, so L_m^2 = lp I + ld n n^T
            root = math.sqrt(c.lambda_point)
            L = (math.sqrt(c.lambda_point + c.lambda_data) - root) * n[:, :, None] * n[:, None, :]
            L[:, [0, 1, 2], [0, 1, 2]] += root
        if c.robust is not None:  # Huber: a residual beyond the threshold weighs as if linear
            norm = np.linalg.norm(diff, axis=1)
            L = L * np.sqrt(np.minimum(1.0, c.robust / np.maximum(norm, 1e-12)))[:, None, None]
        reg = math.sqrt(c.lambda_reg)
        edges, b = self._graph._edges(R, t)
        E = len(self._edge_columns)
        residuals, edge_residuals = np.einsum("mrc,mc->mr", L, diff), reg * edges.reshape(E, 3)
        r = L.shape[1]
        if not jacobian:
            return _Terms(np.zeros((0, r, 6 * k)), residuals, np.zeros((0, 3, 9)), edge_residuals)
        # row l of L_m d p~ / d (omega_k, delta_k) = w_k ((a_k x l)^T, l^T), as l^T (-[a_k]_x) = (a_k x l)^T
        rows = np.empty((M + 1, r, k, 6))  # row M stays zero: the padding of the chunks in _solve
        rows[M] = 0.0
        x, y, z = (a[:, None, :, i] for i in range(3))  # (M, 1, k)
        lx, ly, lz = (L[:, :, None, i] for i in range(3))  # (M, r, 1)
        out = rows[:M]
        out[..., 0], out[..., 1], out[..., 2] = y * lz - z * ly, z * lx - x * lz, x * ly - y * lx
        out[..., 3:] = L[:, :, None, :]
        out *= w[:, None, :, None]
        # d (T_i g_j - T_j g_j) / d (omega_i, delta_i, delta_j) = (-[b_ij]_x, I, -I)
        eye = np.broadcast_to(np.eye(3), (E, 3, 3))
        edge_rows = reg * np.concatenate([-_skew(b.reshape(E, 3)), eye, -eye], axis=2)
        return _Terms(rows.reshape(M + 1, r, 6 * k), residuals, edge_rows, edge_residuals)

    def _solve(self, terms: _Terms) -> np.ndarray:
        """The increment (K, 6), (omega_k, delta_k) per node: (J^T J + damping I) dx = -J^T r."""
        K = len(self._graph)
        size = 6 * K
        r, width = terms.rows.shape[1:]
        # a chunk's points share their columns: their blocks sum to X^T X, X their rows stacked
        X = terms.rows[self._chunks].reshape(len(self._chunks), _CHUNK * r, width)
        E = terms.edge_rows
        band = np.zeros((self._band + 1) * size)
        band[self._targets] = (self._sum_points @ np.matmul(X.transpose(0, 2, 1), X).reshape(-1)
                               + self._sum_edges @ np.matmul(E.transpose(0, 2, 1), E).reshape(-1))
        band = band.reshape(self._band + 1, size)
        band[-1] += self.cfg.damping  # the diagonal
        g = np.bincount(self._band_columns.reshape(-1),
                        np.einsum("mrc,mr->mc", terms.rows[:-1], terms.residuals).reshape(-1), minlength=size)
        g += np.bincount(self._band_edge_columns.reshape(-1),
                         np.einsum("erc,er->ec", E, terms.edge_residuals).reshape(-1), minlength=size)
        try:
            dx = solveh_banded(band, -g, check_finite=False)
        except LinAlgError as exc:
            raise BadInput(f"graph tracker: the normal equations cannot be solved ({exc}); the previous state "
                           "stands") from exc
        if not np.all(np.isfinite(dx)):
            raise BadInput("graph tracker: the normal equations gave a non-finite step; the previous state stands")
        return dx[self._renumber].reshape(K, 6)

    def _sparse_system(self, terms: _Terms) -> tuple[sp.csr_matrix, np.ndarray]:
        """The residual Jacobian J (rows, 6K) as a scipy.sparse matrix and the residuals r (rows,)
        of ``terms``, written out row by row: J^T J and J^T r are what ``_solve`` assembles."""
        size = 6 * len(self._graph)
        blocks = []
        for rows, where in ((terms.rows[:-1], self._columns), (terms.edge_rows, self._edge_columns)):
            P, r, width = rows.shape
            indices = np.broadcast_to(where[:, None], rows.shape)
            blocks.append(sp.csr_matrix((rows.reshape(-1), indices.reshape(-1), np.arange(P * r + 1) * width),
                                        shape=(P * r, size)))
        residuals = np.concatenate([terms.residuals.reshape(-1), terms.edge_residuals.reshape(-1)])
        return sp.vstack(blocks).tocsr(), residuals
