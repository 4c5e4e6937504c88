"""The deformation-graph tracker (000 VI-A): known answers on analytic surfaces (still, rigidly
moved, slid in their plane, bent behind an occluder), the skinning and the regulariser of eq.
(6)-(7), the normal equations against the scipy.sparse Jacobian, and typed errors."""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput, TrackLost
from shapeservo.tracking.fusion import DepthView
from shapeservo.tracking.graph import DeformationGraph, GraphConfig, GraphFit, GraphTracker, _moved, _on_outline

AXIS = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])


def grid(n: int = 40, size: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(n * n,) x and y of a size x size m grid centred on the origin."""
    x, y = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    return x.ravel(), y.ravel()


def wave(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit normals of z = 0.05 sin(x / 0.05), curved along x only."""
    normals = np.stack([-np.cos(x / 0.05), np.zeros_like(x), np.ones_like(x)], axis=1)
    return (np.stack([x, y, 0.05 * np.sin(x / 0.05)], axis=1),
            normals / np.linalg.norm(normals, axis=1, keepdims=True))


def dome(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit normals of z = 0.03 sin(x / 0.05) cos(y / 0.06), curved both ways (a rigid
    motion of it is seen by point-to-plane residuals alone)."""
    zx = 0.6 * np.cos(x / 0.05) * np.cos(y / 0.06)
    zy = -0.5 * np.sin(x / 0.05) * np.sin(y / 0.06)
    normals = np.stack([-zx, -zy, np.ones_like(x)], axis=1)
    return (np.stack([x, y, 0.03 * np.sin(x / 0.05) * np.cos(y / 0.06)], axis=1),
            normals / np.linalg.norm(normals, axis=1, keepdims=True))


def flat(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([x, y, np.zeros_like(x)], axis=1), np.tile([0.0, 0.0, 1.0], (len(x), 1))


def hinge(x: np.ndarray, y: np.ndarray, angle: float, start: float = -0.08, end: float = -0.02):
    """The flat sheet bent without stretching: flat for x < start, a circular arc turning by
    ``angle`` rad over start..end, then flat again and rigidly turned by ``angle`` (C1-smooth)."""
    radius = (end - start) / angle
    s = np.clip(x, start, end) - start
    beyond = np.maximum(x - end, 0.0)
    X = np.where(x < start, x, start + radius * np.sin(s / radius) + beyond * np.cos(angle))
    Z = np.where(x < start, 0.0, radius * (1 - np.cos(s / radius)) + beyond * np.sin(angle))
    turn = s / radius
    return np.stack([X, y, Z], axis=1), np.stack([-np.sin(turn), np.zeros_like(x), np.cos(turn)], axis=1)


def rigid(degrees: float, translation) -> tuple[np.ndarray, np.ndarray]:
    return Rotation.from_rotvec(np.deg2rad(degrees) * AXIS).as_matrix(), np.asarray(translation, dtype=float)


def node_motion(nodes: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The node transforms of the global motion p -> R p + t: R_k = R, t_k = R g_k + t - g_k."""
    return np.tile(R, (len(nodes), 1, 1)), nodes @ R.T + t - nodes


# ---------------------------------------------------------------------------------------------------------------------
# known answers


def test_a_still_scene_gives_the_identity():
    points, normals = wave(*grid())
    tracker = GraphTracker()
    tracker.reset(points)
    fit = tracker.fit(points, normals)
    assert isinstance(fit, GraphFit)
    K = len(tracker.graph)
    assert K == 64 and fit.rotations.shape == (K, 3, 3) and fit.translations.shape == (K, 3)
    assert np.abs(fit.rotations - np.eye(3)).max() < 1e-6
    assert np.abs(fit.translations).max() < 1e-6
    assert np.abs(fit.warped - points).max() < 1e-6
    assert fit.visible.all() and fit.rms < 1e-9 and fit.energy < 1e-12
    assert fit.iterations <= 1  # the first step is zero
    assert np.abs(tracker.warp(points) - fit.warped).max() < 1e-15  # the same eq. (6), summed in another order


def test_a_rigid_motion_is_found_at_every_node():
    points, normals = dome(*grid())
    R, t = rigid(5.0, [0.006, -0.005, 0.006])  # 5 degrees and 9.8 mm
    live, live_normals = points @ R.T + t, normals @ R.T
    tracker = GraphTracker()
    tracker.reset(points)
    # measured: one fit of 10 iterations leaves 7.6 mm (the point-to-point term, pulled by wrong nearest
    # neighbours, converges only linearly along the surface); the same cloud fitted again from the last
    # state (warm start) converges in 28 iterations in all to ~1e-11
    for _ in range(4):
        fit = tracker.fit(live, live_normals)
    R_true, t_true = node_motion(tracker.graph.nodes, R, t)
    angle = Rotation.from_matrix(np.einsum("kij,kjl->kil", fit.rotations, R_true.transpose(0, 2, 1))).magnitude()
    assert angle.max() < 1e-8
    assert np.abs(fit.translations - t_true).max() < 1e-8
    assert np.linalg.norm(fit.warped - live, axis=1).max() < 1e-8
    assert fit.visible.all() and fit.rms < 1e-8


def test_with_predict_a_steady_motion_is_met_where_the_fit_starts():
    points, normals = dome(*grid())
    step = np.array([0.002, -0.001, 0.0015])  # 2.7 mm a frame, the same every frame
    iterations = {}
    for predict in (0.0, 1.0):
        tracker = GraphTracker(GraphConfig(predict=predict, iterations=60, tolerance=1e-10))
        tracker.reset(points)
        iterations[predict] = [tracker.fit(points + k * step, normals).iterations for k in range(1, 5)]
        assert np.linalg.norm(tracker.warp(points) - (points + 4 * step), axis=1).max() < 1e-9
    # from the last state every fit has 2.7 mm to go; repeating the last motion starts it at the
    # answer once one motion is known, so its first update is already below the tolerance
    assert iterations[0.0] == [3, 3, 3, 3]
    assert iterations[1.0] == [3, 1, 1, 1]


def test_the_papers_energy_follows_a_rigid_motion_onto_a_resampled_cloud(rng):
    # lambda_point = 0 (eq. 7 exactly) on a live cloud sampled anew: point-to-plane converges in a few
    # iterations to within sampling error (measured: 4 iterations, 46 um worst, 21 um mean)
    points, normals = dome(*grid())
    R, t = rigid(5.0, [0.006, -0.005, 0.006])
    samples, sample_normals = dome(*rng.uniform(-0.1, 0.1, (2, 2048)))
    tracker = GraphTracker(GraphConfig(lambda_point=0.0))
    tracker.reset(points)
    fit = tracker.fit(samples @ R.T + t, sample_normals @ R.T)
    error = np.linalg.norm(fit.warped - (points @ R.T + t), axis=1)
    assert fit.iterations < 10
    assert error.max() < 2e-4 and error.mean() < 1e-4, (error.max(), error.mean())


def test_a_huber_weight_keeps_a_patch_of_wrong_points_from_pulling_the_surface_off():
    points, normals = dome(*grid())
    R, t = rigid(2.0, [0.003, -0.002, 0.002])
    live, live_normals = points @ R.T + t, normals @ R.T
    moved = live.copy()
    patch = np.linalg.norm(points[:, :2] - [0.05, 0.05], axis=1) < 0.02  # lifted 12 mm off the surface
    moved[patch] += 0.012 * live_normals[patch]
    pulled = {}
    for robust in (None, 0.003):
        tracker = GraphTracker(GraphConfig(robust=robust, max_distance=0.02, lambda_reg=1.0, lambda_point=1.0))
        tracker.reset(points)
        for _ in range(8):
            fit = tracker.fit(moved, live_normals)
        pulled[robust] = np.linalg.norm(fit.warped - live, axis=1)[patch].mean()
    # measured: 4.2 mm off the true surface unweighted, 2.5 mm with the Huber weight
    assert pulled[0.003] < 0.75 * pulled[None]


def test_an_in_plane_slide_is_seen_only_with_the_point_to_point_term():
    points, normals = flat(*grid())  # grid spacing 5.1 mm; the slide stays under half of it
    slide = np.array([0.002, 0.0015, 0.0])
    seen = GraphTracker()
    seen.reset(points)
    fit = seen.fit(points + slide, normals)
    assert np.abs(fit.translations - slide).max() < 1e-9
    assert np.abs(fit.rotations - np.eye(3)).max() < 1e-9
    assert np.linalg.norm(fit.warped - (points + slide), axis=1).max() < 1e-9
    # the paper's point-to-plane energy has every residual at zero already: it does not move
    blind = GraphTracker(GraphConfig(lambda_point=0.0))
    blind.reset(points)
    fit = blind.fit(points + slide, normals)
    assert np.abs(fit.translations).max() < 1e-12 and fit.energy < 1e-20


def test_an_occluded_region_follows_the_regulariser():
    x, y = grid()
    points, _ = flat(x, y)
    shown = x <= 0.04  # the last 12 of 40 columns, 30% of the sheet, one contiguous strip, never seen
    # 5 mm: about the sheet's point spacing and more than any point moves between frames; at 2 cm the
    # hidden points within 2 cm of the rim pair with it and drag the sheet (measured: visible mean 1.6 mm)
    tracker = GraphTracker(GraphConfig(max_distance=0.005))
    tracker.reset(points)
    for i in range(1, 6):  # bent 0.04 rad more each frame, 0.2 rad (3 cm at the far edge) at the end
        truth, normals = hinge(x, y, 0.04 * i)
        fit = tracker.fit(truth[shown], normals[shown])
    error = np.linalg.norm(fit.warped - truth, axis=1)
    # measured: visible mean 0.65 mm, worst 2.3 mm (in the arc, where lambda_reg = 30 resists bending);
    # hidden mean 1.7 mm, worst 3.1 mm: the flap turns with the visible part next to it
    assert error[shown].mean() < 1e-3 and error[shown].max() < 3e-3, (error[shown].mean(), error[shown].max())
    assert error[~shown].mean() < 2.5e-3 and error[~shown].max() < 4e-3, (error[~shown].mean(), error[~shown].max())
    assert fit.visible[shown].all() and not fit.visible[~shown].any()
    assert np.linalg.norm(truth - points, axis=1)[~shown].min() > 0.015  # while the hidden flap moved 1.9-3.0 cm


def test_outline_points_are_those_on_the_edge_of_the_surface():
    x, y = grid(20)
    points, _ = flat(x, y)
    outline = _on_outline(points, cKDTree(points), 0.3)
    column, row = np.meshgrid(np.arange(20), np.arange(20))
    edge = np.minimum.reduce([column, row, 19 - column, 19 - row]).ravel()
    assert outline[edge == 0].all()  # the outer ring
    assert not outline[edge >= 2].any()  # 16 neighbours of a point two rows in reach no farther than 2 rows


def test_the_cameras_view_keeps_a_still_sheet_still_beside_a_hidden_band():
    """A still sheet with a 6 cm band hidden down its middle, correspondences within 2 cm: the
    hidden points near the band's sides pair with the cut and slide the sheet toward it frame
    after frame; given the camera's view, the hidden points it does not show stay unseen and the
    sheet stays. The band's ends lie on the sheet's outline, whose points within 4 pixels of the
    seen part keep their pairs."""
    x, y = grid()
    points, normals = flat(x, y)
    shown = np.abs(x) > 0.03
    view = DepthView.of(points[shown], np.array([0.0, 0.0, 0.5]), 0.004)
    drift = {}
    for name, given in (("nearest", None), ("view", view)):
        tracker = GraphTracker(GraphConfig(max_distance=0.02, lambda_reg=1.0, lambda_point=1.0))
        tracker.reset(points)
        for _ in range(5):
            fit = tracker.fit(points[shown], normals[shown], view=given)
        drift[name] = np.linalg.norm(fit.warped - points, axis=1)
        assert fit.visible[shown].all()
    # seen with the view: the hidden columns next to the cut (its pixels splat one pixel wide) and
    # the band's ends on the outline, 92 of its 480 points
    assert fit.visible[~shown].sum() < 0.25 * (~shown).sum()
    # measured: by nearest neighbours alone the hidden band's points moved 4.9 mm on average (at
    # most 11 mm); with the view 0.7 mm (at most 1.5 mm)
    assert drift["nearest"][~shown].mean() > 3e-3, drift["nearest"][~shown].mean()
    assert drift["view"][~shown].mean() < 1e-3 and drift["view"].max() < 2.5e-3, (drift["view"][~shown].mean(),
                                                                                  drift["view"].max())


def test_the_outline_pairs_within_its_allowance_beyond_the_seen_pixels():
    """The sheet's last two columns gone from the live cloud: the outline column 10 mm beyond the
    live edge (beyond the 4 mm splat) lands on empty pixels. With no allowance it is unseen; with
    4 pixels (16 mm) it pairs with the live edge, as a lagging outline must to be drawn back."""
    x, y = grid()
    points, normals = flat(x, y)
    live = x < 0.09
    view = DepthView.of(points[live], np.array([0.0, 0.0, 0.5]), 0.004)
    outer = np.isclose(x, x.max())
    for reach, seen in ((0, False), (4, True)):
        tracker = GraphTracker(GraphConfig(max_distance=0.02, outline_reach_px=reach))
        tracker.reset(points)
        fit = tracker.fit(points[live], normals[live], view=view)
        assert fit.visible[live].all() and np.all(fit.visible[outer] == seen), (reach, fit.visible[outer].mean())


def test_a_view_must_be_a_depth_view_and_one_that_shows_nothing_loses_track():
    x, y = grid(10)
    points, normals = flat(x, y)
    tracker = GraphTracker()
    tracker.reset(points)
    with pytest.raises(BadInput, match="DepthView"):
        tracker.fit(points, normals, view=np.zeros((4, 4)))
    # the camera sees a surface 20 cm in front of the sheet: every reference point is hidden behind it
    front = DepthView.of(points + [0.0, 0.0, 0.2], np.array([0.0, 0.0, 0.5]), 0.004)
    before = tracker.state
    with pytest.raises(TrackLost, match="the view shows none"):
        tracker.fit(points, normals, view=front)
    np.testing.assert_array_equal(tracker.state[1], before[1])


# ---------------------------------------------------------------------------------------------------------------------
# eq. (6) and eq. (7)


def test_skinning_uses_the_k_nearest_nodes_with_weights_summing_to_one(rng):
    points, _ = dome(*grid(30))
    graph = DeformationGraph.from_points(points, GraphConfig(nodes=32, k=4))
    assert graph.nodes.shape == (32, 3) and graph.neighbours.shape == (32, 6)
    assert graph.sigma > 0
    query = rng.uniform(-0.12, 0.12, (500, 3))
    idx, w = graph.skinning(query)
    assert idx.shape == w.shape == (500, 4)
    assert np.allclose(w.sum(axis=1), 1.0) and np.all(w > 0)
    d = np.linalg.norm(query[:, None] - graph.nodes[None], axis=2)
    assert np.array_equal(np.sort(idx, axis=1), np.sort(np.argsort(d, axis=1)[:, :4], axis=1))
    expected = np.exp(-np.take_along_axis(d, idx, axis=1) ** 2 / (2 * graph.sigma**2))
    assert np.allclose(w, expected / expected.sum(axis=1, keepdims=True))
    # far from every node the weights stay finite (they are normalised before they underflow)
    assert np.all(np.isfinite(graph.skinning(np.array([[100.0, 0.0, 0.0]]))[1]))
    # the graph's neighbours are each node's nearest other nodes
    dn = np.linalg.norm(graph.nodes[:, None] - graph.nodes[None], axis=2)
    np.fill_diagonal(dn, np.inf)
    assert np.array_equal(np.sort(graph.neighbours, axis=1), np.sort(np.argsort(dn, axis=1)[:, :6], axis=1))
    assert np.isclose(graph.sigma, dn.min(axis=1).mean())  # sigma=None: mean distance to the nearest node


def test_warp_of_the_identity_and_of_one_rigid_motion(rng):
    points, _ = dome(*grid(30))
    graph = DeformationGraph.from_points(points, GraphConfig())
    K = len(graph)
    query = rng.uniform(-0.1, 0.1, (300, 3))
    assert np.abs(graph.warp(query, np.tile(np.eye(3), (K, 1, 1)), np.zeros((K, 3))) - query).max() < 1e-15
    R, t = rigid(30.0, [0.1, -0.2, 0.05])
    rotations, translations = node_motion(graph.nodes, R, t)
    assert np.abs(graph.warp(query, rotations, translations) - (query @ R.T + t)).max() < 1e-12
    skin = graph.skinning(query)
    assert np.array_equal(graph.warp(query, rotations, translations, skin=skin),
                          graph.warp(query, rotations, translations))
    assert graph.warp(np.zeros((0, 3)), rotations, translations).shape == (0, 3)
    with pytest.raises(BadInput, match="rotations"):
        graph.warp(query, rotations[:-1], translations)
    with pytest.raises(BadInput, match="skin"):
        graph.warp(query, rotations, translations, skin=(skin[0][:-1], skin[1][:-1]))
    for bad in (skin[0] + K, skin[0] - K, skin[0].astype(float)):  # past the last node, negative, not integers
        with pytest.raises(BadInput, match="node indices"):
            graph.warp(query, rotations, translations, skin=(bad, skin[1]))


def test_the_regulariser_vanishes_for_a_rigid_state_only(rng):
    points, _ = dome(*grid(30))
    graph = DeformationGraph.from_points(points, GraphConfig())
    R, t = rigid(20.0, [0.03, 0.01, -0.02])
    rotations, translations = node_motion(graph.nodes, R, t)
    assert graph.edge_residuals(rotations, translations).shape == (len(graph), 6, 3)
    assert np.abs(graph.edge_residuals(rotations, translations)).max() < 1e-15
    bent = translations + rng.normal(0, 1e-3, translations.shape)
    assert np.sum(graph.edge_residuals(rotations, bent) ** 2) > 1e-6


@pytest.mark.parametrize("lambda_point", [0.1, 0.0])
def test_the_fit_reports_the_energy_of_eq_7(lambda_point, rng):
    points, normals = dome(*grid(30))
    R, t = rigid(1.0, [0.001, 0.0, 0.001])
    tracker = GraphTracker(GraphConfig(lambda_point=lambda_point, iterations=2))
    tracker.reset(points)
    live, live_normals = points @ R.T + t + rng.normal(0, 3e-4, points.shape), normals @ R.T
    fit = tracker.fit(live, live_normals)
    distance, nearest = cKDTree(live).query(fit.warped)
    seen = distance < tracker.cfg.max_distance
    assert np.array_equal(seen, fit.visible)
    d = fit.warped[seen] - live[nearest[seen]]
    plane = np.einsum("mi,mi->m", live_normals[nearest[seen]], d)
    reg = np.sum(tracker.graph.edge_residuals(fit.rotations, fit.translations) ** 2)
    assert np.isclose(fit.energy, np.sum(plane**2) + lambda_point * np.sum(d**2) + 30.0 * reg, rtol=1e-9)
    assert np.isclose(fit.rms, np.sqrt(np.mean(np.sum(d**2, axis=1))))


@pytest.mark.parametrize("lambda_point", [0.1, 0.0])
def test_the_normal_equations_are_those_of_the_sparse_jacobian(lambda_point, rng):
    # _solve assembles J^T J and J^T r block by block; here J is written out as a scipy.sparse matrix,
    # and J^T r checked against finite differences of the energy
    points = rng.uniform(-0.1, 0.1, (300, 3)) * [1.0, 1.0, 0.2]
    tracker = GraphTracker(GraphConfig(nodes=16, lambda_point=lambda_point))
    tracker.reset(points)
    K = len(tracker.graph)
    R = Rotation.from_rotvec(rng.normal(0, 0.1, (K, 3))).as_matrix()
    t = rng.normal(0, 0.01, (K, 3))
    live = points + 0.003
    normals = rng.normal(size=points.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    visible = rng.random(len(points)) < 0.7

    def terms(R, t):
        warped, a = _moved(tracker._local, tracker._anchor, tracker._weights, tracker._idx, R, t)
        # the tracker's internal arrays keep the reference's order
        return tracker._terms(visible, (warped - live) * visible[:, None], normals, a, R, t)

    linear = terms(R, t)
    J, r = tracker._sparse_system(linear)
    A = (J.T @ J).toarray() + tracker.cfg.damping * np.eye(6 * K)
    assert np.allclose(tracker._solve(linear).reshape(-1), np.linalg.solve(A, -(J.T @ r)), rtol=1e-9, atol=1e-12)
    gradient, h = np.zeros(6 * K), 1e-7
    for i in range(6 * K):
        step = np.zeros((K, 6))
        step.flat[i] = h
        up = terms(Rotation.from_rotvec(step[:, :3]).as_matrix() @ R, t + step[:, 3:]).energy
        down = terms(Rotation.from_rotvec(-step[:, :3]).as_matrix() @ R, t - step[:, 3:]).energy
        gradient[i] = (up - down) / (2 * h)
    assert np.allclose(gradient / 2, J.T @ r, rtol=1e-6, atol=1e-7 * np.abs(J.T @ r).max())


# ---------------------------------------------------------------------------------------------------------------------
# state, errors, determinism


def test_a_small_reference_gets_one_node_per_point():
    points, normals = dome(*grid(3))  # 9 points, fewer than 64 nodes
    tracker = GraphTracker()
    tracker.reset(points)
    assert len(tracker.graph) == 9 and tracker.graph.neighbours.shape == (9, 6)
    fit = tracker.fit(points + [0.001, 0.0, 0.0], normals)
    assert np.abs(fit.warped - points - [0.001, 0.0, 0.0]).max() < 1e-9
    larger, _ = dome(*grid(20))
    tracker.reset(larger)  # a new reference: a new graph, and the state back at the identity
    assert len(tracker.graph) == 64 and np.array_equal(tracker.reference, larger)
    assert np.array_equal(tracker.state[0], np.tile(np.eye(3), (64, 1, 1))) and not tracker.state[1].any()


def test_bad_references_live_clouds_and_calls_before_reset_are_typed_errors(rng):
    points, normals = dome(*grid(20))
    tracker = GraphTracker()
    for call in (lambda: tracker.fit(points, normals), lambda: tracker.warp(points), lambda: tracker.state,
                 lambda: tracker.graph, lambda: tracker.reference):
        with pytest.raises(BadInput, match="no reference"):
            call()
    bad_references = [np.zeros((0, 3)), points[:3], np.full((50, 3), np.nan), points[:, :2], points[0],
                      np.tile(points[:3], (20, 1)), "points"]
    for reference in bad_references:
        with pytest.raises(BadInput):
            tracker.reset(reference)
    with pytest.raises(BadInput, match="distinct"):
        tracker.reset(np.tile(points[:3], (20, 1)))
    tracker.reset(points)
    bad_live = [(np.zeros((0, 3)), np.zeros((0, 3))), (points[:3], normals[:3]),
                (np.where(np.arange(len(points))[:, None] == 5, np.nan, points), normals),
                (points[:, :2], normals[:, :2]), (points, normals[:-1]), (points, normals[:, :2]),
                (points, np.where(np.arange(len(points))[:, None] == 5, np.inf, normals)),
                (points, np.zeros_like(normals))]
    for live, live_normals in bad_live:
        with pytest.raises(BadInput):
            tracker.fit(live, live_normals)
    with pytest.raises(BadInput, match="shape"):
        tracker.fit(points, normals[:-1])
    with pytest.raises(BadInput, match="tree holds"):  # a caller's tree of another cloud
        tracker.fit(points, normals, cKDTree(points[:-1]))
    assert np.abs(tracker.state[1]).max() == 0  # nothing above moved the state


def test_a_lost_object_raises_and_keeps_the_state():
    points, normals = dome(*grid())
    R, t = rigid(1.0, [0.001, 0.001, 0.0])
    tracker = GraphTracker()
    tracker.reset(points)
    tracker.fit(points @ R.T + t, normals @ R.T)
    before = tracker.state
    with pytest.raises(BadInput, match="lost track"):
        tracker.fit(points + [1.0, 0.0, 0.0], normals)  # the object a metre away
    corner = (points[:, 0] < -0.09) & (points[:, 1] < -0.09)  # 4 live points in a corner: under 10% of the
    with pytest.raises(BadInput, match="lost track"):       # reference lies within 2 cm of them
        tracker.fit((points @ R.T + t)[corner], (normals @ R.T)[corner])
    after = tracker.state
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])


@pytest.mark.parametrize("field, value", [
    ("nodes", 3), ("nodes", 4.5), ("k", 0), ("sigma", 0.0), ("sigma", float("nan")), ("neighbours", 0),
    ("lambda_data", -1.0), ("lambda_reg", -0.1), ("lambda_point", float("inf")), ("max_distance", 0.0),
    ("iterations", 0), ("iterations", True), ("damping", 0.0), ("tolerance", -1e-9), ("robust", 0.0),
    ("predict", -0.1), ("predict", 1.5), ("outline", 0.0), ("outline", float("nan")), ("outline", 1.0),
    ("outline_reach_px", -1), ("outline_reach_px", 1.5),
])
def test_bad_configs_are_refused(field, value):
    with pytest.raises(BadInput, match=field):
        GraphConfig(**{field: value})


def test_a_config_with_no_data_term_is_refused():
    with pytest.raises(BadInput, match="lambda_data"):
        GraphConfig(lambda_data=0.0, lambda_point=0.0)


def test_the_same_inputs_give_the_same_fits(rng):
    points, normals = dome(*grid())
    samples, sample_normals = dome(*rng.uniform(-0.1, 0.1, (2, 2048)))
    R, t = rigid(2.0, [0.002, -0.001, 0.001])
    fits = []
    for _ in range(2):
        tracker = GraphTracker()
        tracker.reset(points)
        fits.append([tracker.fit(samples @ R.T + t * i, sample_normals @ R.T) for i in (1, 2)])
    for a, b in zip(*fits):
        assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.translations, b.translations)
        assert np.array_equal(a.warped, b.warped) and np.array_equal(a.visible, b.visible)
        assert a.rms == b.rms and a.energy == b.energy and a.iterations == b.iterations
    with pytest.raises(ValueError):
        fits[0][0].warped[0, 0] = 1.0  # a fit cannot be changed behind the tracker's back
