"""fpfh-pca's centroid block: the histogram part cannot see a rigid translation, the centroid part
reads it, scaled so that its spread over the fit's clouds equals the PCA scores'."""

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.features.fpfh_pca import FpfhPcaConfig, FpfhPcaFeature
from tests.test_fpfh_pca import bent_sheet, percept_of


def test_a_translated_cloud_changes_only_the_centroid_block_by_the_scaled_translation():
    rng = np.random.default_rng(4)
    feature = FpfhPcaFeature(FpfhPcaConfig(components=3))
    assert feature.dim == 6
    shifts = rng.uniform(-0.02, 0.02, (8, 3))
    fit = [percept_of(bent_sheet(b, rng) + d) for b, d in zip(np.linspace(-2.0, 2.0, 8), shifts)]
    feature.fit(fit)
    scores = np.stack([feature(p) for p in fit])
    pca_rms = np.sqrt(np.mean(scores[:, :3] ** 2))
    centre_rms = np.sqrt(np.mean((scores[:, 3:] - scores[:, 3:].mean(axis=0)) ** 2))
    assert centre_rms == pytest.approx(pca_rms, rel=1e-9)  # the two blocks' spreads match on the fit
    sheet = bent_sheet(1.0, rng)
    move = np.array([0.01, -0.02, 0.005])
    a, b = feature(percept_of(sheet)), feature(percept_of(sheet + move, camera_position=move))
    np.testing.assert_allclose(b[:3], a[:3], atol=1e-9)  # the histogram cannot see it
    np.testing.assert_allclose(b[3:] - a[3:], feature._centre_scale * move, rtol=1e-9)


def test_a_fit_whose_clouds_never_move_has_no_centroid_scale():
    rng = np.random.default_rng(5)
    clouds = [bent_sheet(b, rng) for b in np.linspace(-2, 2, 6)]
    sheets = [percept_of(c - c.mean(axis=0)) for c in clouds]
    with pytest.raises(BadInput, match="never move"):
        FpfhPcaFeature(FpfhPcaConfig(components=3)).fit(sheets)
    FpfhPcaFeature(FpfhPcaConfig(components=3, centroid=False)).fit(sheets)  # 000's feature does not need it
