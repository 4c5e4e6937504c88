"""keypoints-oracle on known vertices; keypoints-tracked on a curved sheet resampled every frame
(as a camera samples a surface anew) and moved by known motions, so every material point's true
position is known."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shapeservo.cloud_ops import farthest_point_indices
from shapeservo.errors import BadInput, NotFitted
from shapeservo.features.keypoints import (
    REGISTRATIONS,
    OracleKeypointsConfig,
    OracleKeypointsFeature,
    TrackedKeypointsConfig,
    TrackedKeypointsFeature,
)
from shapeservo.types import ObjectInfo, Percept, PointCloud

FRAMES = 31  # the start and 30 steps
CENTRE = np.array([0.1, 0.05, 0.0])


def sheet(uv: np.ndarray, twist: float = 0.0) -> np.ndarray:
    """(N, 3) points of a 20 x 10 cm saddle at material coordinates uv (N, 2) in m; ``twist`` m
    lifts one long edge and lowers the other, most at mid-length, none at the corners."""
    u, v = uv.T
    z = 4 * (u - 0.1) ** 2 - 3 * (v - 0.05) ** 2 + twist * np.sin(np.pi * u / 0.2) * (v / 0.1 - 0.5)
    return np.stack([u, v, z], axis=1)


def motion(i: int) -> np.ndarray:
    """(4, 4) i steps of (2, -1, 1.5) mm and 1 degree about a tilted axis through the sheet's centre."""
    T = np.eye(4)
    axis = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(i) * axis).as_matrix()
    T[:3, 3] = CENTRE + i * np.array([0.002, -0.001, 0.0015]) - T[:3, :3] @ CENTRE
    return T


def moved(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def percept(points: np.ndarray, stamp: float) -> Percept:
    return Percept(frame=None, cloud=PointCloud(points, stamp=stamp))


def random_uv(rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    return np.stack([rng.uniform(0, 0.2, n), rng.uniform(0, 0.1, n)], axis=1)


def rigid_sequence(rng: np.random.Generator) -> list[Percept]:
    """The sheet resampled and moved by motion(i) at stamp 0.1 i s, i = 0 .. 30 (6 cm, 30 degrees in all)."""
    return [percept(moved(motion(i), sheet(random_uv(rng))), 0.1 * i) for i in range(FRAMES)]


def tracked(frames: list[Percept], **config) -> tuple[TrackedKeypointsFeature, np.ndarray]:
    """A feature fitted on frames[0], and its keypoints (FRAMES, a, 3) read frame by frame."""
    feature = TrackedKeypointsFeature(TrackedKeypointsConfig(**config))
    feature.reset(ObjectInfo())
    feature.fit(frames[:1])
    return feature, np.array([feature(p).reshape(-1, 3) for p in frames])


def material_truth(feature: TrackedKeypointsFeature, start: np.ndarray, uv: np.ndarray, twist_at) -> np.ndarray:
    """(FRAMES, a, 3) where the material under each keypoint goes: the start sample nearest to it
    (ICP's keypoints are samples; CPD's are voxel centroids a millimetre or two off the surface,
    an offset carried along) moved by motion(i) on the sheet twisted by twist_at(i)."""
    nearest = np.argmin(np.linalg.norm(start[None] - feature.keypoints[:, None], axis=2), axis=1)
    offset = feature.keypoints - start[nearest]
    return np.array([moved(motion(i), sheet(uv[nearest], twist_at(i)) + offset) for i in range(FRAMES)])


# --- keypoints-oracle ------------------------------------------------------------------------


def test_oracle_picks_the_indexed_vertices_in_order():
    vertices = np.arange(30, dtype=float).reshape(10, 3)
    feature = OracleKeypointsFeature(OracleKeypointsConfig(count=4))
    assert (feature.dim, feature.point_dim, feature.unit, feature.learned) == (12, 3, "m", False)
    feature.reset(ObjectInfo(keypoints=(7, 2, 9, 0)))
    s = feature(Percept(None, None, gt_vertices=vertices))
    np.testing.assert_array_equal(s, vertices[[7, 2, 9, 0]].ravel())


def test_oracle_refuses_missing_indices_ground_truth_and_out_of_range():
    feature = OracleKeypointsFeature()
    with pytest.raises(NotFitted):
        feature(Percept(None, None, gt_vertices=np.zeros((10, 3))))
    with pytest.raises(BadInput, match="no keypoint"):
        feature.reset(ObjectInfo())
    with pytest.raises(BadInput, match="names 3 keypoints"):
        feature.reset(ObjectInfo(keypoints=(0, 1, 2)))
    feature.reset(ObjectInfo(keypoints=(0, 1, 2, 10)))
    with pytest.raises(BadInput, match="simulation only"):
        feature(Percept(None, None))
    with pytest.raises(BadInput, match="out of range"):
        feature(Percept(None, None, gt_vertices=np.zeros((10, 3))))
    with pytest.raises(BadInput):
        OracleKeypointsConfig(count=0)


# --- keypoints-tracked: choice ---------------------------------------------------------------


def test_farthest_point_sampling_picks_the_corners_of_a_square():
    grid = np.stack(np.meshgrid(np.linspace(0, 1, 11), np.linspace(0, 1, 11), [0.0]), axis=-1).reshape(-1, 3)
    chosen = grid[farthest_point_indices(grid, 4)]
    assert {tuple(p) for p in chosen[:, :2]} == {(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)}
    np.testing.assert_array_equal(chosen[1, :2], 1.0 - chosen[0, :2])  # the second is opposite the first
    with pytest.raises(BadInput, match="distinct"):
        farthest_point_indices(np.zeros((10, 3)), 2)


@pytest.mark.parametrize("registration", REGISTRATIONS)
def test_keypoints_are_chosen_inside_the_roi_and_spread(rng, registration):
    points = sheet(random_uv(rng))
    roi = ((0.1, 0.0, -1.0), (0.2, 0.1, 1.0))  # the half sheet with x >= 0.1, a 10 x 10 cm square
    feature = TrackedKeypointsFeature(TrackedKeypointsConfig(registration=registration))
    assert (feature.dim, feature.point_dim, feature.unit, feature.learned) == (12, 3, "m", True)
    feature.reset(ObjectInfo(roi=roi))
    s = feature(percept(points, 0.0)).reshape(4, 3)
    assert np.any(points[:, 0] < 0.1) and np.all((s >= roi[0]) & (s <= roi[1]))
    distances = np.linalg.norm(s[:, None] - s[None], axis=2)[np.triu_indices(4, 1)]
    assert distances.min() > 0.07  # FPS takes the four corners of the square: 10 cm apart, less a voxel
    # ICP keeps cloud points; CPD points of its reference (the cloud's voxel centroids)
    chosen_from = points if registration == "icp" else feature._start.cloud
    assert set(map(tuple, s)) <= set(map(tuple, chosen_from))
    np.testing.assert_allclose(feature.keypoints, s, atol=1e-9 if registration == "icp" else 2e-3)


# --- keypoints-tracked: tracking -------------------------------------------------------------


@pytest.mark.parametrize("config, worst, mean", [
    # measured on five samplings: ICP max 2.5-3.6 mm, mean 1.1-1.6 mm; point-to-plane alone
    # (slide_weight 0) max 0.3-0.4 mm, mean 0.1 mm; the sheet moved 6 cm and turned 30 degrees
    ({"registration": "icp"}, 5e-3, 2.5e-3),
    ({"registration": "icp", "slide_weight": 0.0}, 1e-3, 0.3e-3),
    # CPD's centroids wander along the resampled surface by millimetres: measured on four samplings
    # max 7.9-9.1 mm, mean 3.2-4.2 mm (its strength is elsewhere: it does not slide along a rope)
    ({"registration": "cpd"}, 12e-3, 5e-3),
])
def test_keypoints_follow_a_rigid_motion(rng, config, worst, mean):
    frames = rigid_sequence(rng)
    feature, s = tracked(frames, **config)
    truth = np.array([moved(motion(i), feature.keypoints) for i in range(FRAMES)])
    error = np.linalg.norm(s - truth, axis=2)
    assert error.max() < worst and error.mean() < mean, (config, error.max(), error.mean())


@pytest.mark.parametrize("registration, worst, mean", [("icp", 10e-3, 3.5e-3), ("cpd", 15e-3, 5.5e-3)])
def test_keypoints_follow_the_material_of_a_twisting_sheet(rng, registration, worst, mean):
    """The sheet moves as before and twists by up to 0.25 mm more each frame (7.5 mm at the end).
    Measured: ICP max 6.9-7.6 mm, mean 2.2-2.8 mm on five samplings (slide_weight 0: max 17-20 mm);
    CPD max 9.9-12.6 mm, mean 3.4-4.3 mm on two."""
    uvs = [random_uv(rng) for _ in range(FRAMES)]
    frames = [percept(moved(motion(i), sheet(uvs[i], 5e-4 * i)), 0.1 * i) for i in range(FRAMES)]
    feature, s = tracked(frames, registration=registration)
    truth = material_truth(feature, frames[0].cloud.points, uvs[0], lambda i: 5e-4 * i)
    error = np.linalg.norm(s - truth, axis=2)
    assert error.max() < worst and error.mean() < mean, (error.max(), error.mean())


@pytest.mark.parametrize("registration", REGISTRATIONS)
def test_tracking_is_deterministic(rng, registration):
    frames = rigid_sequence(rng)[:8]
    np.testing.assert_array_equal(tracked(frames, registration=registration)[1],
                                  tracked(frames, registration=registration)[1])


@pytest.mark.parametrize("registration, within", [("icp", 1e-3), ("cpd", 5e-3)])
def test_same_cloud_same_keypoints_by_tracking_or_by_restart(rng, registration, within):
    frames = rigid_sequence(rng)
    _, s = tracked(frames, registration=registration)
    fresh = TrackedKeypointsFeature(TrackedKeypointsConfig(registration=registration))
    fresh.fit(frames[:1])
    restart = fresh(frames[-1]).reshape(-1, 3)  # the start registered straight onto the last cloud
    # measured: ICP 0.0-0.6 mm; CPD 0.0-3.4 mm on three samplings (its EM converged to 1e-5: at
    # 1e-3, 9-13 mm)
    assert np.max(np.linalg.norm(restart - s[-1], axis=1)) < within


# --- keypoints-tracked: time order -----------------------------------------------------------


@pytest.mark.parametrize("registration, goal_within", [("icp", 5e-3), ("cpd", 12e-3)])
def test_the_goal_does_not_leak_into_the_exploration(rng, registration, goal_within):
    """The loop's order: fit(exploration), the goal (recorded later than the start), then the
    exploration from its start. The exploration reads as if the goal had never been read."""
    frames = rigid_sequence(rng)
    exploration, goal = frames[:10], frames[-1]
    config = TrackedKeypointsConfig(registration=registration)
    with_goal = TrackedKeypointsFeature(config)
    with_goal.fit(exploration)
    s_goal = with_goal(goal).reshape(-1, 3)
    after_goal = np.array([with_goal(p) for p in exploration])
    without = TrackedKeypointsFeature(config)
    without.fit(exploration)
    np.testing.assert_array_equal(after_goal, np.array([without(p) for p in exploration]))
    # the goal: the start registered from scratch across 6 cm and 30 degrees (measured ICP 0.7-2.5 mm)
    truth = moved(motion(FRAMES - 1), with_goal.keypoints)
    assert np.max(np.linalg.norm(s_goal - truth, axis=1)) < goal_within
    # the exploration's start, stamped before the goal, restarts on the start cloud itself
    np.testing.assert_allclose(after_goal[0].reshape(-1, 3), with_goal.keypoints, atol=3e-3)


@pytest.mark.parametrize("registration", REGISTRATIONS)
def test_a_cloud_stamped_before_the_last_restarts_from_the_start(rng, registration):
    frames = rigid_sequence(rng)[:12]
    feature, _ = tracked(frames, registration=registration)
    back = feature(frames[3])  # stamped 0.3 s after one stamped 1.1 s
    fresh = TrackedKeypointsFeature(TrackedKeypointsConfig(registration=registration))
    fresh.fit(frames[:1])
    np.testing.assert_array_equal(back, fresh(frames[3]))


@pytest.mark.parametrize("registration", REGISTRATIONS)
def test_reset_keeps_the_fitted_keypoints_unless_the_roi_changes(rng, registration):
    frames = rigid_sequence(rng)[:3]
    feature, s = tracked(frames, registration=registration)
    chosen = feature.keypoints
    feature.reset(ObjectInfo())
    np.testing.assert_array_equal(feature.keypoints, chosen)
    np.testing.assert_allclose(feature(frames[2]).reshape(-1, 3), s[2], atol=2e-3)  # restarts after reset
    feature.reset(ObjectInfo(roi=((0.1, 0.0, -1.0), (0.2, 0.1, 1.0))))
    with pytest.raises(NotFitted):
        _ = feature.keypoints
    chosen = feature(frames[0]).reshape(-1, 3)  # the first cloud after reset chooses anew, in the ROI
    assert np.all(chosen[:, 0] >= 0.1)


# --- keypoints-tracked: occlusion and bad input ----------------------------------------------


@pytest.mark.parametrize("registration, hidden_within, all_within", [("icp", 6e-3, 6e-3), ("cpd", 6e-3, 12e-3)])
def test_an_occluded_keypoint_keeps_its_prediction(rng, registration, hidden_within, all_within):
    """Frames 10-19 lose every point within 3 cm of keypoint 0 (an occluder in front of it). ICP
    keeps the whole cloud's motion for it, CPD its rigid step (the non-rigid one would fold it onto
    the rim of the hole: 23-33 mm off)."""
    frames = rigid_sequence(rng)
    feature = TrackedKeypointsFeature(TrackedKeypointsConfig(registration=registration))
    feature.fit(frames[:1])
    hidden = feature.keypoints[0]
    errors = []
    for i, p in enumerate(frames):
        truth = moved(motion(i), feature.keypoints)
        if 10 <= i < 20:
            points = p.cloud.points
            p = percept(points[np.linalg.norm(points - truth[0], axis=1) > 0.03], p.cloud.stamp)
        s = feature(p).reshape(-1, 3)
        assert np.all(np.isfinite(s))
        errors.append(np.linalg.norm(s - truth, axis=1))
    errors = np.array(errors)
    np.testing.assert_array_equal(feature.keypoints[0], hidden)
    # measured: ICP 3.3-4.7 mm while hidden, all 3.5-4.8 mm; CPD 3.5-3.9 mm hidden, all 8.6-8.9 mm
    assert errors[10:20, 0].max() < hidden_within and errors.max() < all_within


@pytest.mark.parametrize("registration", REGISTRATIONS)
def test_bad_clouds_are_refused(rng, registration):
    feature = TrackedKeypointsFeature(TrackedKeypointsConfig(registration=registration))
    with pytest.raises(BadInput, match="with a cloud"):
        feature(Percept(None, None))
    with pytest.raises(BadInput, match="0 points"):
        feature(percept(np.zeros((0, 3)), 0.0))
    with pytest.raises(BadInput, match="3 points"):
        feature(percept(np.eye(3), 0.0))
    nan_cloud = SimpleNamespace(points=np.full((50, 3), np.nan), stamp=0.0)  # a cloud that skipped its checks
    with pytest.raises(BadInput, match="non-finite"):
        feature(Percept(None, nan_cloud))
    with pytest.raises(BadInput, match="distinct"):
        feature(percept(np.ones((50, 3)), 0.0))
    with pytest.raises(BadInput, match="at least one percept"):
        feature.fit([])
    feature.reset(ObjectInfo(roi=((1.0, 1.0, 1.0), (2.0, 2.0, 2.0))))
    with pytest.raises(BadInput, match="0 points inside the ROI"):
        feature(percept(sheet(random_uv(rng)), 0.0))


@pytest.mark.parametrize("registration", REGISTRATIONS)
def test_a_lost_object_is_a_bad_frame_and_tracking_goes_on(rng, registration):
    frames = rigid_sequence(rng)[:4]
    feature, _ = tracked(frames[:3], registration=registration)
    far = percept(frames[3].cloud.points + 1.0, 0.35)  # everything a metre away
    with pytest.raises(BadInput, match="lost track"):
        feature(far)
    s = feature(frames[3]).reshape(-1, 3)
    assert np.max(np.linalg.norm(s - moved(motion(3), feature.keypoints), axis=1)) < 5e-3


@pytest.mark.parametrize("field, value", [("count", 0), ("window", 0.0), ("max_step", -1.0), ("max_jump", 0.001),
                                          ("min_points", 5), ("slide_weight", 1.5), ("iterations", 0),
                                          ("registration", "sift"), ("cpd_points", 2), ("cpd_w", 1.0)])
def test_bad_configs_are_refused(field, value):
    with pytest.raises(BadInput, match=field):
        TrackedKeypointsConfig(**{field: value})
