"""cloud_ops: farthest-point sampling's known answers, and bad clouds and counts refused as BadInput."""

import numpy as np
import pytest

from shapeservo.cloud_ops import checked_points, farthest_point_indices, farthest_point_subset
from shapeservo.errors import BadInput
from shapeservo.types import as_array

LINE = np.column_stack([np.arange(11.0), np.zeros(11), np.zeros(11)])  # x = 0, 1, .., 10 m


def reference_indices(points: np.ndarray, count: int) -> np.ndarray:
    """farthest_point_indices as it was before its inputs were checked, for valid input."""
    first = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    chosen, nearest = [first], np.linalg.norm(points - points[first], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(nearest)))
        nearest = np.minimum(nearest, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def test_farthest_point_sampling_of_a_line_takes_its_ends_then_its_middle():
    # both ends are 5 m from the centroid: the first of them, then the other end, then the middle
    np.testing.assert_array_equal(farthest_point_indices(LINE, 3), [0, 10, 5])
    np.testing.assert_array_equal(farthest_point_indices(LINE.tolist(), 3), [0, 10, 5])  # a list reads alike
    np.testing.assert_array_equal(farthest_point_subset(LINE, 3), LINE[[0, 5, 10]])  # Open3D: in index order


def test_valid_clouds_give_the_same_choice_as_before(rng):
    points = rng.normal(size=(500, 3))
    for count in (1, 2, 37):
        np.testing.assert_array_equal(farthest_point_indices(points, count), reference_indices(points, count))
        chosen = farthest_point_subset(points, count)
        np.testing.assert_array_equal(chosen, points[np.sort(reference_indices(points, count))])


def test_bool_points_read_as_zeros_and_ones_as_in_as_array(rng):
    points = rng.random((40, 3)) > 0.5
    np.testing.assert_array_equal(checked_points(points, "test"), as_array("test", points, (None, 3)))
    np.testing.assert_array_equal(farthest_point_indices(points, 4), farthest_point_indices(points.astype(float), 4))


@pytest.mark.parametrize(("points", "message"), [
    (np.zeros((0, 3)), "0 points, need at least 2"),
    (np.zeros(3), r"shape \(N, 3\), got \(3,\)"),
    (np.zeros((5, 2)), r"shape \(N, 3\), got \(5, 2\)"),
    (None, r"shape \(N, 3\), got \(\)"),
    ("abc", "cannot be read as a float array"),
    ([[0.0, 1.0, 2.0], [3.0, 4.0]], "cannot be read as a float array"),  # ragged
    (np.full((5, 3), np.nan), "finite"),
    (np.array([[0.0, 0.0, 0.0], [2e6, 0.0, 0.0]]), "within 1e\\+06 m"),
    (LINE + 1j, "complex values"),
])
def test_farthest_point_sampling_refuses_bad_clouds(points, message):
    for sample in (farthest_point_indices, farthest_point_subset):
        with pytest.raises(BadInput, match=f"{sample.__name__}: .*{message}"):
            sample(points, 2)


@pytest.mark.parametrize("count", [0, -3, 2.5, True, "2", None, np.nan])
def test_farthest_point_sampling_refuses_a_count_that_is_not_a_positive_integer(count):
    for sample in (farthest_point_indices, farthest_point_subset):
        with pytest.raises(BadInput, match=f"{sample.__name__}: count must be an integer >= 1"):
            sample(LINE, count)


def test_farthest_point_sampling_refuses_too_few_points_or_distinct_points():
    for sample in (farthest_point_indices, farthest_point_subset):
        with pytest.raises(BadInput, match=f"{sample.__name__}: 11 points, need at least 12"):
            sample(LINE, 12)
        with pytest.raises(BadInput, match=f"{sample.__name__}: fewer than 2 distinct points"):
            sample(np.zeros((10, 3)), 2)
    np.testing.assert_array_equal(farthest_point_indices(LINE, np.int64(2)), [0, 10])  # numpy integers count


@pytest.mark.parametrize("points", [np.eye(3) + 1j, [[1 + 2j, 0, 0]], np.eye(3).astype(np.complex64)])
def test_checked_points_refuses_complex_input_instead_of_dropping_the_imaginary_part(points):
    with pytest.raises(BadInput, match="voxel grid: points cannot be read as a float array \\(complex values\\)"):
        checked_points(points, "voxel grid")


def test_checked_points_returns_float64_input_as_it_is():
    assert checked_points(LINE, "test") is LINE  # no copy on the hot path
    assert checked_points(LINE.astype(np.float32), "test").dtype == np.float64
