"""The real loop on an analytic plant: convergence, bad frames -> zero commands, limits, seeds."""

import numpy as np

from shapeservo.control.gain_servo import GainServo
from shapeservo.loop import LoopConfig, run_episode
from shapeservo.models.broyden import BroydenJacobian
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from tests.conftest import LinearPlant, PlaneCamera, PlantTask


class VertexFeature:
    """s = the plant's ground-truth vertices, stacked (an oracle for loop tests)."""

    dim = 24

    def fit(self, percepts):
        pass

    def __call__(self, percept):
        return np.asarray(percept.gt_vertices).ravel()


def episode(bad=lambda i: False, seed=0):
    rng = np.random.default_rng(7)
    plant = LinearPlant(rng.normal(size=(24, 6)) * 0.5, np.zeros(6))
    task = PlantTask(plant, rng.uniform(-0.05, 0.05, size=6), PlaneCamera(bad))
    perception = DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01))
    cfg = LoopConfig(explore_samples=12, explore_settle_s=0.1, return_settle_s=0.1, min_time_s=10.0, seed=seed)
    return run_episode(task, perception, VertexFeature(), BroydenJacobian(), GainServo(), cfg), plant


def test_loop_converges_on_an_analytic_plant():
    log, _ = episode()
    assert log.failure_reason is None
    assert log.gt_error[-1] < 1e-4
    assert np.all(np.abs(log.u) <= 0.05 + 1e-12)


def test_bad_frames_give_zero_commands_and_no_nan():
    log, plant = episode(bad=lambda i: i % 4 == 3)
    bad = np.isnan(log.s).any(axis=1)
    assert bad.sum() >= 5
    np.testing.assert_array_equal(log.u[bad], 0.0)
    assert np.all(np.isfinite(log.u)) and all(np.all(np.isfinite(u)) for u in plant.sent)
    assert log.failure_reason is None and log.gt_error[-1] < 1e-3


def test_a_camera_that_never_works_ends_as_bad_frames():
    log, plant = episode(bad=lambda i: i > 13)  # exploration done, then only bad frames
    assert log.failure_reason is not None
    assert all(np.all(np.isfinite(u)) for u in plant.sent)


def test_same_seed_same_run():
    a, _ = episode(seed=3)
    b, _ = episode(seed=3)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.gt_error, b.gt_error)


def test_a_diverging_simulation_is_a_recorded_failure():
    from shapeservo.errors import SimulationDiverged

    rng = np.random.default_rng(7)
    plant = LinearPlant(rng.normal(size=(24, 6)) * 0.5, np.zeros(6))
    original = plant.apply

    def apply(u, dt):
        if plant.time > 12.0:  # after the exploration, during the servo
            raise SimulationDiverged("test: blew up")
        original(u, dt)

    plant.apply = apply
    task = PlantTask(plant, rng.uniform(-0.05, 0.05, size=6), PlaneCamera())
    cfg = LoopConfig(explore_samples=12, explore_settle_s=0.1, return_settle_s=0.1, min_time_s=30.0)
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01)), VertexFeature(),
                      BroydenJacobian(), GainServo(), cfg)
    assert log.failure_reason == "diverged"
    assert any("blew up" in text for _, text in log.events)
    assert len(log.t) > 10 and np.all(np.isfinite(log.u))
