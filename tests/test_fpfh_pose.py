"""fpfh-pca's pose block: the histogram part cannot see a rigid motion, the pose moments (centroid
and covariance) read it, each block scaled so that its spread over the fit's clouds equals the PCA
scores'."""

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.features.fpfh_pca import FpfhPcaConfig, FpfhPcaFeature, pose_moments
from tests.test_fpfh_pca import bent_sheet, percept_of


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_pose_moments_of_a_known_cloud():
    points = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 2.0, 0], [0, -2.0, 0]]) + [0.5, 0.0, 1.0]
    np.testing.assert_allclose(pose_moments(points), [0.5, 0, 1.0, 0.5, 0, 0, 2.0, 0, 0], atol=1e-12)


def test_a_rigid_motion_changes_only_the_pose_block_and_each_block_matches_the_scores_spread():
    rng = np.random.default_rng(4)
    feature = FpfhPcaFeature(FpfhPcaConfig(components=3))
    assert feature.dim == 12
    fit = []
    for b in np.linspace(-2.0, 2.0, 10):
        sheet = bent_sheet(b, rng)
        R = _rotation_z(rng.uniform(-0.3, 0.3))
        fit.append(percept_of((sheet - [0, 0, 0.8]) @ R.T + [0, 0, 0.8] + rng.uniform(-0.02, 0.02, 3)))
    feature.fit(fit)
    scores = np.stack([feature(p) for p in fit])
    pca_rms = np.sqrt(np.mean(scores[:, :3] ** 2))
    for block in (slice(3, 6), slice(6, 12)):
        part = scores[:, block]
        assert np.sqrt(np.mean((part - part.mean(axis=0)) ** 2)) == pytest.approx(pca_rms, rel=1e-9)
    sheet = bent_sheet(1.0, rng)
    move = np.array([0.01, -0.02, 0.005])
    a, b = feature(percept_of(sheet)), feature(percept_of(sheet + move, camera_position=move))
    np.testing.assert_allclose(b[:3], a[:3], atol=1e-9)  # the histogram cannot see a translation
    np.testing.assert_allclose(b[3:6] - a[3:6], feature._pose_scale[:3] * move, rtol=1e-9)
    np.testing.assert_allclose(b[6:], a[6:], atol=1e-12)  # nor the covariance
    centre = np.array([0.0, 0.0, 0.8])
    turned = feature(percept_of((sheet - centre) @ _rotation_z(0.2).T + centre))
    np.testing.assert_allclose(turned[:3], a[:3], atol=1e-6)  # the histogram cannot see a turn (1e-6: binning)
    assert np.linalg.norm(turned[6:] - a[6:]) > 0.1 * pca_rms  # the covariance does


def test_a_fit_whose_clouds_never_move_has_no_pose_scale():
    rng = np.random.default_rng(5)
    clouds = [bent_sheet(b, rng) for b in np.linspace(-2, 2, 6)]
    sheets = [percept_of(c - c.mean(axis=0)) for c in clouds]
    with pytest.raises(BadInput, match="never move"):
        FpfhPcaFeature(FpfhPcaConfig(components=3)).fit(sheets)
    FpfhPcaFeature(FpfhPcaConfig(components=3, pose=False)).fit(sheets)  # 000's feature does not need it
