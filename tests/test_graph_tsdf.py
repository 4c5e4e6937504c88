"""The graph-tsdf tracker (000 VI) on clouds of a known surface: a still scene stays put, a rigid
motion is followed, a hidden band is completed from what was seen before, bad clouds and a lost
track are typed errors that keep the state."""

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from shapeservo.errors import BadInput
from shapeservo.registry import TRACKERS
from shapeservo.tracking.fusion import DepthView
from shapeservo.tracking.graph import DeformationGraph, GraphConfig, GraphTracker
from shapeservo.tracking.graph_tsdf import Fusion, GraphTSDFConfig, GraphTSDFTracker, completed_on_grid
from shapeservo.tracking.remote import RemoteDied
from shapeservo.types import PointCloud

VIEWPOINT = np.array([0.0, -0.6, 0.8])
HALF = (0.1, 0.075)  # the sheet's half-width (x) and half-height (z), m


def bend(u, v, amount):
    """y of a hanging sheet bowed by ``amount`` m at its middle column (0 at the side edges)."""
    return amount * np.cos(np.pi * u / (2 * HALF[0])) + 0.005 * (v / HALF[1]) ** 2


def sheet(amount=0.0, n=2048, seed=0, offset=(0.0, 0.0, 0.0)):
    """(n, 3) random points on the sheet, centred at (0, 0, 0.75) plus ``offset``."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-HALF[0], HALF[0], n), rng.uniform(-HALF[1], HALF[1], n)
    return np.c_[u, bend(u, v, amount), v + 0.75] + offset


def truth(amount=0.0, offset=(0.0, 0.0, 0.0), m=150):
    u, v = (g.ravel() for g in np.meshgrid(np.linspace(-HALF[0], HALF[0], m), np.linspace(-HALF[1], HALF[1], m)))
    return np.c_[u, bend(u, v, amount), v + 0.75] + offset


def cloud(points, stamp, viewpoint=VIEWPOINT):
    return PointCloud(points, stamp=stamp, viewpoint=viewpoint)


def distance_to(surface, points):
    return cKDTree(surface).query(points)[0]


def test_it_is_registered_and_its_config_checks_its_fields():
    assert isinstance(TRACKERS.factory("graph-tsdf")(), GraphTSDFTracker)
    for bad in ({"pixel_m": 0.0}, {"splat_px": -1}, {"rebase_every": 0}, {"band": -0.01}, {"normal_neighbours": 2},
                {"answer_voxel": 0.0}, {"forget_after": -1}, {"forget_after": True}, {"forget_after": 1.5}):
        with pytest.raises(BadInput):
            GraphTSDFConfig(**bad)


def test_projective_hands_the_fit_the_clouds_depth_image(monkeypatch):
    views = []
    real = GraphTracker.fit

    def spy(self, live, normals, tree=None, view=None):
        views.append(view)
        return real(self, live, normals, tree, view)

    monkeypatch.setattr(GraphTracker, "fit", spy)
    points = sheet(0.02)
    for projective in (False, True):
        tracker = GraphTSDFTracker(GraphTSDFConfig(projective=projective))
        tracker.reset(cloud(points, 0.0))
        tracker(cloud(points, 0.1))
        tracker.flush()
    assert views[0] is None and isinstance(views[1], DepthView)
    # the image is the cloud's, seen from its viewpoint: its points are shown (within 3 mm of the
    # averaged depth of their pixels)
    assert views[1].shows(points, 0.003).mean() > 0.99


def test_a_still_scene_stays_put_on_the_surface():
    tracker = GraphTSDFTracker()
    tracker.reset(cloud(sheet(0.02, seed=0), 0.0))
    for k in range(1, 7):
        out = tracker(cloud(sheet(0.02, seed=k), 0.1 * k))
    # the canonical surface barely moves off the sheet (y, its normal, about): along the sheet it
    # may slide by millimetres, which no depth measurement can tell from standing still
    reference = tracker._graph.reference
    assert np.abs(tracker._graph.warp(reference) - reference)[:, 1].max() < 0.0025  # half a voxel
    d = distance_to(truth(0.02), out.points)
    assert d.mean() < 0.001 and np.percentile(d, 95) < 0.003 and d.max() < 0.01  # the worst: splats past the edges
    assert out.viewpoint is not None and out.stamp == pytest.approx(0.6)
    # the answer covers the sheet: every point of the truth has an answer within 9 mm (one point per
    # 6 mm cell, each its live points' centroid: a corner of the sheet lies 8.5 mm from its cell's)
    assert distance_to(out.points, truth(0.02)).max() < 0.009


def test_a_rigid_motion_is_followed():
    tracker = GraphTSDFTracker()
    tracker.reset(cloud(sheet(0.02), 0.0))
    step = np.array([0.003, 0.001, -0.002])
    for k in range(1, 8):
        out = tracker(cloud(sheet(0.02, seed=k, offset=k * step), 0.1 * k))
    d = distance_to(truth(0.02, offset=7 * step), out.points)
    assert d.mean() < 0.002
    # and covers it: the sheet's edges came along (in-plane motion is what point-to-plane alone misses)
    # (the rim lags: at the default weights its last points trail the sheet's edge by up to 1 cm)
    assert distance_to(out.points, truth(0.02, offset=7 * step)).max() < 0.01


def test_a_band_hidden_after_it_was_seen_is_completed_while_the_sheet_bends():
    tracker = GraphTSDFTracker()
    tracker.reset(cloud(sheet(0.0), 0.0))

    def band(p):  # 30 % of the width, hidden from the third cloud on
        return np.abs(p[:, 0] - 0.03) < 0.03

    for k in range(1, 13):
        amount = 0.002 * k  # bows by 2.4 cm in all
        points = sheet(amount, seed=k)
        if k >= 3:
            points = points[~band(points)]
        out = tracker(cloud(points, 0.1 * k))
    surface = truth(0.024)
    inside = band(out.points)
    assert inside.sum() > 100  # the hidden band is in the answer
    hidden_error = distance_to(surface, out.points[inside])
    assert hidden_error.mean() < 0.004, hidden_error.mean()
    assert distance_to(surface, out.points[~inside]).mean() < 0.0015
    assert distance_to(out.points, surface[band(surface)]).max() < 0.008  # the band is covered


def test_the_thinned_answer_keeps_live_points_first_one_per_world_cell():
    """On a 1 cm grid fixed in the world: a cell with live and reference points answers its live
    points' centroid, a cell with reference points alone theirs, and a point added far away leaves
    every other cell's answer as it was (the grid does not start at the cloud)."""
    live = np.array([[0.012, 0.013, 0.011], [0.018, 0.017, 0.019], [0.031, 0.001, 0.001]])
    unseen = np.array([[0.011, 0.019, 0.012],  # in the first live cell: dropped
                       [0.051, 0.052, 0.053], [0.059, 0.058, 0.057]])  # a cell of its own
    out = completed_on_grid(live, unseen, 0.01)
    expected = np.array([[0.015, 0.015, 0.015], [0.031, 0.001, 0.001], [0.055, 0.055, 0.055]])
    np.testing.assert_allclose(out[np.lexsort(out.T[::-1])], expected, atol=1e-12)
    far = completed_on_grid(np.vstack([live, [[-0.996, 0.004, 0.004]]]), unseen, 0.01)
    assert len(far) == 4
    np.testing.assert_allclose(far[np.lexsort(far.T[::-1])][1:], expected, atol=1e-12)
    assert len(completed_on_grid(live, np.zeros((0, 3)), 0.01)) == 2


def test_the_answer_weighs_seen_and_filled_in_parts_alike():
    """A still sheet, 30 % of it hidden (x in [0, 6] cm) from the second cloud on, every cloud 2048
    points as the perception resamples, so the seen part's points lie 1.4 times denser than when
    whole and 3.5 times denser than the filled-in reference (6 mm apart). Thinned to one point per
    6 mm cell, the answer's centroid stays within 3 mm of the whole sheet's answer in x (measured
    2.2 mm: the strips within ``gap`` of the band's edges have neither live nor filled-in points);
    as the points come, the hidden part holds 9 % of them instead of 30 % and the centroid moves
    6.3 mm toward the seen side."""
    def hidden(p):
        return np.abs(p[:, 0] - 0.03) < 0.03

    shifts = {}
    for voxel in (0.006, None):
        tracker = GraphTSDFTracker(GraphTSDFConfig(answer_voxel=voxel))
        whole = cloud(sheet(0.02, seed=0), 0.0)
        tracker.reset(whole)
        start = tracker(whole).points[:, 0].mean()
        for k in range(1, 5):
            points = sheet(0.02, n=4000, seed=k)
            out = tracker(cloud(points[~hidden(points)][:2048], 0.1 * k))
        shifts[voxel] = out.points[:, 0].mean() - start
    assert abs(shifts[0.006]) < 0.003, shifts
    assert shifts[None] < -0.005, shifts


def test_bad_clouds_are_typed_errors_and_a_lost_track_keeps_the_state():
    tracker = GraphTSDFTracker()
    with pytest.raises(BadInput, match="no reference"):
        tracker(cloud(sheet(), 0.0))
    with pytest.raises(BadInput, match="viewpoint"):
        tracker.reset(PointCloud(sheet(), stamp=0.0))
    with pytest.raises(BadInput, match="points"):
        tracker.reset(cloud(sheet()[:5], 0.0))
    with pytest.raises(BadInput):
        tracker.reset(cloud(np.zeros((0, 3)), 0.0))
    tracker.reset(cloud(sheet(), 0.0))
    before = tracker(cloud(sheet(seed=1), 0.1))
    with pytest.raises(BadInput, match="lost track"):
        tracker(cloud(sheet(seed=2, offset=(0.3, 0.0, 0.0)), 0.2))
    after = tracker(cloud(sheet(seed=3), 0.3))
    assert distance_to(truth(), after.points).mean() < 0.001
    assert len(after) >= 0.9 * len(before)


def test_the_same_clouds_give_the_same_answers():
    answers = []
    for _ in range(2):
        tracker = GraphTSDFTracker()
        tracker.reset(cloud(sheet(0.01), 0.0))
        answers.append([tracker(cloud(sheet(0.01 + 0.002 * k, seed=k), 0.1 * k)).points for k in range(1, 4)])
    for a, b in zip(*answers):
        np.testing.assert_array_equal(a, b)


def test_a_part_hidden_from_the_start_joins_the_model_once_seen_and_stays_when_hidden_again():
    def band(p):
        return np.abs(p[:, 0] + 0.04) < 0.03

    tracker = GraphTSDFTracker()
    start = sheet(0.01, seed=0)
    tracker.reset(cloud(start[~band(start)], 0.0))
    reference = len(tracker._graph.reference)
    for k in range(1, 11):  # the band in view from the first cloud after the reset on
        tracker(cloud(sheet(0.01, seed=k), 0.1 * k))
    assert len(tracker._graph.reference) > reference  # the band grew into the reference
    for k in range(11, 14):  # hidden again: completed from the model
        points = sheet(0.01, seed=k)
        out = tracker(cloud(points[~band(points)], 0.1 * k))
    surface = truth(0.01)
    assert band(out.points).sum() > 50
    assert distance_to(surface, out.points[band(out.points)]).mean() < 0.002
    assert distance_to(out.points, surface[band(surface)]).max() < 0.01


def test_a_second_layer_beside_the_surface_does_not_join_the_reference():
    fusion = Fusion(GraphTSDFConfig())
    reference, _ = fusion.start(sheet(), VIEWPOINT)
    graph = DeformationGraph.from_points(reference, GraphConfig())
    fusion.follow(graph)
    still = np.tile(np.eye(3), (len(graph.nodes), 1, 1)), np.zeros((len(graph.nodes), 3))
    layer = reference + [0.0, 0.012, 0.0]  # 12 mm off the sheet along its normal (y)
    normals = np.tile([0.0, -1.0, 0.0], (len(layer), 1))
    both = np.concatenate([reference, layer])
    assert fusion._grown(both, np.concatenate([normals, normals]), both, *still) is None  # shown, but off the plane
    beside = reference[:50] + [0.25, 0.0, 0.0]  # the same plane, past the sheet's side edge
    surface, normals = np.concatenate([reference, beside]), np.tile([0.0, -1.0, 0.0], (len(reference) + 50, 1))
    grown, _ = fusion._grown(surface, normals, surface, *still)
    assert len(grown) > len(reference)


def test_only_surface_the_cloud_shows_joins_the_reference():
    """New surface joins where the fused cloud has points at its place warped by the cloud's
    transforms: surface that only misplaced warps of earlier clouds smeared into the volume does not."""
    fusion = Fusion(GraphTSDFConfig())
    reference, _ = fusion.start(sheet(), VIEWPOINT)
    graph = DeformationGraph.from_points(reference, GraphConfig())
    fusion.follow(graph)
    K = len(graph.nodes)
    rotations, out = np.tile(np.eye(3), (K, 1, 1)), np.tile([0.0, 0.05, 0.0], (K, 1))  # 5 cm along its normal
    beside = reference[:50] + [0.25, 0.0, 0.0]
    surface, normals = np.concatenate([reference, beside]), np.tile([0.0, -1.0, 0.0], (len(reference) + 50, 1))
    grown, _ = fusion._grown(surface, normals, surface + [0.0, 0.05, 0.0], rotations, out)
    assert len(grown) > len(reference)  # seen where the warp puts it
    assert fusion._grown(surface, normals, reference + [0.0, 0.05, 0.0], rotations, out) is None  # not in this cloud
    assert fusion._grown(surface, normals, surface, rotations, out) is None  # seen, but 5 cm from its warped place


def test_a_part_unseen_for_longer_than_forget_after_leaves_the_answer_until_seen_again():
    def band(p):
        return np.abs(p[:, 0] - 0.03) < 0.03

    def answer(k, hidden):
        points = sheet(seed=k)
        return tracker(cloud(points[~band(points)] if hidden else points, 0.1 * k)).points

    def inside(p):  # 1 cm in from the band's edges: no live point within the answer's gap
        return np.abs(p[:, 0] - 0.03) < 0.02

    tracker = GraphTSDFTracker(GraphTSDFConfig(forget_after=3))
    tracker.reset(cloud(sheet(), 0.0))  # the band seen on the reset's cloud, counted 0
    filled = [inside(answer(k, hidden=True)).sum() for k in range(1, 7)]
    assert min(filled[:3]) > 30 and max(filled[3:]) == 0, filled  # clouds 1-3 fill it in, 4-6 do not
    answer(7, hidden=False)
    assert inside(answer(8, hidden=True)).sum() > 30  # seen again: remembered again
    unlimited = GraphTSDFTracker(GraphTSDFConfig(forget_after=None))
    unlimited.reset(cloud(sheet(), 0.0))
    for k in range(1, 7):
        points = sheet(seed=k)
        out = unlimited(cloud(points[~band(points)], 0.1 * k))
    assert inside(out.points).sum() > 30
    for t in (tracker, unlimited):
        t.close()


def test_a_part_that_joins_the_reference_is_remembered_from_the_cloud_that_grew_it():
    def band(p):
        return np.abs(p[:, 0] + 0.04) < 0.03

    def inside(p):
        return np.abs(p[:, 0] + 0.04) < 0.02

    tracker = GraphTSDFTracker(GraphTSDFConfig(forget_after=3))  # a rebase every 5 clouds
    start = sheet(0.01, seed=0)
    tracker.reset(cloud(start[~band(start)], 0.0))
    reference, filled = len(tracker._graph.reference), []
    for k in range(1, 11):  # the band in view on clouds 1-5 (5: the first rebase), hidden from 6 on
        points = sheet(0.01, seed=k)
        filled.append(inside(tracker(cloud(points if k <= 5 else points[~band(points)], 0.1 * k)).points).sum())
    tracker.close()
    assert len(tracker._graph.reference) > reference  # grown at cloud 5
    # seen live on clouds 1-5, then filled in by the grown reference, last seen (counted) on 5, to cloud 8
    assert min(filled[:8]) > 30 and max(filled[8:]) == 0, filled


def test_the_answers_do_not_depend_on_where_fusion_runs_or_how_long_it_takes(monkeypatch):
    """Fusion runs in a worker process (or on a thread) while the next cloud is tracked: a slow
    fusion on a thread answers what the worker process answers."""
    # 11 clouds: two rebases (every 5th), whose grown reference takes effect a call later; a band
    # hidden from the sixth on, which the answers fill in for two clouds and then forget
    sheets = [sheet(0.01 + 0.002 * k, seed=k) for k in range(11)]
    clouds = [cloud(p if k < 6 else p[np.abs(p[:, 0] - 0.03) >= 0.03], 0.1 * k) for k, p in enumerate(sheets)]

    def answers(process: bool) -> tuple[list[np.ndarray], np.ndarray]:
        tracker = GraphTSDFTracker(GraphTSDFConfig(fusion_process=process, forget_after=2))
        assert tracker.surface.shape == (0, 3)  # before a reset
        tracker.reset(clouds[0])
        out = [tracker(c).points for c in clouds]
        surface = tracker.surface
        tracker.close()
        return out, surface

    in_process, surface = answers(process=True)
    fuse = Fusion.fuse

    def slow(self, *args):
        time.sleep(0.05)  # longer than a fit of these clouds
        return fuse(self, *args)

    monkeypatch.setattr(Fusion, "fuse", slow)
    on_thread, thread_surface = answers(process=False)
    assert all(np.array_equal(a, b) for a, b in zip(in_process, on_thread, strict=True))
    assert np.array_equal(surface, thread_surface) and len(surface) > 100
    filled = [np.sum(np.abs(a[:, 0] - 0.03) < 0.02) for a in in_process[6:]]
    assert min(filled[:2]) > 30 and max(filled[2:]) <= 2, filled  # (a point the bending brings near a live one is seen)


def test_a_closed_or_dead_worker_is_replaced_by_the_next_reset():
    tracker = GraphTSDFTracker()
    tracker.reset(cloud(sheet(), 0.0))
    first = tracker(cloud(sheet(seed=1), 0.1)).points
    tracker.close()
    with pytest.raises(BadInput, match="no reference yet"):
        tracker(cloud(sheet(seed=1), 0.1))
    tracker.reset(cloud(sheet(), 0.0))
    tracker._fusion._process.kill()  # the worker dies (killed, out of memory)
    tracker._fusion._process.wait()
    with pytest.raises(RemoteDied):
        tracker(cloud(sheet(seed=1), 0.1))
    tracker.reset(cloud(sheet(), 0.0))  # a new worker, the same answers
    assert np.array_equal(tracker(cloud(sheet(seed=1), 0.1)).points, first)
    tracker.close()
