"""rope-curve on clouds sampled around a known centre line; the oracle on known vertices."""

import numpy as np
import pytest

from shapeservo.errors import BadInput, NotFitted
from shapeservo.features.curves import orient, resample_by_arc_length
from shapeservo.features.oracle_vertices import OracleVerticesConfig, OracleVerticesFeature
from shapeservo.features.rope_curve import RopeCurveConfig, RopeCurveFeature
from shapeservo.types import CameraIntrinsics, Frame, ObjectInfo, Percept, PointCloud

ROPE = ObjectInfo(kind="rope", radius=0.006)


def u_curve(n):
    """A hanging-rope-like centre line: a parabola of 0.6 m width and 0.25 m depth in the x-z plane."""
    x = np.linspace(-0.3, 0.3, n)
    return np.stack([x, np.zeros(n), 0.8 - 0.25 * (1 - (x / 0.3) ** 2)], axis=1)


def tube_cloud(centre, radius, rng, per_point=30):
    """Points on a tube of ``radius`` around the polyline ``centre``, the full circumference."""
    tangents = np.gradient(centre, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    a = np.cross(tangents, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(tangents, a)
    phi = rng.uniform(0, 2 * np.pi, size=(len(centre), per_point))
    pts = centre[:, None] + radius * (np.cos(phi)[..., None] * a[:, None] + np.sin(phi)[..., None] * b[:, None])
    return pts.reshape(-1, 3)


def percept_of(points, camera_position=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, 3] = camera_position
    frame = Frame(depth=np.zeros((4, 4)), intrinsics=CameraIntrinsics.from_fovy(4, 4, 45.0), T_world_cam=T)
    return Percept(frame=frame, cloud=PointCloud(points))


def rope_curve(**config):
    feature = RopeCurveFeature(RopeCurveConfig(**config))
    feature.reset(ROPE)
    return feature


def test_arc_length_resampling_of_a_straight_line():
    line = np.array([[0, 0, 0], [0.1, 0, 0], [1.0, 0, 0]])
    np.testing.assert_allclose(resample_by_arc_length(line, 5)[:, 0], [0, 0.25, 0.5, 0.75, 1.0])


def test_rope_curve_finds_the_centre_line(rng):
    centre = u_curve(400)
    feature = rope_curve(k=8, surface_offset=0.0)
    s = feature(percept_of(tube_cloud(centre, 0.006, rng))).reshape(8, 3)
    truth = resample_by_arc_length(centre, 8)
    # measured: mean 2-2.6 mm, worst point 4-6 mm (arc length drifts along the tangent)
    assert np.max(np.linalg.norm(s - truth, axis=1)) < 7e-3
    assert np.mean(np.linalg.norm(s - truth, axis=1)) < 3e-3


def test_rope_curve_order_is_consistent_and_bridges_gaps(rng):
    centre = u_curve(400)
    cloud = tube_cloud(centre, 0.006, rng)
    gap = np.abs(cloud[:, 0] + 0.15) < 0.008  # an occluder hides 1.6 cm of the rope
    feature = rope_curve(k=8, surface_offset=0.0)
    s1 = feature(percept_of(cloud[~gap])).reshape(8, 3)
    s2 = feature(percept_of(cloud[rng.permutation(len(cloud))][: len(cloud) // 2])).reshape(8, 3)
    assert s1[0, 0] < s1[-1, 0] and s2[0, 0] < s2[-1, 0]  # first point: smaller x
    truth = resample_by_arc_length(centre, 8)
    for s in (s1, s2):
        assert np.max(np.linalg.norm(s - truth, axis=1)) < 7e-3
        assert np.mean(np.linalg.norm(s - truth, axis=1)) < 3e-3


def test_orient_uses_the_previous_order_when_ends_are_ambiguous():
    pts = np.array([[0.0, 0, 0], [0.0, 0, 1.0]])
    assert orient(pts, np.array([1.0, 0, 0]), pts[::-1], 0.02)[0, 2] == 1.0
    assert orient(pts[::-1], np.array([0, 0, 1.0]), None, 0.02)[0, 2] == 0.0


def test_too_few_points_raise(rng):
    with pytest.raises(BadInput):
        rope_curve()(percept_of(rng.normal(0, 0.001, size=(5, 3))))


def test_oracle_needs_ground_truth_and_reads_vertices():
    vertices = u_curve(41)
    s = OracleVerticesFeature()(Percept(None, None, vertices))
    np.testing.assert_allclose(s.reshape(8, 3)[[0, -1]], vertices[[0, -1]])
    with pytest.raises(BadInput):
        OracleVerticesFeature()(Percept(None, None, None))


def test_smoothing_keeps_ends_and_straight_lines_and_shortens_zigzags():
    from shapeservo.features.curves import smooth_polyline

    line = np.stack([np.linspace(0, 1, 11), np.zeros(11), np.zeros(11)], axis=1)
    np.testing.assert_allclose(smooth_polyline(line, 3), line, atol=1e-15)
    zigzag = line.copy()
    zigzag[1:-1:2, 1] = 0.02
    smoothed = smooth_polyline(zigzag, 1)
    np.testing.assert_array_equal(smoothed[[0, -1]], zigzag[[0, -1]])

    def length(p):
        return np.linalg.norm(np.diff(p, axis=0), axis=1).sum()

    assert length(line) <= length(smoothed) < length(zigzag)


@pytest.mark.parametrize("field", [
    {"neighbours": 0},  # was an IndexError deep in knn_graph
    {"bin_length": 0.0},  # was a ValueError from np.bincount
    {"k": 1},
    {"voxel": -0.004},
    {"ambiguity": -1.0},
    {"min_points": 2},
    {"smoothing_passes": -1},
    {"surface_offset": float("nan")},
    {"surface_offset": -0.001},
    {"orientation_axis": (0.0, 0.0, 0.0)},
    {"orientation_axis": (1.0, float("inf"), 0.0)},
    {"orientation_axis": (1.0, 0.0)},
    {"k": "8"},
])
def test_rope_curve_config_checks_its_fields_when_built(field):
    with pytest.raises(BadInput, match=next(iter(field))):  # the message names the field
        RopeCurveConfig(**field)
    with pytest.raises(BadInput, match="k"):
        OracleVerticesConfig(k=0)


def test_surface_offset_comes_from_the_radius_or_the_config(rng):
    cloud = percept_of(tube_cloud(u_curve(400), 0.006, rng), camera_position=(0.0, -1.2, 0.7))
    with pytest.raises(NotFitted, match="reset"):
        RopeCurveFeature()(cloud)  # no radius known and no surface_offset set
    feature = RopeCurveFeature()
    feature.reset(ObjectInfo(kind="rope"))  # radius None
    with pytest.raises(NotFitted, match="surface_offset"):
        feature(cloud)
    feature.reset(ROPE)
    assert feature.surface_offset == pytest.approx(np.pi / 4 * 0.006)
    s = feature(cloud).reshape(8, 3)
    thicker = RopeCurveFeature()
    thicker.reset(ObjectInfo(kind="rope", radius=0.012))
    moved = np.linalg.norm(thicker(cloud).reshape(8, 3) - s, axis=1)
    np.testing.assert_allclose(moved, np.pi / 4 * 0.006, rtol=1e-9)  # each point further along its ray
    explicit = RopeCurveFeature(RopeCurveConfig(surface_offset=0.0047))
    explicit.reset(ObjectInfo(kind="rope", radius=0.5))  # an explicit offset wins over the radius
    np.testing.assert_allclose(explicit(cloud).reshape(8, 3) - s, 0.0, atol=2e-5)


def test_reset_forgets_the_previous_order(rng):
    feature = rope_curve()
    assert feature.point_dim == 3 and feature.unit == "m"
    feature(percept_of(tube_cloud(u_curve(400), 0.006, rng)))
    assert feature._previous is not None
    feature.reset(ROPE)
    assert feature._previous is None


def test_a_centre_point_at_the_camera_raises_instead_of_nan(rng):
    """Regression: a centre point at the optical centre has a zero viewing ray; the surface
    offset divided by its length and rope-curve returned NaN."""
    cloud = tube_cloud(u_curve(400), 0.006, rng)
    at = rope_curve().centre_points(cloud)[-1]
    with pytest.raises(BadInput, match="optical centre"):
        rope_curve()(percept_of(cloud, camera_position=at))


def test_short_bins_along_a_long_arc_allocate_nothing_more(rng):
    """Regression: bins counted with np.bincount up to arc / bin_length; bin_length=1e-12 m asked
    for 6.4 TiB (MemoryError). Only the occupied bins are counted now."""
    cloud = percept_of(tube_cloud(u_curve(400), 0.006, rng))
    s = rope_curve(bin_length=1e-12, surface_offset=0.0)(cloud)
    assert s.shape == (24,) and np.all(np.isfinite(s))


def test_a_cloud_in_hundreds_of_pieces_is_not_a_rope(rng):
    """Regression: bridging the kNN graph's pieces is quadratic in their number (150 pieces 0.5 s,
    400 pieces 2.5 s, a million-point cloud of 13-point clumps would never end)."""
    clumps = rng.uniform(-5, 5, size=(150, 1, 3)) + rng.uniform(0, 0.05, size=(150, 20, 3))
    with pytest.raises(BadInput, match="150 separate pieces"):
        rope_curve()(percept_of(clumps.reshape(-1, 3)))


@pytest.mark.parametrize("scale", [1e200, 1e300])
def test_oracle_on_overflowing_vertices_raises_instead_of_nan(scale):
    """Regression: vertices of 1e200 m overflow the arc length to inf and the oracle returned NaN."""
    with pytest.raises(BadInput, match="finite"):
        OracleVerticesFeature()(Percept(None, None, u_curve(41) * scale))


@pytest.mark.parametrize("points", [np.zeros((0, 3)), np.zeros((1, 3)), np.zeros((500, 3)),
                                    np.tile([[0.1, 0.2, 0.9]], (2000, 1))])
def test_degenerate_clouds_raise_bad_input(points):
    with pytest.raises(BadInput):
        rope_curve()(percept_of(points))
    with pytest.raises(BadInput):
        OracleVerticesFeature()(Percept(None, None, points))
