"""Farthest-point sampling against the reference in cloud_ops, ball query against brute force, and
the levels of a hierarchy."""

import numpy as np
import pytest

from shapeservo.cloud_ops import farthest_point_indices
from shapeservo.errors import BadInput
from shapeservo.features.point_hierarchy import Level, ball_query, farthest_point_sample, hierarchy


def brute_ball_query(points: np.ndarray, centres: np.ndarray, radius: float, k: int) -> np.ndarray:
    rows = []
    for c in centres:
        d = np.linalg.norm(points - c, axis=1)
        order = np.argsort(d, kind="stable")
        inside = order[d[order] <= radius][:k]
        if len(inside) == 0:
            inside = order[:1]
        rows.append(np.concatenate([inside, np.full(k - len(inside), inside[0])]))
    return np.array(rows)


@pytest.mark.parametrize(("n", "count"), [(40, 1), (40, 7), (200, 64), (64, 64)])
def test_farthest_point_sample_equals_the_reference(n: int, count: int) -> None:
    rng = np.random.default_rng(n + count)
    for _ in range(3):
        points = rng.normal(size=(n, 3)) * [1.0, 0.5, 0.2]
        got = farthest_point_sample(points, count)
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, farthest_point_indices(points, count))


def test_farthest_point_sample_picks_the_first_of_equal_points_as_the_reference() -> None:
    rng = np.random.default_rng(1)
    distinct = rng.normal(size=(30, 3))
    points = np.concatenate([distinct, distinct[::-1], distinct[:5]])  # every point two or three times
    got = farthest_point_sample(points, 30)
    np.testing.assert_array_equal(got, farthest_point_indices(points, 30))
    assert np.all(got < 30)  # each the first copy
    assert len(np.unique(points[got], axis=0)) == 30


def test_farthest_point_sample_on_a_lattice_is_a_farthest_point_order() -> None:
    """Equal distances but for rounding: each pick is still a farthest point from those before."""
    axis = np.linspace(0.0, 1.0, 6)
    lattice = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    got = farthest_point_sample(lattice, 80)
    assert len(np.unique(got)) == 80
    nearest = np.linalg.norm(lattice - lattice[got[0]], axis=1)
    for i in got[1:]:
        assert nearest[i] == pytest.approx(nearest.max(), rel=1e-12)
        nearest = np.minimum(nearest, np.linalg.norm(lattice - lattice[i], axis=1))


@pytest.mark.parametrize(
    ("points", "count"),
    [
        (np.zeros((10, 2)), 3),  # wrong shape
        (np.array([[0.0, 0.0, np.nan]] * 5 + [[1.0, 0.0, 0.0]] * 5), 2),  # NaN
        (np.repeat(np.eye(3), 4, axis=0), 4),  # 12 points, 3 distinct
        (np.eye(3), 4),  # fewer points than count
        (np.eye(3), 0),
    ],
)
def test_farthest_point_sample_refuses_bad_input(points: np.ndarray, count: int) -> None:
    with pytest.raises(BadInput):
        farthest_point_sample(points, count)


@pytest.mark.parametrize(("p", "k", "radius"), [(60, 8, 0.4), (60, 8, 1e-3), (5, 8, 0.8), (60, 1, 0.5)])
def test_ball_query_equals_brute_force(p: int, k: int, radius: float) -> None:
    rng = np.random.default_rng(p + k)
    points = rng.uniform(-1, 1, size=(p, 3))
    centres = np.concatenate([points[:4], rng.uniform(-1, 1, size=(6, 3)), [[5.0, 5.0, 5.0]]])  # one far out
    got = ball_query(points, centres, radius, k)
    assert got.shape == (len(centres), k) and got.dtype == np.int64
    np.testing.assert_array_equal(got, brute_ball_query(points, centres, radius, k))


def test_ball_query_pads_with_the_nearest_point() -> None:
    points = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.5, 0, 0], [3.0, 0, 0]])
    got = ball_query(points, np.array([[0.04, 0, 0], [2.0, 0, 0]]), radius=0.2, k=4)
    np.testing.assert_array_equal(got, [[0, 1, 0, 0], [3, 3, 3, 3]])


@pytest.mark.parametrize(
    ("points", "centres", "radius", "k"),
    [
        (np.zeros((0, 3)), np.zeros((1, 3)), 0.1, 2),
        (np.zeros((4, 3)), np.full((1, 3), np.inf), 0.1, 2),
        (np.zeros((4, 3)), np.zeros((1, 2)), 0.1, 2),
        (np.zeros((4, 3)), np.zeros((1, 3)), 0.0, 2),
        (np.zeros((4, 3)), np.zeros((1, 3)), 0.1, 0),
    ],
)
def test_ball_query_refuses_bad_input(points, centres, radius, k) -> None:
    with pytest.raises(BadInput):
        ball_query(points, centres, radius, k)


def test_hierarchy_levels_index_the_previous_level() -> None:
    rng = np.random.default_rng(3)
    points = rng.uniform(-1, 1, size=(300, 3))
    counts, radii, k = (64, 16, 4), (0.3, 0.6, 1.2), 8
    levels = hierarchy(points, counts, radii, k)
    assert len(levels) == 3
    previous = points
    for level, count, radius in zip(levels, counts, radii):
        assert level.centres.shape == (count,) and level.neighbours.shape == (count, k)
        assert level.centres.dtype == np.int64 and level.neighbours.dtype == np.int64
        assert len(np.unique(level.centres)) == count
        assert level.centres.min() >= 0 and level.centres.max() < len(previous)
        np.testing.assert_array_equal(level.centres, np.sort(farthest_point_indices(previous, count)))
        np.testing.assert_array_equal(level.neighbours, brute_ball_query(previous, previous[level.centres], radius, k))
        previous = previous[level.centres]


@pytest.mark.parametrize(
    ("counts", "radii"),
    [((16, 16), (0.1, 0.2)), ((8, 16), (0.1, 0.2)), ((16, 8), (0.1,)), ((), ()), ((64,), (0.1,)),
     ((16, 8), (0.1, -0.2)), ((16, 8.5), (0.1, 0.2)), (16, 0.1)],
)
def test_hierarchy_refuses_bad_levels(counts, radii) -> None:
    points = np.random.default_rng(4).uniform(-1, 1, size=(40, 3))
    with pytest.raises(BadInput):
        hierarchy(points, counts, radii, k=4)


def test_hierarchy_refuses_bad_points() -> None:
    points = np.random.default_rng(5).uniform(-1, 1, size=(40, 3))
    points[3, 1] = np.nan
    with pytest.raises(BadInput):
        hierarchy(points, (8, 4), (0.2, 0.4), k=4)
    with pytest.raises(BadInput):
        hierarchy(points[:, :2], (8, 4), (0.2, 0.4), k=4)


def test_level_checks_its_shapes() -> None:
    level = Level([0, 2], [[0, 1], [2, 1]])
    assert level.centres.dtype == np.int64 and level.neighbours.shape == (2, 2)
    with pytest.raises(BadInput):
        Level([0, 2], [[0, 1]])
    with pytest.raises(BadInput):
        Level([[0, 2]], [[0, 1], [2, 1]])
