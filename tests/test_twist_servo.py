"""003 III-D's saturated proportional twist: known answers, the per-axis bound for any input
(hypothesis), the sign convention, typed errors; model "none"; and the loop stopping the robot on
estimates older than its limit."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shapeservo.control import saturate
from shapeservo.control.twist_servo import TwistServo, TwistServoConfig
from shapeservo.errors import BadInput, NotFitted, StagesMismatch
from shapeservo.loop import LoopConfig, run_episode
from shapeservo.models.no_model import NoModel
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.registry import CONTROLLERS, MODELS
from shapeservo.tasks import SuccessConfig
from shapeservo.types import ExplorationBatch
from tests.conftest import LinearPlant, PlaneCamera, PlantTask


def servo(s_goal, gain=1.0, max_speed=0.05):
    ctrl = TwistServo(TwistServoConfig(gain=gain, max_speed=max_speed))
    ctrl.reset(np.asarray(s_goal), np.asarray(s_goal), 0.0)
    return ctrl


def test_known_answer_saturates_each_axis_alone():
    d_ref = np.array([0.1, 0.4, 0.3])
    u = servo(d_ref, gain=2.0)(d_ref + [0.01, -0.2, 0.0], np.zeros(3), 0.0, None)
    np.testing.assert_allclose(u, [0.02, -0.05, 0.0], rtol=1e-12, atol=1e-15)
    # per axis: the saturated y does not slow x down, as control.saturate's uniform scaling would
    assert saturate(np.array([0.02, -0.4, 0.0]), 0.05)[0] == pytest.approx(0.0025)


finite = st.floats(allow_nan=False, allow_infinity=False)
positive = st.floats(min_value=0.0, exclude_min=True, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(m=st.integers(1, 8), data=st.data(), gain=positive, max_speed=positive)
def test_every_axis_stays_within_max_speed_and_points_along_the_error(m, data, gain, max_speed):
    s, s_goal = (data.draw(arrays(np.float64, m, elements=finite)) for _ in range(2))
    u = servo(s_goal, gain, max_speed)(s, np.zeros(m), 0.0, None)
    assert u.shape == (m,) and np.all(np.isfinite(u))
    assert np.all(np.abs(u) <= max_speed)
    with np.errstate(over="ignore"):
        error, rate = s - s_goal, gain * (s - s_goal)
    assert np.all(u * np.sign(error) >= 0)  # never against the error
    np.testing.assert_array_equal(np.abs(u)[np.abs(rate) >= max_speed], max_speed)  # saturated axes at the limit


def test_a_displacement_longer_than_its_reference_moves_the_tool_towards_the_human():
    """d points from the tool to the hands: moving the tool by u dt shortens d by u dt (hands
    still), so the error decays as exp(-gain t) once it is below the saturation."""
    d_ref = np.array([0.0, 0.0, 0.3])
    ctrl = servo(d_ref, gain=2.0)
    d = np.array([0.0, 0.0, 0.31])
    u = ctrl(d, np.zeros(3), 0.0, None)
    np.testing.assert_allclose(u, [0.0, 0.0, 0.02])  # along +d, towards the human
    dt = 1 / 7  # 003 III-D's control rate
    for k in range(70):
        d = d - ctrl(d, np.zeros(3), k * dt, None) * dt
    np.testing.assert_allclose(d - d_ref, [0.0, 0.0, 0.01 * (1 - 2.0 * dt) ** 70], atol=1e-15)


def test_the_model_is_ignored():
    class Refuses:
        def command(self, s, q, ds_wanted):
            raise AssertionError("twist-servo asked a model")

    ctrl = servo(np.zeros(3))
    d = np.array([0.01, 0.0, -0.03])
    np.testing.assert_array_equal(ctrl(d, np.zeros(3), 0.0, Refuses()), ctrl(d, np.zeros(3), 0.0, NoModel()))


def test_bad_input_and_calls_before_reset_raise_typed_errors():
    ctrl = TwistServo()
    with pytest.raises(NotFitted, match="reset"):
        ctrl(np.zeros(3), np.zeros(3), 0.0, None)
    with pytest.raises(BadInput, match="no components"):
        ctrl.reset(np.zeros(0), np.zeros(0), 0.0)
    with pytest.raises(BadInput, match="s0"):
        ctrl.reset(np.zeros(2), np.zeros(3), 0.0)
    with pytest.raises(BadInput, match="s_goal"):
        ctrl.reset(np.zeros(3), [0.0, np.inf, 0.0], 0.0)
    with pytest.raises(NotFitted):  # a rejected reset sets no goal
        ctrl(np.zeros(3), np.zeros(3), 0.0, None)
    ctrl.reset(np.zeros(3), np.zeros(3), 0.0)
    for s in ([np.nan, 0.0, 0.0], np.zeros(4), "abc"):
        with pytest.raises(BadInput, match="s"):
            ctrl(s, np.zeros(3), 0.0, None)
    for q in (np.zeros((3, 1)), [[1.0], [2.0, 3.0]]):
        with pytest.raises(BadInput, match="q"):
            ctrl(np.zeros(3), q, 0.0, None)
    with pytest.raises(StagesMismatch, match="feature has 3, the robot's command 6"):
        ctrl(np.zeros(3), np.zeros(6), 0.0, None)


@pytest.mark.parametrize("bad", [{"gain": 0.0}, {"gain": float("inf")}, {"max_speed": -0.05},
                                 {"max_speed": float("nan")}, {"max_speed": "fast"}])
def test_config_checks_its_fields(bad):
    with pytest.raises(BadInput, match=next(iter(bad))):
        TwistServoConfig(**bad)


def test_no_model_checks_its_input_and_has_no_command():
    model = NoModel()
    model.fit(ExplorationBatch(s=np.zeros((3, 2)), q=np.ones((3, 4))))
    model.observe(np.zeros(2), np.zeros(4), np.zeros(2), np.zeros(4))
    with pytest.raises(BadInput, match="ExplorationBatch"):
        model.fit((np.zeros((2, 2)), np.zeros((2, 4))))
    for args, name in (((np.zeros(2), np.zeros(4), np.zeros(3), np.zeros(4)), "ds"),
                       ((np.zeros(2), np.zeros(4), np.zeros(2), np.full(4, np.nan)), "du"),
                       ((np.zeros((2, 2)), np.zeros(4), np.zeros(2), np.zeros(4)), "s")):
        with pytest.raises(BadInput, match=name):
            model.observe(*args)
    with pytest.raises(StagesMismatch, match="no deformation model.*twist-servo"):
        model.command(np.zeros(2), np.zeros(4), np.zeros(2))


def test_both_are_registered_citing_003():
    assert CONTROLLERS.factory("twist-servo") is TwistServo and MODELS.factory("none") is NoModel
    assert "003 III-D" in CONTROLLERS.summary("twist-servo") and "003 III-D" in MODELS.summary("none")


class Displacement:
    """s = the plant's first two ground-truth vertices, stacked (6,): one feature per robot axis."""

    dim, point_dim, unit = 6, 3, "m"

    def reset(self, info):
        pass

    def fit(self, percepts):
        pass

    def __call__(self, percept):
        return np.asarray(percept.gt_vertices)[:2].ravel()


class LateClock:
    """The plant's clock ``lag`` s behind: a camera stamping with it delivers frames that old."""

    def __init__(self, plant, lag):
        self.plant, self.lag = plant, lag

    @property
    def time(self):
        return self.plant.time - self.lag


@pytest.mark.parametrize("lag, stale", [(0.05, False), (0.3, True)])
def test_the_loop_stops_the_robot_on_estimates_older_than_its_limit(lag, stale):
    """003 at 7 Hz with a 1.5-period limit (0.214 s): frames 0.05 s old servo (0.19 s old by the end
    of their tick), 0.3 s old (within the frame gate's 0.5 s) never move the robot; each such tick
    holds, stops and is an event."""
    rng = np.random.default_rng(7)
    plant = LinearPlant(rng.normal(size=(24, 6)) * 0.5, np.zeros(6))
    task = PlantTask(plant, rng.uniform(-0.05, 0.05, size=6), PlaneCamera(clock=LateClock(plant, lag)),
                     SuccessConfig(tolerance=1e-3, hold_s=0.5, max_time_s=2.0))
    cfg = LoopConfig(rate_hz=7.0, explore_samples=0, max_frame_age_s=0.5, max_feature_jump_m=None, min_time_s=2.0,
                     max_estimate_age_periods=1.5)
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01)), Displacement(),
                      NoModel(), TwistServo(), cfg)
    events = [text for _, text in log.events if text.startswith("safety: stale_estimate")]
    assert len(log.t) == 14 and not np.isnan(log.s).any()  # every frame passed the gate
    if stale:
        assert len(events) == len(log.t) == plant.stops - 1  # one stop per tick, one at the end
        assert all(f"is {lag:.6g} s old" in text for text in events)
        assert np.all(log.u == 0) and np.all(plant.q == 0)
    else:
        assert events == [] and plant.stops == 1
        assert np.abs(log.u).max() == pytest.approx(0.05) and np.abs(plant.q).max() > 0.01


class FirstVertex(Displacement):
    """s = the plant's first ground-truth vertex (3,): half the robot's 6 axes."""

    dim = 3

    def __call__(self, percept):
        return np.asarray(percept.gt_vertices)[0]


def test_the_loop_ends_at_once_an_episode_whose_feature_and_command_lengths_differ():
    """A 3-D displacement against a 6-D command: the first tick's StagesMismatch is the episode's
    failure, not a run of zero commands until the time is up."""
    rng = np.random.default_rng(7)
    plant = LinearPlant(rng.normal(size=(24, 6)) * 0.5, np.zeros(6))
    task = PlantTask(plant, rng.uniform(-0.05, 0.05, size=6), PlaneCamera(clock=LateClock(plant, 0.0)),
                     SuccessConfig(tolerance=1e-3, hold_s=0.5, max_time_s=2.0))
    cfg = LoopConfig(rate_hz=7.0, explore_samples=0, max_feature_jump_m=None, min_time_s=2.0)
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01)), FirstVertex(),
                      NoModel(), TwistServo(), cfg)
    assert log.failure_reason.startswith("servo/control") and "StagesMismatch" in log.failure_reason
    assert "feature has 3, the robot's command 6" in log.failure_reason
    assert len(log.t) <= 1 and np.all(log.u == 0) and np.all(plant.q == 0) and plant.stops >= 1


@pytest.mark.parametrize("periods", [0.0, -1.5, float("nan"), float("inf")])
def test_the_loops_estimate_age_limit_must_be_positive_or_none(periods):
    assert LoopConfig(max_estimate_age_periods=None).max_estimate_age_periods is None
    with pytest.raises(BadInput, match="max_estimate_age_periods"):
        LoopConfig(max_estimate_age_periods=periods)
