"""Material coordinates for keypoint semantic consistency (001 IV-A): an affine deformation inverted
exactly, a moved and bent bar, a rope bent into an arc, a sheet seen off its surface, the drift of
keypoints on the material, and bad input."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput
from shapeservo.offline.material import drift, material_coordinates

ROTATION = Rotation.from_euler("xyz", [0.3, -0.5, 1.0])
SHIFT = np.array([0.4, 0.1, 0.2])


def grid(*axes):
    """(prod len, 3) every combination of the three coordinate arrays ``axes``."""
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def test_an_affine_deformation_is_inverted_exactly():
    rest = grid(*[0.01 * np.arange(5)] * 3)
    linear = np.array([[1.2, 0.1, 0.0], [0.05, 0.9, 0.2], [0.0, -0.1, 1.1]])
    offset = np.array([0.3, -0.2, 0.5])
    inside = np.random.default_rng(0).uniform(0.005, 0.035, (200, 3))
    queries = np.vstack([inside, rest])  # inside the cells and on the vertices themselves
    mapped = material_coordinates(queries @ linear.T + offset, rest @ linear.T + offset, rest)
    np.testing.assert_allclose(mapped, queries, rtol=0, atol=1e-9)


def test_a_moved_and_bent_bar_maps_its_surface_back():
    spacing, radius = 0.005, 0.15
    rest = grid(spacing * np.arange(41), np.linspace(-0.01, 0.01, 5), np.linspace(-0.005, 0.005, 3))

    def bend(p):
        # the bar's axis (x) wound on a circle of this radius in the x-z plane, a fibre at height z on radius - z
        angle, fibre = p[:, 0] / radius, radius - p[:, 2]
        bent = np.column_stack([fibre * np.sin(angle), p[:, 1], radius - fibre * np.cos(angle)])
        return ROTATION.apply(bent) + SHIFT

    rng = np.random.default_rng(1)
    top = np.column_stack([rng.uniform(0.02, 0.18, 300), rng.uniform(-0.01, 0.01, 300), np.full(300, 0.005)])
    side = np.column_stack([rng.uniform(0.02, 0.18, 300), np.full(300, -0.01), rng.uniform(-0.005, 0.005, 300)])
    for surface in (top, side):
        mapped = material_coordinates(bend(surface), bend(rest), rest)
        # affine in a neighbourhood: second-order error ~ spacing^2 / radius; 0.4 spacing^2 / radius here
        assert np.max(np.linalg.norm(mapped - surface, axis=1)) < 0.03 * spacing


def test_a_rope_bent_into_an_arc_keeps_arc_length():
    spacing, radius, count = 0.01, 0.1, 41
    rest = np.column_stack([spacing * np.arange(count), np.zeros(count), np.zeros(count)])

    def arc(length, lift=0.0):
        # arc length s at angle s / radius in the x-z plane; ``lift`` moves off the arc's plane (along y)
        angle = length / radius
        on_arc = np.column_stack([radius * np.sin(angle), np.full(len(length), lift), radius - radius * np.cos(angle)])
        return ROTATION.apply(on_arc) + SHIFT

    chain = arc(rest[:, 0])
    length = np.random.default_rng(2).uniform(0.03, 0.37, 300)
    for lift in (0.0, 0.003):
        mapped = material_coordinates(arc(length, lift), chain, rest)
        np.testing.assert_allclose(mapped[:, 0], length, atol=0.01 * spacing)
        # a chain says nothing across itself: the rest coordinates off the rope stay exactly zero
        np.testing.assert_array_equal(mapped[:, 1:], 0.0)
    # on the polyline between vertices i and i + 1 at fraction f: the rest position (i + f) spacing
    rng = np.random.default_rng(3)
    i, f = rng.integers(2, count - 3, 300), rng.uniform(0.0, 1.0, 300)
    mapped = material_coordinates(chain[i] + f[:, None] * (chain[i + 1] - chain[i]), chain, rest)
    np.testing.assert_allclose(mapped[:, 0], (i + f) * spacing, atol=0.03 * spacing)


def test_a_point_off_a_sheet_maps_onto_the_sheet():
    # a flat cloth moved rigidly; a camera point 2 mm off its surface lands on the rest sheet
    rest = grid(0.01 * np.arange(11), 0.01 * np.arange(11), [0.0])
    rng = np.random.default_rng(4)
    on_sheet = np.column_stack([rng.uniform(0.02, 0.08, (100, 2)), np.zeros(100)])
    off = on_sheet + [0.0, 0.0, 0.002]
    mapped = material_coordinates(ROTATION.apply(off) + SHIFT, ROTATION.apply(rest) + SHIFT, rest)
    np.testing.assert_allclose(mapped, on_sheet, atol=1e-9)


def test_one_neighbour_gives_the_nearest_vertex_rest_position():
    rest = grid(0.01 * np.arange(4), 0.01 * np.arange(4), 0.01 * np.arange(4))
    deformed = rest * [1.5, 1.0, 0.8]
    points = deformed[[5, 17, 40]] + 0.001
    np.testing.assert_array_equal(material_coordinates(points, deformed, rest, neighbours=1), rest[[5, 17, 40]])


def test_no_points_give_an_empty_result():
    rest = grid(*[0.01 * np.arange(3)] * 3)
    assert material_coordinates(np.zeros((0, 3)), rest, rest).shape == (0, 3)


def test_drift_on_a_constructed_case():
    frames = 8
    angle = 2.0 * np.pi * np.arange(frames) / frames
    material = np.zeros((frames, 3, 3))
    material[:, 0] = [0.1, 0.2, 0.3]  # stays on the same material point
    material[:, 1, 0] = 0.5 + 0.004 * (-1.0) ** np.arange(frames)  # steps 4 mm either side of 0.5 m
    material[:, 2, :2] = 0.006 * np.column_stack([np.cos(angle), np.sin(angle)])  # a 6 mm circle
    np.testing.assert_allclose(drift(material), [0.0, 0.004, 0.006], atol=1e-15)
    np.testing.assert_array_equal(drift(material[:1]), np.zeros(3))


@pytest.mark.parametrize("points, deformed, rest, neighbours, match", [
    (np.zeros((4, 3)), np.zeros((10, 3)), np.zeros((9, 3)), 4, "rest has 9 vertices, expected the 10"),
    (np.zeros((4, 2)), np.zeros((10, 3)), np.zeros((10, 3)), 4, "points: expected shape"),
    (np.zeros((4, 3)), np.zeros((10, 3, 1)), np.zeros((10, 3)), 4, "deformed: expected shape"),
    (np.zeros((4, 3)), np.zeros((10, 3)), np.zeros(30), 4, "rest: expected shape"),
    (np.full((4, 3), np.nan), np.zeros((10, 3)), np.zeros((10, 3)), 4, "points: contains non-finite"),
    (np.zeros((4, 3)), np.full((10, 3), np.inf), np.zeros((10, 3)), 4, "deformed: contains non-finite"),
    (np.zeros((4, 3)), np.full((10, 3), 1e200), np.zeros((10, 3)), 4, "deformed: coordinates beyond 1e\\+06 m"),
    (np.zeros((4, 3)), np.zeros((10, 3)), np.zeros((10, 3)), 0, "neighbours must be an integer >= 1"),
    (np.zeros((4, 3)), np.zeros((10, 3)), np.zeros((10, 3)), 2.0, "neighbours must be an integer"),
    (np.zeros((4, 3)), np.zeros((10, 3)), np.zeros((10, 3)), 11, "at most the 10 vertices, got 11"),
])
def test_bad_material_input_is_refused(points, deformed, rest, neighbours, match):
    with pytest.raises(BadInput, match=match):
        material_coordinates(points, deformed, rest, neighbours=neighbours)


@pytest.mark.parametrize("material, match", [
    (np.zeros((5, 3)), "expected shape"),
    (np.zeros((5, 2, 2)), "expected shape"),
    (np.zeros((0, 2, 3)), "no frames"),
    (np.full((5, 2, 3), np.nan), "non-finite"),
])
def test_bad_drift_input_is_refused(material, match):
    with pytest.raises(BadInput, match=match):
        drift(material)
