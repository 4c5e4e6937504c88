"""The roughness measure of benchmarks/fpfh_basin.py on series whose answer is known."""

import numpy as np

from tests.conftest import benchmark_module

basin_script = benchmark_module("fpfh_basin")


def cubic_series(steps: int = 21, dim: int = 5) -> np.ndarray:
    """(steps, dim): a cubic in the step index per component, seeded coefficients."""
    k = np.arange(steps)[:, None]
    c = np.random.default_rng(3).normal(size=(4, dim))
    return c[0] + c[1] * k + c[2] * k**2 + c[3] * k**3


def test_a_cubic_path_has_no_noise_and_its_signal_is_the_chord():
    values = cubic_series()
    r = basin_script.roughness(list(values))
    assert r["noise"] < 1e-9 * np.abs(values).max()
    assert np.isclose(r["signal"], np.linalg.norm(values[-1] - values[0]))


def test_noise_outside_the_cubics_is_measured_as_its_rms_norm():
    values = cubic_series()
    design = np.vander(np.arange(len(values)), 4)
    raw = np.random.default_rng(4).normal(scale=0.3, size=values.shape)
    residual = raw - design @ np.linalg.lstsq(design, raw, rcond=None)[0]  # no cubic left in it
    r = basin_script.roughness(list(values + residual))
    expected = np.sqrt(np.mean(np.sum(residual**2, axis=1)))
    assert np.isclose(r["noise"], expected, rtol=1e-9)
    assert np.isclose(r["snr"], r["signal"] / expected)
    assert np.isclose(r["signal"], np.linalg.norm(values[-1] + residual[-1] - values[0] - residual[0]))
