"""The definitions behind benchmarks/occlusion_tracking.py's table, on constructed cases: the ground-
truth surface samples, which points the occluder hides, and the summary over occluded frames."""

from types import SimpleNamespace

import numpy as np
import pytest

from shapeservo.errors import TrackLost
from shapeservo.sim.occluder import Band
from shapeservo.types import CameraIntrinsics
from tests.conftest import benchmark_module

occlusion_tracking = benchmark_module("occlusion_tracking")
hidden, summary, answered = occlusion_tracking.hidden, occlusion_tracking.summary, occlusion_tracking.answered
surface_samples = occlusion_tracking.surface_samples
by_time_hidden = occlusion_tracking.by_time_hidden
count_hidden = occlusion_tracking.count_hidden


def test_surface_samples_cover_each_triangle_moved_by_the_radius_toward_the_viewpoint():
    vertices = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    samples = surface_samples(vertices, np.array([[0, 1, 2]]), radius=0.003, viewpoint=np.array([0.2, 0.2, 5.0]),
                              per_edge=4)
    assert len(samples) == 15  # (4 + 1)(4 + 2) / 2 barycentric grid points
    np.testing.assert_allclose(samples[:, 2], 0.003)
    assert np.all(samples[:, :2] >= -1e-12) and np.all(samples[:, :2].sum(axis=1) <= 1 + 1e-12)
    below = surface_samples(vertices, np.array([[0, 2, 1]]), 0.003, np.array([0.2, 0.2, -5.0]), per_edge=4)
    np.testing.assert_allclose(below[:, 2], -0.003)  # the winding does not matter, the viewpoint does


def test_a_point_is_hidden_where_it_projects_into_the_band():
    intrinsics = CameraIntrinsics(100, 80, 100.0, 100.0, 49.5, 39.5)
    camera = SimpleNamespace(intrinsics=intrinsics, pose=lambda: np.eye(4))  # looking along +z from the origin
    occluder = SimpleNamespace(band=Band(u_mid=50.0, u_amplitude=20.0, width=10.0, v_low=20.0, v_high=60.0),
                               centre=lambda t: 50.0 + 20.0 * t)
    # columns u = 100 x / z + 49.5: x = 0 -> 49.5, x = 0.1 -> 59.5 (at z = 1)
    points = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.3, 1.0], [0.1, 0.0, 2.0]])
    np.testing.assert_array_equal(hidden(points, occluder, camera, 0.0), [True, False, False, True])
    np.testing.assert_array_equal(hidden(points, occluder, camera, 0.5), [False, True, False, False])


def test_the_band_is_placed_by_the_cloth_seen_beyond_it():
    """Columns u = 100 x + 49.5 at z = 1: a cloth from x = -0.2 to 0.2 spans u 29.5-69.5 (40 px); a
    band 12 px wide centred at u 49.5 leaves 14 px (0.35) each side (inside); at 39.5, 4 px (0.1,
    inside: the margin is strict); at 37.5, 2 px (0.05, a side edge); at 75.5 it is past the right
    edge by 12 px (-0.3)."""
    intrinsics = CameraIntrinsics(100, 80, 100.0, 100.0, 49.5, 39.5)
    camera = SimpleNamespace(intrinsics=intrinsics, pose=lambda: np.eye(4))
    truth = np.array([[-0.2, 0.0, 1.0], [0.0, 0.1, 1.0], [0.2, -0.1, 1.0]])
    band = Band(u_mid=49.5, u_amplitude=14.0, width=12.0, v_low=0.0, v_high=80.0)
    for centre, margin, place in ((49.5, 0.35, "inside"), (39.5, 0.1, "inside"), (37.5, 0.05, "side edge"),
                                  (75.5, -0.3, "side edge")):
        occluder = SimpleNamespace(band=band, centre=lambda t, c=centre: c)
        seen = occlusion_tracking.band_margin(truth, occluder, camera, 0.0)
        assert seen == pytest.approx(margin) and occlusion_tracking.band_place(seen) == place


def test_the_summary_averages_over_occluded_frames_only():
    def cloud(visible, occluded, coverage):
        return {"visible_mm": visible, "occluded_mm": occluded, "occluded_coverage": coverage}

    frames = [
        {"occluded": False, "ms": {"cpd": 10.0, "graph-tsdf": 50.0},
         "raw": cloud(9.0, None, None), "cpd": cloud(9.0, None, None), "graph-tsdf": cloud(9.0, None, None)},
        {"occluded": True, "ms": {"cpd": 20.0, "graph-tsdf": 40.0}, "band_margin": 0.02,
         "raw": cloud(1.0, None, 0.0), "cpd": cloud(2.0, 4.0, 0.5), "graph-tsdf": cloud(2.0, 6.0, 1.0)},
        {"occluded": True, "ms": {"cpd": 30.0, "graph-tsdf": 60.0}, "band_margin": 0.3,
         "raw": cloud(3.0, None, 0.0), "cpd": cloud(2.0, None, 0.0), "graph-tsdf": cloud(4.0, 2.0, 0.5)},
    ]
    s = summary({"frames": frames, "alone_ms": {"cpd": [15.0, 25.0, 35.0], "graph-tsdf": [30.0, 40.0, 90.0]}})
    assert s["occluded_frames"] == 2
    assert s["raw"]["visible_mm"] == 2.0 and s["raw"]["occluded_mm"] is None
    assert s["cpd"]["occluded_mm"] == 4.0 and s["cpd"]["occluded_coverage"] == 0.25
    assert s["graph-tsdf"]["occluded_mm"] == 4.0 and s["graph-tsdf"]["visible_mm"] == 3.0
    # by where the band lies: 2 % of the width seen beyond it hides a side edge, 30 % is inside
    assert s["graph-tsdf"]["occluded_mm_by_band_place"] == {"inside": 2.0, "side edge": 6.0}
    assert s["graph-tsdf"]["occluded_frames_by_band_place"] == {"inside": 1, "side edge": 1}
    assert s["cpd"]["occluded_mm_by_band_place"] == {"inside": None, "side edge": 4.0}
    # times over every frame after the first (the first includes the reset)
    assert s["graph-tsdf"]["ms_p50"] == 50.0
    # frames per second from the tracker's time alone (back to back), its median
    assert s["graph-tsdf"]["alone_ms_p50"] == 40.0 and s["graph-tsdf"]["fps_p50"] == pytest.approx(25.0)
    assert s["cpd"]["alone_ms_p50"] == 25.0


def test_frames_hidden_count_up_while_hidden_and_restart_when_seen():
    first = count_hidden(None, np.array([True, False, True]))
    np.testing.assert_array_equal(first, [1, 0, 1])
    second = count_hidden(first, np.array([True, True, False]))
    np.testing.assert_array_equal(second, [2, 1, 0])
    third = count_hidden(second, np.array([True, True, True]))
    np.testing.assert_array_equal(third, [3, 2, 1])
    np.testing.assert_array_equal(count_hidden(third, np.zeros(3, bool)), [0, 0, 0])  # the occluder gone


def test_the_occluded_error_by_frames_hidden_sums_each_bin_in_mm():
    frames_hidden = np.array([0, 1, 2, 3, 5, 6, 10, 11, 20, 21, 40])
    distance = np.arange(1, 12) * 1e-3  # 1 ... 11 mm
    bins = by_time_hidden(distance, frames_hidden)
    assert list(bins) == ["0", "1-2", "3-5", "6-10", "11-20", "21+"]
    assert bins["0"] == pytest.approx([1.0, 1]) and bins["1-2"] == pytest.approx([5.0, 2])
    assert bins["3-5"] == pytest.approx([9.0, 2]) and bins["6-10"] == pytest.approx([13.0, 2])
    assert bins["11-20"] == pytest.approx([17.0, 2]) and bins["21+"] == pytest.approx([21.0, 2])
    assert by_time_hidden(np.zeros(0), np.zeros(0, int))["3-5"] == [0.0, 0]


def test_the_summary_weighs_every_occluded_point_alike_by_frames_hidden():
    labels = ("0", "1-2", "3-5", "6-10", "11-20", "21+")

    def cloud(one_two, twenty_one):
        return {"visible_mm": 1.0, "occluded_mm": 1.0, "occluded_coverage": 1.0,
                "occluded_by_frames_hidden": {**{b: [0.0, 0] for b in labels}, "1-2": one_two, "21+": twenty_one}}

    def frame(occluded, pair, graph=None):
        return {"occluded": occluded, "ms": {"cpd": 1.0, "graph-tsdf": 1.0}, "raw": cloud([0.0, 0], [0.0, 0]),
                "cpd": cloud(*pair), "graph-tsdf": graph or cloud(*pair)}

    lost = {"visible_mm": None, "occluded_mm": None, "all_mm": None, "occluded_coverage": None, "lost": True}
    older = {"visible_mm": 1.0, "occluded_mm": 1.0, "occluded_coverage": 1.0}  # a JSON from before the breakdown
    frames = [frame(False, ([100.0, 1], [100.0, 1])),  # not occluded: left out
              frame(True, ([2.0, 1], [0.0, 0]), graph=lost),
              frame(True, ([12.0, 2], [30.0, 1]), graph=older),
              frame(True, ([0.0, 0], [0.0, 0]))]
    s = summary({"frames": frames, "alone_ms": {"cpd": [1.0], "graph-tsdf": [1.0]}})
    # (2 + 12) mm over 1 + 2 points, not the mean of the frames' means (2 and 6)
    assert s["cpd"]["occluded_mm_by_frames_hidden"]["1-2"] == pytest.approx(14.0 / 3)
    assert s["cpd"]["occluded_mm_by_frames_hidden"]["21+"] == pytest.approx(30.0)
    assert s["cpd"]["occluded_mm_by_frames_hidden"]["3-5"] is None
    assert s["cpd"]["occluded_share_by_frames_hidden"]["1-2"] == pytest.approx(0.75)
    assert s["raw"]["occluded_mm_by_frames_hidden"]["1-2"] is None
    assert s["raw"]["occluded_share_by_frames_hidden"]["1-2"] is None
    # the lost frame and the older row add nothing; the last frame's empty bins neither
    assert s["graph-tsdf"]["occluded_mm_by_frames_hidden"]["1-2"] is None
    assert s["graph-tsdf"]["lost_frames"] == 1


def test_a_lost_track_gives_no_cloud_is_counted_and_the_tracker_starts_over_on_the_next_frame():
    class Flaky:
        def __init__(self):
            self.resets, self.calls = [], 0

        def reset(self, cloud):
            self.resets.append(cloud)

        def __call__(self, cloud):
            self.calls += 1
            if self.calls == 2:
                raise TrackLost("lost")
            return cloud

    tracker = Flaky()
    assert answered(tracker, "a", restart=True) == "a"
    assert answered(tracker, "b", restart=False) is None
    assert answered(tracker, "c", restart=True) == "c" and tracker.resets == ["a", "c"]
    gone = {"visible_mm": None, "occluded_mm": None, "occluded_coverage": None, "lost": True}
    seen = {"visible_mm": 1.0, "occluded_mm": 2.0, "occluded_coverage": 0.5}
    frames = [{"occluded": True, "ms": {"cpd": 1.0, "graph-tsdf": 1.0}, "raw": seen, "cpd": c, "graph-tsdf": seen}
              for c in (seen, gone, gone, seen)]
    s = summary({"frames": frames, "alone_ms": {"cpd": [1.0], "graph-tsdf": [1.0]}})
    assert s["cpd"]["lost_frames"] == 2 and s["graph-tsdf"]["lost_frames"] == 0
    assert s["cpd"]["occluded_mm"] == 2.0  # the lost frames add no error


def test_goal_fidelity_measures_distance_phantom_share_coverage_and_centroid_on_a_plane():
    """benchmarks/goal_fidelity.py's definitions. The truth: a 1 mm grid of the plane z = 0 over
    10 x 10 cm. A cloud of the grid's 41 x 41 points of the middle 4 x 4 cm, lifted 1-3 mm row by
    row, and 10 points 8 mm and 19 points 12 mm above (30, 10) mm: distances, the phantom share
    (beyond 1 cm) and the centroid from a seen centre off the origin. Coverage and the covered
    truth's centre on the middle square's right half, lifted 2 mm."""
    goal_fidelity = benchmark_module("goal_fidelity")
    mm = np.arange(-50, 51)
    x, y = np.meshgrid(mm, mm)
    truth = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)] * 1e-3
    middle = (np.abs(x) <= 20) & (np.abs(y) <= 20)
    lift = 1.0 + (y[middle] + 20) / 20.0  # mm, 1 to 3 by row: straight above a truth sample
    phantom = np.r_[np.tile([30.0, 10.0, 8.0], (10, 1)), np.tile([30.0, 10.0, 12.0], (19, 1))]
    cloud = np.r_[np.c_[x[middle], y[middle], lift], phantom] * 1e-3
    seen = np.array([0.01, -0.005, 0.0])
    row = goal_fidelity.cloud_errors(cloud, truth, seen)
    d = np.r_[lift, np.full(10, 8.0), np.full(19, 12.0)]
    assert row["points"] == 1710
    assert row["mean_mm"] == pytest.approx(d.mean(), abs=0.005)
    assert row["p90_mm"] == pytest.approx(np.percentile(d, 90), abs=0.005)  # 2.85 mm: p50 2.0, p95 2.95
    assert row["beyond_1cm"] == pytest.approx(19 / 1710, abs=1e-4)
    assert row["centroid_mm"] == pytest.approx(np.linalg.norm(cloud.mean(axis=0) - seen) * 1e3, abs=0.005)
    # covered: a cloud point within 5 mm, so (mm, in the plane) dx^2 + dy^2 < 5^2 - 2^2 from the
    # right half (x >= 0) of the middle square
    half = middle & (x >= 0)
    flat = np.c_[x[half], y[half], np.full(half.sum(), 2.0)] * 1e-3
    dx, dy = np.maximum(np.maximum(-x, x - 20), 0), np.maximum(np.abs(y) - 20, 0)
    covered = dx ** 2 + dy ** 2 < 21
    assert goal_fidelity.cloud_errors(flat, truth, seen)["coverage"] == pytest.approx(covered.mean(), abs=5e-4)
    np.testing.assert_allclose(goal_fidelity.covered_centre(truth, flat), truth[covered.ravel()].mean(axis=0),
                               atol=1e-12)
