"""rope-curve: k points equally spaced in arc length along the rope's centre line, from its cloud.

Order: a k-nearest-neighbour graph over the voxelised cloud, bridged where occlusion splits it;
its two extremes by a double geodesic sweep; each point's arc parameter from the shortest paths
to both extremes; bin averages along that parameter, smoothed, give the centre polyline, closed
at each tip from the end region's second moment, resampled to k points. The averaged points lie
on the visible surface, so each moves ``surface_offset`` m along its viewing ray towards the
rope's axis: pi/4 of the rope's radius (from ``reset(info)``) unless the config sets it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import cKDTree

from shapeservo.cloud_ops import voxel_downsample
from shapeservo.errors import BadInput, NotFitted
from shapeservo.features.curves import orient, resample_by_arc_length, smooth_polyline
from shapeservo.types import ObjectInfo, Percept, check_number

# A rope seen past occluders falls into a few pieces; bridging is quadratic in their number, and
# a cloud in hundreds of separate pieces is not a rope.
MAX_PIECES = 100


@dataclass(frozen=True)
class RopeCurveConfig:
    """k output points; graph on a ``voxel`` m grid with ``neighbours`` edges per point; bins of
    ``bin_length`` m along the arc, their means smoothed ``smoothing_passes`` times; ends told
    apart by their projection on ``orientation_axis``, or, when they project within
    ``ambiguity`` m, by the previous frame's order. ``surface_offset`` m from the visible surface
    to the axis; None: pi/4 of the radius r given to ``reset(info)`` (pixels sample the visible
    half-circle evenly across the image, so its points lie on average mean sqrt(r^2 - x^2) over
    |x| < r = pi r / 4 in front of the axis)."""

    k: int = 8
    voxel: float = 0.004
    neighbours: int = 12
    bin_length: float = 0.01
    surface_offset: float | None = None
    orientation_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    ambiguity: float = 0.02
    min_points: int = 20
    smoothing_passes: int = 1

    def __post_init__(self) -> None:
        check_number("rope-curve.k", self.k, integer=True, at_least=2)
        check_number("rope-curve.voxel", self.voxel, above=0)
        check_number("rope-curve.neighbours", self.neighbours, integer=True, at_least=1)
        check_number("rope-curve.bin_length", self.bin_length, above=0)
        if self.surface_offset is not None:
            check_number("rope-curve.surface_offset", self.surface_offset, at_least=0)
        axis = self.orientation_axis
        if not (isinstance(axis, tuple | list) and len(axis) == 3):
            raise BadInput(f"rope-curve.orientation_axis must be three numbers, got {axis!r}")
        for i, a in enumerate(axis):
            check_number(f"rope-curve.orientation_axis[{i}]", a)
        if not np.linalg.norm(np.asarray(axis, dtype=float)) > 0:
            raise BadInput(f"rope-curve.orientation_axis must be a non-zero direction, got {axis!r}")
        check_number("rope-curve.ambiguity", self.ambiguity, at_least=0)
        check_number("rope-curve.min_points", self.min_points, integer=True, at_least=3)
        check_number("rope-curve.smoothing_passes", self.smoothing_passes, integer=True, at_least=0)


def knn_graph(points: np.ndarray, neighbours: int) -> csr_matrix:
    """Symmetric (N, N) sparse graph of each point's ``neighbours`` nearest, weighted by distance,
    with the components joined by their shortest bridges (a spanning tree over the components)."""
    n = len(points)
    kk = min(neighbours + 1, n)
    dist, idx = cKDTree(points).query(points, k=kk)
    rows = np.repeat(np.arange(n), kk - 1)
    graph = coo_matrix((dist[:, 1:].ravel(), (rows, idx[:, 1:].ravel())), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    count, labels = connected_components(graph, directed=False)
    if count == 1:
        return graph
    if count > MAX_PIECES:
        raise BadInput(f"rope-curve: the cloud falls into {count} separate pieces, at most {MAX_PIECES} make a rope")
    members = [np.flatnonzero(labels == c) for c in range(count)]
    trees = [cKDTree(points[m]) for m in members]
    bridge_len = np.zeros((count, count))
    bridge_ends: dict[tuple[int, int], tuple[int, int]] = {}
    for a in range(count):
        for b in range(a + 1, count):
            d, j = trees[a].query(points[members[b]])
            i = int(np.argmin(d))
            bridge_len[a, b] = max(d[i], 1e-9)
            bridge_ends[(a, b)] = (int(members[a][j[i]]), int(members[b][i]))
    tree = minimum_spanning_tree(csr_matrix(bridge_len)).tocoo()
    extra_r, extra_c, extra_w = [], [], []
    for a, b in zip(tree.row, tree.col):
        i, j = bridge_ends[(min(a, b), max(a, b))]
        extra_r += [i, j]
        extra_c += [j, i]
        extra_w += [bridge_len[min(a, b), max(a, b)]] * 2
    bridges = coo_matrix((extra_w, (extra_r, extra_c)), shape=(n, n)).tocsr()
    return graph.maximum(bridges)


def arc_parameter(graph: csr_matrix) -> np.ndarray:
    """(N,) arc position of every node between the graph's two geodesic extremes A and B:
    t = (d_A + (L - d_B)) / 2 with L = d_A(B), from a double sweep of shortest paths."""
    d0 = dijkstra(graph, directed=False, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    d_a = dijkstra(graph, directed=False, indices=a)
    b = int(np.argmax(np.where(np.isfinite(d_a), d_a, -1)))
    d_b = dijkstra(graph, directed=False, indices=b)
    length = d_a[b]
    return 0.5 * (d_a + (length - d_b))


class RopeCurveFeature:
    """s: (3k,) stacked rope points, first the end with the smaller projection on the axis.

    Call ``reset(ObjectInfo(radius=...))`` before the first frame unless the config sets
    ``surface_offset``."""

    learned = False
    config_class = RopeCurveConfig
    point_dim = 3
    unit = "m"

    def __init__(self, cfg: RopeCurveConfig | None = None) -> None:
        self.cfg = cfg or RopeCurveConfig()
        self.dim = 3 * self.cfg.k
        self._axis = np.asarray(self.cfg.orientation_axis, dtype=float)
        self._axis /= np.linalg.norm(self._axis)
        self._previous: np.ndarray | None = None
        self._radius: float | None = None

    def reset(self, info: ObjectInfo) -> None:
        """Start an episode: forget the previous frame's order; take the rope's radius from ``info``."""
        self._previous = None
        self._radius = info.radius

    @property
    def surface_offset(self) -> float:
        """m from the visible surface to the rope's axis: the config's, else pi/4 of the radius."""
        if self.cfg.surface_offset is not None:
            return self.cfg.surface_offset
        if self._radius is None:
            raise NotFitted("rope-curve: no rope radius known; call reset(ObjectInfo(radius=...)) "
                            "or set its surface_offset (--set feature.surface_offset=M)")
        return np.pi / 4 * self._radius

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Nothing to learn."""

    def centre_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) rope surface cloud -> (k, 3) unoriented points along its centre line."""
        c = self.cfg
        pts = voxel_downsample(points, c.voxel)
        if len(pts) < c.min_points:
            raise BadInput(f"rope-curve: {len(pts)} points after the {c.voxel} m grid, need {c.min_points}")
        t = arc_parameter(knn_graph(pts, c.neighbours))
        centres = smooth_polyline(self._bin_centres(pts, t), c.smoothing_passes)
        ends = [self._tip(pts, t, centres, end) for end in (0, -1)]
        return resample_by_arc_length(np.concatenate([ends[:1], centres, ends[1:]]), c.k)

    def _bin_centres(self, pts: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(B, 3) mean of the points in each occupied ``bin_length`` interval of ``t`` (N,), in order."""
        scaled = np.clip(t, 0.0, None) / self.cfg.bin_length
        if not scaled.max() < 2**62:
            raise BadInput(f"rope-curve: bin_length {self.cfg.bin_length:g} m is too small for an arc of {t.max():g} m")
        # only the occupied bins, numbered in order: a long arc of short bins allocates nothing more
        _, bins, counts = np.unique(np.floor(scaled).astype(np.int64), return_inverse=True, return_counts=True)
        sums = np.stack([np.bincount(bins, weights=pts[:, i]) for i in range(3)], axis=1)
        centres = sums / counts[:, None]
        if len(centres) < 2:
            raise BadInput("rope-curve: the cloud spans less than two arc bins")
        return centres

    def _tip(self, pts: np.ndarray, t: np.ndarray, centres: np.ndarray, end: int) -> np.ndarray:
        """(3,) the rope's tip beyond the end region (the points within two bins of an extreme).

        Along the end tangent the region's points spread uniformly over its length w, so the tip
        lies at mean + w/2 = mean + sqrt(3) std of their projections: a second-moment estimate
        that the noise of any single extreme point does not move.
        """
        c = self.cfg
        width = 2.0 * c.bin_length
        near = t <= t.min() + width if end == 0 else t >= t.max() - width
        region = pts[near]
        mean = region.mean(axis=0)
        inner = centres[min(2, len(centres) - 1)] if end == 0 else centres[max(-3, -len(centres))]
        tangent = mean - inner
        tangent /= max(np.linalg.norm(tangent), 1e-12)
        return mean + np.sqrt(3.0) * np.std((region - mean) @ tangent) * tangent

    def __call__(self, percept: Percept) -> np.ndarray:
        if percept.cloud is None or percept.frame is None:
            raise BadInput("rope-curve needs a percept with a cloud and its frame")
        offset = self.surface_offset
        pts = self.centre_points(np.asarray(percept.cloud.points))
        rays = pts - percept.frame.camera_position
        lengths = np.linalg.norm(rays, axis=1, keepdims=True)
        if not np.all(lengths > 0):
            raise BadInput("rope-curve: a centre point lies at the camera's optical centre, it has no viewing ray")
        pts = pts + offset * rays / lengths
        pts = orient(pts, self._axis, self._previous, self.cfg.ambiguity)
        self._previous = pts
        return pts.ravel()
