"""rope-curve on clouds sampled around a known centre line; the oracle on known vertices."""

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.features.curves import orient, resample_by_arc_length
from shapeservo.features.oracle_vertices import OracleVerticesFeature
from shapeservo.features.rope_curve import RopeCurveConfig, RopeCurveFeature
from shapeservo.types import CameraIntrinsics, Frame, Percept, PointCloud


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


def percept_of(points):
    frame = Frame(depth=np.zeros((4, 4)), intrinsics=CameraIntrinsics.from_fovy(4, 4, 45.0),
                  T_world_cam=np.eye(4) @ np.diag([1, 1, 1, 1.0]))
    return Percept(frame=frame, cloud=PointCloud(points))


def test_arc_length_resampling_of_a_straight_line():
    line = np.array([[0, 0, 0], [0.1, 0, 0], [1.0, 0, 0]])
    np.testing.assert_allclose(resample_by_arc_length(line, 5)[:, 0], [0, 0.25, 0.5, 0.75, 1.0])


def test_rope_curve_finds_the_centre_line(rng):
    centre = u_curve(400)
    feature = RopeCurveFeature(RopeCurveConfig(k=8, surface_offset=0.0))
    s = feature(percept_of(tube_cloud(centre, 0.006, rng))).reshape(8, 3)
    truth = resample_by_arc_length(centre, 8)
    # measured: mean 2-2.6 mm, worst point 4-6 mm (arc length drifts along the tangent)
    assert np.max(np.linalg.norm(s - truth, axis=1)) < 7e-3
    assert np.mean(np.linalg.norm(s - truth, axis=1)) < 3e-3


def test_rope_curve_order_is_consistent_and_bridges_gaps(rng):
    centre = u_curve(400)
    cloud = tube_cloud(centre, 0.006, rng)
    gap = np.abs(cloud[:, 0] + 0.15) < 0.008  # an occluder hides 1.6 cm of the rope
    feature = RopeCurveFeature(RopeCurveConfig(k=8, surface_offset=0.0))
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
        RopeCurveFeature()(percept_of(rng.normal(0, 0.001, size=(5, 3))))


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
