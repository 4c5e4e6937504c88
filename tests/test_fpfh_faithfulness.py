"""The definitions behind benchmarks/fpfh_faithfulness.py, on constructed shapes whose answers are known."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tests.conftest import benchmark_module

faithfulness_script = benchmark_module("fpfh_faithfulness")
Shape = faithfulness_script.Shape


def grid(bend: float) -> np.ndarray:
    """(35, 3) a 7 x 5 vertex grid bent to z = bend x^2."""
    x, y = np.meshgrid(np.linspace(-0.1, 0.1, 7), np.linspace(-0.05, 0.05, 5))
    return np.stack([x.ravel(), y.ravel(), bend * x.ravel() ** 2], axis=1)


def test_aligned_error_is_zero_for_a_rigid_motion_and_the_bend_for_a_bent_copy(rng):
    a = grid(1.0)
    moved = a @ Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix().T + [0.1, -0.2, 0.05]
    assert faithfulness_script.aligned_error(moved, a) < 1e-9
    bent = grid(2.0)
    assert 0 < faithfulness_script.aligned_error(bent, a) <= faithfulness_script.mean_vertex_error(bent, a) + 1e-12


def test_a_feature_that_is_the_vertices_is_fully_faithful_and_its_lines_fall():
    """s = the vertices, stacked (K = all of them, no pose block): the feature distance orders
    pairs as the mean vertex distance does for bends of one grid (both grow with |bend_i - bend_j|,
    every pair a different one),
    and along a line of growing bends towards the last the error falls at every step."""
    shapes = [Shape(grid(b).ravel(), grid(b)) for b in (0.0, 1.0, 3.0, 7.0, 15.0)]
    line = [Shape(grid(b).ravel(), grid(b)) for b in np.linspace(0.0, 2.0, 7)]
    out = faithfulness_script.faithfulness(shapes, [line, line[::-1]], components=105)
    assert out["spearman_full"] == pytest.approx(1.0)
    assert out["spearman_histogram"] == pytest.approx(1.0)
    assert "spearman_pose" not in out
    assert (out["monotone_lines"], out["lines"], out["pairs"]) == (2, 2, 10)


def test_the_pose_block_is_scored_apart_and_a_barrier_on_the_line_is_seen():
    """The first K = 1 component is noise, the pose block the vertices: the pose block's
    correlation is 1; a line whose PCA part rises once before the goal (the whole feature's error
    with it) is not monotone, where its falling pose block is."""
    rng = np.random.default_rng(5)
    bends = (0.0, 1.0, 3.0, 7.0, 15.0, 31.0)  # every pair a different |bend_i - bend_j|: no ties
    shapes = [Shape(np.concatenate([rng.normal(size=1), grid(b).ravel()]), grid(b)) for b in bends]
    histogram = [4.0, 3.0, 3.5, 1.0, 0.0]  # the PCA part's distance to the last point: a rise at the third
    pose = [4.0, 3.0, 2.9, 1.0, 0.0]  # the pose block's: falling, but too little to hide the rise
    line = [Shape(np.array([h, p]), grid(0.0)) for h, p in zip(histogram, pose)]
    out = faithfulness_script.faithfulness(shapes, [line], components=1)
    assert out["spearman_pose"] == pytest.approx(1.0)
    assert (out["monotone_lines"], out["monotone_lines_histogram"], out["monotone_lines_pose"]) == (0, 0, 1)
    np.testing.assert_allclose(out["line_errors"][0], np.hypot(histogram, pose))
