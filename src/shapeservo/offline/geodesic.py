"""Geodesic distances on a point cloud for the keypoint network's geodesic loss ((11)-(12) in 001).

The loss compares W(t) I(t) W(t)^T across frames, where I(t) (N, N) holds the geodesic distances
between the points of cloud X(t). Geodesics are shortest paths in a k-nearest-neighbour graph
whose edges carry Euclidean lengths. A full (N, N) matrix per cloud is too big to cache for a
whole dataset, so ``anchor_geodesics`` keeps M farthest-point anchors and approximates
I(m, n) ~ D[a(m), a(n)], a(m) the nearest anchor of point m; the error of an entry is at most the
geodesic distances of its two points to their anchors (triangle inequality).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

from shapeservo.cloud_ops import farthest_point_indices
from shapeservo.errors import BadInput
from shapeservo.types import as_array, check_number

# csgraph reads a stored zero as "no edge", so two coincident points (a depth camera repeats
# pixels, a resampler pads by duplication) would fall apart; a picometre is far below any
# sensor's resolution, so it keeps them joined without changing a distance that matters.
ZERO_EDGE = 1e-12


def _checked_cloud(points: np.ndarray, k: int) -> np.ndarray:
    check_number("geodesics: k", k, integer=True, at_least=1)
    pts = as_array("geodesics: points", points, (None, 3), finite=True)
    if len(pts) < k + 1:
        raise BadInput(f"geodesics: points has {len(pts)} points, need at least k + 1 = {k + 1}")
    return pts


def _bridged(graph: csr_matrix, points: np.ndarray) -> csr_matrix:
    """``graph`` (N, N) with one edge added per extra connected component, so every point reaches
    every other. Kruskal over the components: the closest pair of components (by their shortest
    Euclidean point pair) is joined first, then the next closest pair not yet joined, and so on,
    which is the minimum spanning tree of the components. A bridge is a straight segment, so a
    geodesic stays finite and never shorter than the straight line between its ends."""
    count, label = connected_components(graph, directed=False)
    if count == 1:
        return graph
    # gap[a, b]: shortest distance from a point of component a to component b, reached from
    # point near[a, b] of a to point far[a, b] of b
    gap = np.full((count, count), np.inf)
    near = np.zeros((count, count), dtype=np.int64)
    far = np.zeros((count, count), dtype=np.int64)
    for b in range(count):
        members = np.flatnonzero(label == b)
        dist, nearest = cKDTree(points[members]).query(points)
        dist[members] = np.inf  # a component is not its own neighbour
        by_component = np.lexsort((dist, label))  # each component's closest point comes first in its run
        pick = by_component[np.searchsorted(label[by_component], np.arange(count))]
        gap[:, b], near[:, b], far[:, b] = dist[pick], pick, members[nearest[pick]]
    # the spanning tree reads a zero as no edge: coincident points in two components still join
    lengths = np.maximum(np.minimum(gap, gap.T), ZERO_EDGE)
    np.fill_diagonal(lengths, 0.0)
    tree = minimum_spanning_tree(lengths).tocoo()
    a, b = tree.row, tree.col
    use_ab = gap[a, b] <= gap[b, a]
    rows = np.where(use_ab, near[a, b], near[b, a])
    cols = np.where(use_ab, far[a, b], far[b, a])
    edges = coo_matrix((tree.data, (rows, cols)), shape=graph.shape)
    return (graph + edges + edges.T).tocsr()


def knn_graph(points: np.ndarray, k: int = 10) -> csr_matrix:
    """Symmetric (N, N) graph joining each of ``points`` (N, 3) to its ``k`` nearest neighbours by
    their Euclidean distance (an edge is kept when either end chose it), with disconnected
    components bridged by their shortest point pairs (see ``_bridged``), so every pair is reachable.
    Coincident points get an edge of ZERO_EDGE m."""
    pts = _checked_cloud(points, k)
    n = len(pts)
    dist, idx = cKDTree(pts).query(pts, k=k + 1)
    rows = np.broadcast_to(np.arange(n)[:, None], idx.shape)
    # drop the point itself; among more than k coincident points it may not be listed first, or at
    # all, so keep the first k entries that are not the point
    other = idx != rows
    keep = other & (np.cumsum(other, axis=1) <= k)
    lengths = np.maximum(dist[keep], ZERO_EDGE)
    # one entry per (row, neighbour): a coo with repeated entries would sum them into a longer edge
    directed = csr_matrix((lengths, (rows[keep], idx[keep])), shape=(n, n))
    return _bridged(directed.maximum(directed.T).tocsr(), pts)


def _checked_sources(sources: np.ndarray, n: int) -> np.ndarray:
    raw = np.asarray(sources)
    if raw.ndim != 1 or (raw.size and raw.dtype.kind not in "iu"):
        raise BadInput(f"geodesics: sources must be a 1-d array of integer point indices, got {raw.dtype} "
                       f"of shape {raw.shape}")
    idx = raw.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise BadInput(f"geodesics: sources must index the {n} points (0 to {n - 1}), got {idx.min()} to {idx.max()}")
    return idx


def geodesic_distances(points: np.ndarray, k: int = 10, sources: np.ndarray | None = None) -> np.ndarray:
    """(S, N) geodesic distances (m) from the points ``sources`` (S,) (every point when None, S = N)
    to every point of ``points`` (N, 3): shortest paths (Dijkstra) in ``knn_graph(points, k)``.
    The entries I(i, j) of (11)-(12) in 001."""
    pts = _checked_cloud(points, k)
    idx = np.arange(len(pts)) if sources is None else _checked_sources(sources, len(pts))
    if idx.size == 0:
        return np.zeros((0, len(pts)))
    # the graph is symmetric already, so the directed search gives the same paths without a transpose
    return dijkstra(knn_graph(pts, k), directed=True, indices=idx)


@dataclass(frozen=True)
class AnchorGeodesics:
    """Geodesics of an (N, 3) cloud through M anchor points.

    anchors: (M,) int64 indices of the anchors into the cloud. assignment: (N,) int64, for each
    point the index into ``anchors`` of its nearest anchor (Euclidean). distances: (M, M) float32,
    symmetric with a zero diagonal, the geodesic distances (m) between the anchors.
    """

    anchors: np.ndarray
    assignment: np.ndarray
    distances: np.ndarray

    def __post_init__(self) -> None:
        anchors = as_array("AnchorGeodesics.anchors", self.anchors, (None,), dtype=np.int64)
        m = len(anchors)
        assignment = as_array("AnchorGeodesics.assignment", self.assignment, (None,), dtype=np.int64)
        distances = as_array("AnchorGeodesics.distances", self.distances, (m, m), dtype=np.float32, finite=True)
        if assignment.size and (assignment.min() < 0 or assignment.max() >= m):
            raise BadInput(f"AnchorGeodesics.assignment must index the {m} anchors, got values "
                           f"{assignment.min()} to {assignment.max()}")
        if anchors.size and anchors.min() < 0:
            raise BadInput(f"AnchorGeodesics.anchors must be point indices >= 0, got {anchors.min()}")
        if not (np.all(distances >= 0) and np.all(np.diag(distances) == 0) and np.array_equal(distances, distances.T)):
            raise BadInput("AnchorGeodesics.distances must be non-negative and symmetric with a zero diagonal")
        object.__setattr__(self, "anchors", anchors)
        object.__setattr__(self, "assignment", assignment)
        object.__setattr__(self, "distances", distances)

    def dense(self) -> np.ndarray:
        """(N, N) float64: the approximation I(m, n) ~ D[a(m), a(n)] (exact when every point is an anchor)."""
        return self.distances[np.ix_(self.assignment, self.assignment)].astype(np.float64)


def anchor_geodesics(points: np.ndarray, anchors: int = 256, k: int = 10) -> AnchorGeodesics:
    """The geodesics of ``points`` (N, 3) through ``anchors`` farthest-point anchors (M = anchors,
    fewer when the cloud has fewer distinct points; every point when anchors >= N, which makes
    ``dense()`` the exact I), with Dijkstra run from the anchors only in ``knn_graph(points, k)``."""
    pts = _checked_cloud(points, k)
    check_number("geodesics: anchors", anchors, integer=True, at_least=1)
    n = len(pts)
    if anchors >= n:
        idx = np.arange(n)
        assignment = np.arange(n)
    else:
        # farthest-point sampling cannot pick more anchors than there are distinct points
        count = min(int(anchors), len(np.unique(pts, axis=0)))
        idx = farthest_point_indices(pts, count)
        assignment = cKDTree(pts[idx]).query(pts)[1]
        # a copy of an anchor ties with it; the anchor itself must map to its own row
        assignment[idx] = np.arange(count)
    dist = dijkstra(knn_graph(pts, k), directed=True, indices=idx)[:, idx]
    # Dijkstra from either end may round differently; the loss expects an exactly symmetric D
    dist = 0.5 * (dist + dist.T)
    np.fill_diagonal(dist, 0.0)
    return AnchorGeodesics(anchors=idx, assignment=assignment, distances=dist.astype(np.float32))
