"""Perception: back-projection with a known transform, masks, Open3D filters, resampling, bad frames."""

import numpy as np
import pytest

from shapeservo.cloud_ops import remove_statistical_outliers, voxel_downsample
from shapeservo.errors import BadInput
from shapeservo.perception.backproject import backproject, project
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.perception.masks import hsv_channels, hsv_depth_mask, in_colour_range, rgb_to_hsv
from shapeservo.perception.resample import resample
from shapeservo.types import CameraIntrinsics, Frame, ObjectInfo
from tests.conftest import plane_frame


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_backprojection_inverts_projection_under_a_known_transform(rng):
    K = CameraIntrinsics.from_fovy(80, 60, 50.0)
    T = np.eye(4)
    T[:3, :3] = rotation_z(0.3) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.1, -0.2, 1.5]
    depth = rng.uniform(0.5, 2.0, size=(60, 80))
    pts = backproject(depth, K, T, np.ones((60, 80), bool))
    u, v, z = project(pts, K, T)  # back to the pixel each point came from, at its depth
    vv, uu = np.mgrid[0:60, 0:80]
    np.testing.assert_allclose(u, uu.ravel(), atol=1e-9)
    np.testing.assert_allclose(v, vv.ravel(), atol=1e-9)
    np.testing.assert_allclose(z, depth.ravel(), atol=1e-12)
    with pytest.raises(BadInput, match="project"):
        project(pts[:, :2], K, T)


def test_backprojection_skips_invalid_depth():
    f = plane_frame(1.0)
    depth = np.array(f.depth)
    depth[0, :] = np.nan
    depth[1, :] = 0.0
    pts = backproject(depth, f.intrinsics, f.T_world_cam, np.ones(depth.shape, bool))
    assert len(pts) == depth.size - 2 * depth.shape[1]
    np.testing.assert_allclose(pts[:, 2], 1.0)


def test_hsv_known_colours():
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [128, 128, 128]]], dtype=np.uint8)
    hsv = rgb_to_hsv(rgb)
    np.testing.assert_allclose(hsv[0, :, 0], [0, 120, 240, 0])
    np.testing.assert_allclose(hsv[0, :, 1], [1, 1, 1, 0])
    frame = Frame(depth=np.array([[0.3, 0.3, 0.3, 0.3]]), intrinsics=CameraIntrinsics(4, 1, 1, 1, 1.5, 0),
                  T_world_cam=np.eye(4), rgb=rgb)
    mask = hsv_depth_mask(frame, (340.0, 20.0), 0.5, 0.2, (0.2, 0.6))  # hue range wrapping through 0
    np.testing.assert_array_equal(mask[0], [True, False, False, False])
    assert not hsv_depth_mask(frame, (340.0, 20.0), 0.5, 0.2, (0.4, 0.6)).any()


def test_outlier_removal_drops_far_points(rng):
    cloud = rng.normal(0, 0.01, size=(500, 3))
    with_outliers = np.concatenate([cloud, [[1.0, 1.0, 1.0], [-1.0, 0.5, 0.2]]])
    kept = remove_statistical_outliers(with_outliers, 20, 3.0)
    assert len(kept) >= 480 and np.abs(kept).max() < 0.1


def test_voxel_grid_keeps_one_point_per_cell():
    pts = np.array([[0.001, 0.001, 0.001], [0.002, 0.002, 0.002], [0.011, 0.0, 0.0]])
    assert len(voxel_downsample(pts, 0.005)) == 2


def test_resample_gives_exactly_n(rng):
    few = rng.normal(size=(100, 3))
    out = resample(few, 2048, rng, jitter=5e-4)
    assert out.shape == (2048, 3)
    np.testing.assert_array_equal(out[:100], few)
    nearest = np.min(np.linalg.norm(out[100:, None] - few[None], axis=2), axis=1)
    assert 1e-4 < np.median(nearest) < 2e-3  # duplicates moved by about 0.5 mm jitter
    many = rng.normal(size=(5000, 3))
    assert resample(many, 2048, rng).shape == (2048, 3)


def test_pipeline_on_a_plane_returns_n_points_at_its_depth():
    cloud = DepthPerception(DepthPerceptionConfig(num_points=512, voxel=0.01))(plane_frame(1.2, (160, 120)))
    assert cloud.points.shape == (512, 3)
    assert np.abs(cloud.points[:, 2] - 1.2).max() < 2e-3


def _frame_with(depth=None, seg=None, size=(64, 48)):
    f = plane_frame(1.0, size)
    return Frame(depth=f.depth if depth is None else depth, intrinsics=f.intrinsics, T_world_cam=f.T_world_cam,
                 segmentation=f.segmentation if seg is None else seg)


@pytest.mark.parametrize("frame_kw", [
    {"depth": np.full((48, 64), np.nan)},
    {"depth": np.zeros((48, 64))},
    {"seg": np.zeros((48, 64), np.int32)},
    {"seg": np.pad(np.ones((5, 5), np.int32), ((0, 43), (0, 59)))},  # 25 object pixels < 50
])
def test_bad_frames_raise_bad_input(frame_kw):
    with pytest.raises(BadInput):
        DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.002))(_frame_with(**frame_kw))


def test_wrong_shapes_raise_bad_input():
    f = plane_frame()
    with pytest.raises(BadInput):
        Frame(depth=np.ones((10, 10)), intrinsics=f.intrinsics, T_world_cam=np.eye(4))
    with pytest.raises(BadInput):
        Frame(depth=f.depth, intrinsics=f.intrinsics, T_world_cam=np.eye(3))
    with pytest.raises(BadInput):
        DepthPerception()(Frame(depth=f.depth, intrinsics=f.intrinsics, T_world_cam=np.eye(4)))  # no segmentation


@pytest.mark.parametrize("field", [
    {"outlier_neighbours": 0},  # was a bare Open3D RuntimeError at the first frame
    {"outlier_std": 0.0},  # likewise
    {"outlier_std": float("nan")},
    {"voxel": 0.0},
    {"voxel": float("inf")},
    {"min_points": 0},
    {"num_points": 10},  # below min_points
    {"jitter": -1e-3},
    {"depth_range": (1.0, 0.5)},
    {"depth_range": (0.2, float("inf"))},
    {"depth_range": (0.2,)},
    {"hue_range": (0.0, 400.0)},
    {"min_saturation": 1.5},
    {"min_value": -0.1},
    {"mask": "lab"},
    {"seed": -1},
    {"outlier_neighbours": 2.5},
])
def test_config_checks_its_fields_when_built(field):
    with pytest.raises(BadInput, match=next(iter(field))):  # the message names the field
        DepthPerceptionConfig(**field)


@pytest.mark.parametrize("mask", ["segmentation", "hsv"])
def test_depth_outside_the_range_is_no_return(mask):
    """Regression: half a frame at 1e30 m made Open3D's voxel grid raise "voxel_size is too small"
    (the far points survived the outlier filter); depth beyond depth_range is now no return."""
    f = plane_frame(1.0)
    depth = np.array(f.depth)
    depth[:, :32] = 1e30
    depth[:4] = np.inf
    depth[-4:] = 2.5 * np.arange(64) - 80.0  # negative, zero and beyond-range values
    frame = Frame(depth=depth, intrinsics=f.intrinsics, T_world_cam=f.T_world_cam, segmentation=f.segmentation,
                  rgb=np.full((48, 64, 3), [200, 60, 20], np.uint8))
    cloud = DepthPerception(DepthPerceptionConfig(mask=mask, num_points=64))(frame)
    assert cloud.points.shape == (64, 3)
    assert np.abs(cloud.points[:, 2] - 1.0).max() < 2e-3


@pytest.mark.parametrize("bad", [np.inf, np.nan, 1e30, -2e6])
def test_cloud_ops_reject_non_finite_or_absurd_coordinates(bad, rng):
    pts = rng.normal(0, 0.1, size=(100, 3))
    pts[7, 1] = bad
    with pytest.raises(BadInput, match="within"):
        voxel_downsample(pts, 0.01)
    with pytest.raises(BadInput, match="within"):
        remove_statistical_outliers(pts, 20, 3.0)


def test_cloud_ops_reject_bad_parameters_before_open3d(rng):
    pts = rng.normal(0, 0.1, size=(100, 3))
    with pytest.raises(BadInput, match="too small"):  # 2e6 m / 1e-6 m overflows Open3D's int32 grid
        voxel_downsample(np.array([[-1e6, 0, 0], [1e6, 0, 0]]), 1e-6)
    with pytest.raises(BadInput, match="neighbours"):
        remove_statistical_outliers(pts, 0, 3.0)
    with pytest.raises(BadInput, match="std_ratio"):
        remove_statistical_outliers(pts, 20, 0.0)
    with pytest.raises(BadInput, match="shape"):
        voxel_downsample(np.zeros((5, 2)), 0.01)


def test_reset_restarts_the_draws_and_takes_the_label():
    frame = plane_frame(1.0)
    seg = np.array(frame.segmentation)
    seg[:, :32] = 7
    frame = Frame(depth=frame.depth, intrinsics=frame.intrinsics, T_world_cam=frame.T_world_cam, segmentation=seg)
    perception = DepthPerception(DepthPerceptionConfig(num_points=4096, voxel=0.001))  # more than the pixels
    first = perception(frame).points
    assert np.all(first[:, 0] > 0)  # label 1 (types.OBJECT_LABEL) until reset: the right half
    assert not np.array_equal(perception(frame).points, first)  # the draws go on
    perception.reset(ObjectInfo(label=1))
    np.testing.assert_array_equal(perception(frame).points, first)  # same seed, same draws
    perception.reset(ObjectInfo(label=7))
    assert np.all(perception(frame).points[:, 0] < 0)


def test_stride_resampling_is_deterministic_evenly_ranked_and_exact_in_count():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (1000, 3))
    a = resample(points, 100, np.random.default_rng(1), sampling="stride")
    b = resample(points[rng.permutation(1000)], 100, np.random.default_rng(2), sampling="stride")
    np.testing.assert_array_equal(a, b)  # the same cloud in any order, any rng: the same points
    ordered = points[np.lexsort((points[:, 2], points[:, 1], points[:, 0]))]
    np.testing.assert_array_equal(a[[0, -1]], ordered[[0, -1]])  # first and last ranks, evenly between
    assert len({tuple(p) for p in a}) == 100
    up = resample(points[:10], 25, np.random.default_rng(3), sampling="stride")  # duplicates, no jitter
    assert up.shape == (25, 3) and {tuple(p) for p in up} == {tuple(p) for p in points[:10]}
    with pytest.raises(BadInput, match="sampling"):
        resample(points, 10, rng, sampling="fps")


def test_the_colour_table_answers_as_converting_every_pixel():
    """hsv_depth_mask looks colours up in a table built from the same conversion: the same mask."""
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    rgb[:8] = (30, 40, 200)  # blue: in the range below
    depth = rng.uniform(0.1, 2.0, (48, 64))
    frame = Frame(depth=depth, intrinsics=CameraIntrinsics.from_fovy(64, 48, 60.0), T_world_cam=np.eye(4), rgb=rgb)
    for hue_range in ((200.0, 260.0), (340.0, 20.0)):  # and one that wraps through 0
        got = hsv_depth_mask(frame, hue_range, 0.2, 0.03, (0.05, 1.2))
        want = in_colour_range(*hsv_channels(rgb), hue_range, 0.2, 0.03) & (depth >= 0.05) & (depth <= 1.2)
        np.testing.assert_array_equal(got, want)
        assert 0 < got.sum() < got.size
    assert hsv_depth_mask(frame, (200.0, 260.0), 0.2, 0.03, (0.0, 3.0))[:8].all()
