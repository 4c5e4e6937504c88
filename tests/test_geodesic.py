"""Geodesic distances on point clouds for 001's geodesic loss ((11)-(12)): known answers on a line,
a plane grid and a half-cylinder, bridged components, duplicates, the anchor approximation and bad input."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from shapeservo.errors import BadInput
from shapeservo.offline.geodesic import AnchorGeodesics, anchor_geodesics, geodesic_distances, knn_graph

SPACING = 0.01


def line(n, start=(0.0, 0.0, 0.0), direction=(1.0, 2.0, 2.0)):
    """(n, 3) points SPACING apart along a straight line."""
    unit = np.asarray(direction) / np.linalg.norm(direction)
    return np.asarray(start) + SPACING * np.arange(n)[:, None] * unit


def plane_grid(side):
    """(side * side, 3) points of a square grid SPACING apart in a tilted plane; row-major (row, column)."""
    i, j = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    u, v = np.array([1.0, 0.0, 1.0]) / np.sqrt(2), np.array([0.0, 1.0, 0.0])
    return SPACING * (i.reshape(-1, 1) * u + j.reshape(-1, 1) * v)


def test_a_straight_line_measures_index_gaps():
    pts = line(30)
    index = np.arange(30)
    expected = SPACING * np.abs(index[:, None] - index[None, :])
    np.testing.assert_allclose(geodesic_distances(pts, k=3), expected, rtol=0, atol=1e-12)


def test_a_plane_grid_is_exact_along_rows_columns_and_diagonals():
    side = 8
    geo = geodesic_distances(plane_grid(side), k=8).reshape(side, side, side, side)
    r = np.arange(side)
    for a in range(side):
        for b in range(side):
            # same row, same column: |b - a| steps of SPACING
            np.testing.assert_allclose(geo[a, r, b, r], SPACING * abs(b - a), atol=1e-12)
            np.testing.assert_allclose(geo[r, a, r, b], SPACING * abs(b - a), atol=1e-12)
    for a in range(side):
        for b in range(side):
            # the main diagonal and the anti-diagonal: sqrt(2) SPACING a step
            np.testing.assert_allclose(geo[a, a, b, b], np.sqrt(2) * SPACING * abs(b - a), atol=1e-12)
            np.testing.assert_allclose(geo[a, side - 1 - a, b, side - 1 - b],
                                       np.sqrt(2) * SPACING * abs(b - a), atol=1e-12)


def test_a_half_cylinder_follows_the_arc_not_the_chord():
    radius, turns, rows = 0.05, 60, 6
    theta = np.linspace(0.0, np.pi, turns)
    axial = SPACING * np.arange(rows)
    th, ax = np.meshgrid(theta, axial, indexing="ij")
    pts = np.column_stack([radius * np.cos(th.ravel()), radius * np.sin(th.ravel()), ax.ravel()])
    row = 2
    sources = np.arange(turns) * rows + row  # one circumferential arc, at the third axial row
    geo = geodesic_distances(pts, k=10, sources=sources[[0, 10]])[:, sources]
    for g, start in zip(geo, (0, 10)):
        arc = radius * np.abs(theta - theta[start])
        chord = np.linalg.norm(pts[sources] - pts[sources[start]], axis=1)
        far = arc > 0.3 * radius  # where arc and chord differ clearly
        assert np.all(np.abs(g - arc) <= 0.03 * arc + 1e-12)
        assert np.all(g[far] > chord[far])
    np.testing.assert_allclose(geo[0, -1], np.pi * radius, rtol=0.03)


def test_separated_clusters_are_bridged_by_their_closest_points():
    # three collinear segments: the bridges join neighbouring segments, so the geodesic is the straight line
    pts = np.vstack([line(10), line(10, start=(0.3, 0.6, 0.6)), line(10, start=(1.0, 2.0, 2.0))])
    geo = geodesic_distances(pts, k=4)
    euclid = cdist(pts, pts)
    assert np.all(np.isfinite(geo))
    np.testing.assert_allclose(geo, euclid, atol=1e-12)


def test_bridges_form_a_spanning_tree_of_the_components():
    rng = np.random.default_rng(3)
    blob = rng.normal(0.0, 0.001, (15, 3))
    a, b, c = np.zeros(3), np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.15, 0.0])
    pts = np.vstack([blob + a, blob + b, blob + c])
    geo = geodesic_distances(pts, k=5)
    euclid = cdist(pts, pts)
    assert np.all(np.isfinite(geo))
    assert np.all(geo >= euclid - 1e-12)
    # b and c are 0.18 m apart but joined through a (0.1 m and 0.15 m bridges): 0.25 m give or take the blobs
    b_to_c = geo[15:30, 30:45]
    assert np.all(np.abs(b_to_c - 0.25) < 0.012)
    assert np.all(b_to_c > euclid[15:30, 30:45] + 0.05)


def test_the_graph_is_symmetric_positive_and_has_k_neighbours():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0.0, 0.1, (200, 3))
    pts[50] = pts[49]  # a duplicate keeps its edge
    graph = knn_graph(pts, k=6)
    assert graph.shape == (200, 200)
    assert abs(graph - graph.T).max() == 0
    assert np.all(graph.data > 0)
    assert np.all(np.diff(graph.indptr) >= 6)
    assert graph[49, 50] > 0
    rows, cols = graph.nonzero()
    np.testing.assert_allclose(np.asarray(graph[rows, cols]).ravel(),
                               np.maximum(np.linalg.norm(pts[rows] - pts[cols], axis=1), 1e-12))


def test_duplicates_sit_at_zero_distance_from_their_original():
    pts = line(30)
    # more copies of point 5 than k + 1: a copy's k neighbours are copies only, zero lengths all
    cloud = np.vstack([pts, np.repeat(pts[[5]], 14, axis=0), pts[[20]]])
    geo = geodesic_distances(cloud, k=10)
    copies = [5, *range(30, 44)]
    assert np.all(np.isfinite(geo))
    assert np.all(geo[np.ix_(copies, copies)] <= 1e-9)
    np.testing.assert_allclose(geo[copies, :30], np.repeat(geo[[5], :30], len(copies), axis=0), atol=1e-9)
    np.testing.assert_allclose(geo[44, :30], geo[20, :30], atol=1e-9)
    np.testing.assert_allclose(geo[:30, :30], SPACING * np.abs(np.subtract.outer(np.arange(30), np.arange(30))),
                               atol=1e-9)


def test_sources_pick_rows_of_the_full_matrix():
    pts = plane_grid(6)
    full = geodesic_distances(pts, k=8)
    np.testing.assert_array_equal(geodesic_distances(pts, k=8, sources=np.array([3, 0, 35])), full[[3, 0, 35]])
    assert geodesic_distances(pts, k=8, sources=np.array([], dtype=int)).shape == (0, 36)


def test_every_point_an_anchor_gives_the_exact_matrix():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0.0, 0.1, (150, 3))
    exact = geodesic_distances(pts, k=8)
    result = anchor_geodesics(pts, anchors=150, k=8)
    np.testing.assert_array_equal(result.anchors, np.arange(150))
    np.testing.assert_array_equal(result.assignment, np.arange(150))
    np.testing.assert_allclose(result.dense(), exact, rtol=1e-6)
    np.testing.assert_allclose(anchor_geodesics(pts, anchors=1000, k=8).dense(), exact, rtol=1e-6)


def bent_sheet(n, seed):
    """(n, 3) random points on a 0.3 m x 0.05 m sheet bent into a wave, a partial view of a sponge or scarf."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0.0, 0.3, n), rng.uniform(0.0, 0.05, n)
    return np.column_stack([u, v, 0.03 * np.sin(20.0 * u)])


def test_fewer_anchors_approximate_within_twice_the_anchor_spacing():
    pts = bent_sheet(800, seed=2)
    exact = geodesic_distances(pts, k=10)
    result = anchor_geodesics(pts, anchors=64, k=10)
    assert result.anchors.dtype == np.int64 and result.assignment.dtype == np.int64
    assert result.distances.dtype == np.float32 and result.distances.shape == (64, 64)
    assert len(np.unique(result.anchors)) == 64
    np.testing.assert_array_equal(result.distances, result.distances.T)
    np.testing.assert_array_equal(np.diag(result.distances), 0.0)
    np.testing.assert_array_equal(result.assignment[result.anchors], np.arange(64))
    # every point's nearest anchor (Euclidean)
    nearest = np.argmin(cdist(pts, pts[result.anchors]), axis=1)
    np.testing.assert_array_equal(result.assignment, nearest)
    # triangle inequality: an entry is off by at most its points' geodesics to their anchors
    to_anchor = exact[np.arange(800), result.anchors[result.assignment]]
    error = np.abs(result.dense() - exact)
    assert np.all(error <= to_anchor[:, None] + to_anchor[None, :] + 1e-6)
    # and the anchor spacing (the farthest any point lies from its anchor) bounds those
    spacing = np.max(np.linalg.norm(pts - pts[result.anchors[result.assignment]], axis=1))
    assert error.max() <= 2.5 * spacing  # graph paths zig-zag a little: 2.15 here


def test_anchors_on_a_cloud_with_few_distinct_points():
    pts = np.repeat(line(20), 3, axis=0)  # 60 points, 20 distinct
    result = anchor_geodesics(pts, anchors=40, k=4)
    assert len(result.anchors) == 20
    index = np.repeat(np.arange(20), 3)
    np.testing.assert_allclose(result.dense(), SPACING * np.abs(np.subtract.outer(index, index)), atol=1e-6)


def test_anchor_choice_is_deterministic():
    pts = bent_sheet(500, seed=4)
    first, second = anchor_geodesics(pts, anchors=32), anchor_geodesics(pts, anchors=32)
    np.testing.assert_array_equal(first.anchors, second.anchors)
    np.testing.assert_array_equal(first.distances, second.distances)


@pytest.mark.parametrize("points, k, match", [
    (np.zeros((20, 2)), 3, "shape"),
    (np.zeros((3, 20, 3)), 3, "shape"),
    (np.vstack([line(19), [[np.nan, 0.0, 0.0]]]), 3, "non-finite"),
    (line(20), 0, "k must be an integer >= 1"),
    (line(20), 2.5, "k must be an integer"),
    (line(5), 5, "need at least k \\+ 1 = 6"),
])
def test_bad_clouds_are_refused(points, k, match):
    for call in (knn_graph, geodesic_distances, anchor_geodesics):
        with pytest.raises(BadInput, match=match):
            call(points, k=k)


@pytest.mark.parametrize("sources, match", [
    (np.array([0.0, 1.0]), "integer point indices"),
    (np.array([[0, 1]]), "1-d array"),
    (np.array([0, 20]), "0 to 19"),
    (np.array([-1]), "0 to 19"),
])
def test_bad_sources_are_refused(sources, match):
    with pytest.raises(BadInput, match=match):
        geodesic_distances(line(20), k=3, sources=sources)


@pytest.mark.parametrize("anchors", [0, -3, 2.0, True])
def test_bad_anchor_counts_are_refused(anchors):
    with pytest.raises(BadInput, match="anchors must be an integer >= 1"):
        anchor_geodesics(line(20), anchors=anchors, k=3)


def test_anchor_geodesics_checks_its_fields():
    with pytest.raises(BadInput, match="distances: expected shape \\(2, 2\\)"):
        AnchorGeodesics(anchors=np.array([0, 1]), assignment=np.array([0, 1]), distances=np.zeros((3, 3)))
    with pytest.raises(BadInput, match="must index the 2 anchors"):
        AnchorGeodesics(anchors=np.array([0, 1]), assignment=np.array([0, 2]), distances=np.zeros((2, 2)))
    for distances in ([[0, 1], [-5, 3]], [[0, 1], [2, 0]], [[1, 1], [1, 0]], [[0, -1], [-1, 0]]):
        with pytest.raises(BadInput, match="non-negative and symmetric with a zero diagonal"):
            AnchorGeodesics(anchors=np.array([0, 1]), assignment=np.array([0, 1]), distances=np.array(distances))
    with pytest.raises(BadInput, match="anchors must be point indices >= 0, got -1"):
        AnchorGeodesics(anchors=np.array([-1, 1]), assignment=np.array([0, 1]), distances=np.zeros((2, 2)))
