"""The definitions behind benchmarks/fpfh_faithfulness.py, on constructed shapes whose answers are known."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shapeservo.features.fpfh_pca import pose_moments
from tests.conftest import benchmark_module

faithfulness_script = benchmark_module("fpfh_faithfulness")
BENDS = (0.0, 1.0, 3.0, 7.0, 15.0, 31.0)  # every pair a different |bend_i - bend_j|: no ties


def grid(bend: float) -> np.ndarray:
    """(35, 3) a 7 x 5 vertex grid bent to z = bend x^2."""
    x, y = np.meshgrid(np.linspace(-0.1, 0.1, 7), np.linspace(-0.05, 0.05, 5))
    return np.stack([x.ravel(), y.ravel(), bend * x.ravel() ** 2], axis=1)


def shape(s: np.ndarray, vertices: np.ndarray, cloud: np.ndarray | None = None):
    """A Shape whose visible cloud is ``cloud`` (default: all the vertices, nothing hidden)."""
    return faithfulness_script.Shape(s, vertices, pose_moments(vertices if cloud is None else cloud))


def moved(points: np.ndarray, rotvec: tuple[float, float, float], shift: tuple[float, float, float]) -> np.ndarray:
    return points @ Rotation.from_rotvec(rotvec).as_matrix().T + shift


def test_aligned_rms_is_zero_for_a_rigid_motion_and_the_spread_of_the_bend_for_a_bent_copy():
    a = grid(1.0)
    assert faithfulness_script.aligned_rms(moved(a, (0.3, -0.2, 0.5), (0.1, -0.2, 0.05)), a) < 1e-9
    # grid(2) - grid(1) is x^2 along z; the best alignment (by symmetry a shift along z) leaves its spread
    x2 = a[:, 0] ** 2
    assert faithfulness_script.aligned_rms(grid(2.0), a) == pytest.approx(np.std(x2), rel=1e-9)
    assert faithfulness_script.aligned_rms(1.1 * a, a) > 1e-3  # a scaled copy is not a rigid motion


def test_a_feature_that_is_the_vertices_is_fully_faithful_and_its_lines_fall():
    """s = the vertices, stacked (K = all of them, no pose block): the feature distance orders
    pairs as the mean vertex distance does for bends of one grid (both grow with |bend_i - bend_j|),
    and along a line of growing bends towards the last the error falls at every step."""
    shapes = [shape(grid(b).ravel(), grid(b)) for b in BENDS[:5]]
    line = [shape(grid(b).ravel(), grid(b)) for b in np.linspace(0.0, 2.0, 7)]
    out = faithfulness_script.faithfulness(shapes, [line, line[::-1]], components=105)
    assert out["spearman_full"] == pytest.approx(1.0)
    assert out["spearman_histogram"] == pytest.approx(1.0)
    assert "spearman_pose" not in out and "monotone_lines_pose" not in out and "pose" not in out["distances"]
    assert (out["monotone_lines"], out["monotone_lines_histogram"], out["lines"], out["pairs"]) == (2, 2, 2, 10)


def test_the_histogram_is_scored_against_the_shape_after_its_rigid_motion():
    """s = the bend alone (blind to rigid motion, as the extended FPFH), each grid moved rigidly
    by far more than it bends: the histogram ranks the aligned distances exactly, while the
    whole feature, against the unaligned mean vertex distance, does not."""
    motions = [((0.0, 0.0, 0.4 * k), (0.3 * (-1) ** k, 0.05 * k, 0.0)) for k in range(len(BENDS))]
    shapes = [shape(np.array([b]), moved(grid(0.01 * b), *m)) for b, m in zip(BENDS, motions)]
    out = faithfulness_script.faithfulness(shapes, [], components=1)
    assert out["spearman_histogram"] == pytest.approx(1.0)
    assert out["spearman_full"] < 0.5
    assert out["lines"] == 0 and out["monotone_lines"] == 0


def test_the_pose_block_is_scored_apart_and_a_barrier_on_the_line_is_seen():
    """The first K = 1 component is a constant, the pose block the vertices: the pose block's
    correlation is 1 and the PCA part's undefined (None, not NaN); a line whose PCA part rises once
    before the goal (the whole feature's error with it) is not monotone, where its falling pose
    block is; a flat step is a barrier too."""
    shapes = [shape(np.concatenate([[1.0], grid(b).ravel()]), grid(b)) for b in BENDS]
    histogram = [4.0, 3.0, 3.5, 1.0, 0.0]  # the PCA part's distance to the last point: a rise at the third
    pose = [4.0, 3.0, 2.9, 1.0, 0.0]  # the pose block's: falling, but too little to hide the rise
    line = [shape(np.array([h, p]), grid(0.0)) for h, p in zip(histogram, pose)]
    flat = [shape(np.array([0.0, e]), grid(0.0)) for e in (3.0, 2.0, 2.0, 1.0, 0.0)]
    out = faithfulness_script.faithfulness(shapes, [line, flat], components=1)
    assert out["spearman_pose"] == pytest.approx(1.0) and out["spearman_full"] == pytest.approx(1.0)
    assert out["spearman_histogram"] is None
    assert (out["monotone_lines"], out["monotone_lines_histogram"], out["monotone_lines_pose"]) == (0, 0, 1)
    np.testing.assert_allclose(out["line_errors"][""][0], np.hypot(histogram, pose))
    np.testing.assert_allclose(out["line_errors"]["_histogram"][0], histogram)


def test_the_figure_is_written_for_measured_runs_and_not_for_failed_ones_alone(tmp_path):
    """A PNG beside a failed run (its reason only, which the figure passes over); no file when
    every run failed."""
    shapes = [shape(grid(b).ravel(), grid(b)) for b in BENDS[:4]]
    measured = faithfulness_script.faithfulness(shapes, [], components=105)
    path = tmp_path / "faithfulness.png"
    faithfulness_script.figure({"a": measured, "b": {"failure": "BadInput: no shapes"}}, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    empty = tmp_path / "none.png"
    faithfulness_script.figure({"b": {"failure": "BadInput: no shapes"}}, empty)
    assert not empty.exists()


def test_a_barrier_in_the_visible_clouds_moments_that_the_vertices_do_not_have_is_told_apart():
    """A grid bending along a line towards its last bend: all its vertices' centroid and covariance
    come nearer the last point's at every step. The camera sees the whole grid but at the third
    point, where it sees only the half x < 0: that cloud's centroid jumps 5 cm off and back, a
    barrier in the cloud's moments (centroid and covariance) that the vertices' moments do not have."""
    bends = np.linspace(0.0, 2.0, 5)
    clouds = [grid(b) if k != 2 else grid(b)[grid(b)[:, 0] < 0] for k, b in enumerate(bends)]
    line = [shape(np.array([1.0 - k]), grid(b), cloud) for k, (b, cloud) in enumerate(zip(bends, clouds))]
    out = faithfulness_script.faithfulness([line[0], line[2], line[4]], [line], components=1)
    assert out["monotone_lines_centroid_vertices"] == 1 and out["monotone_lines_covariance_vertices"] == 1
    assert out["monotone_lines_centroid_cloud"] == 0 and out["monotone_lines_covariance_cloud"] == 0
    assert out["monotone_lines"] == 1  # the feature itself (one falling score) has no barrier
    half = clouds[2].mean(axis=0) - grid(2.0).mean(axis=0)
    assert out["line_errors"]["_centroid_cloud"][0][2] == pytest.approx(np.linalg.norm(half))
