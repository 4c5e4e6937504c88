"""The real loop on an analytic plant: convergence, success that means the end, aligned rows, bad
and stale frames, setup faults, resets, the last line of defence, seeds."""

from types import SimpleNamespace

import numpy as np
import pytest

from shapeservo.control.gain_servo import GainServo
from shapeservo.control.ppc import PpcConfig, PrescribedPerformance
from shapeservo.errors import BadInput, SimulationDiverged
from shapeservo.loop import FrameGate, LoopConfig, MotionSum, SuccessTracker, run_episode
from shapeservo.metrics import episode_metrics, feature_error_name
from shapeservo.models.broyden import BroydenJacobian
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.tasks import SuccessConfig
from shapeservo.types import CommandSpace, ExplorationBatch, ObjectInfo
from tests.conftest import LinearPlant, PlaneCamera, PlantTask, plane_frame

EXPLORE = 12  # exploration samples; with settle and return holds of 0.1 s each the servo starts at 3.9 s


class VertexFeature:
    """s = the plant's ground-truth vertices, stacked (an oracle for loop tests)."""

    dim, point_dim, unit = 24, 3, "m"

    def __init__(self):
        self.resets = []

    def reset(self, info):
        self.resets.append(info)

    def fit(self, percepts):
        pass

    def __call__(self, percept):
        return np.asarray(percept.gt_vertices).ravel()


def make_task(bad=lambda i: False, success=None):
    rng = np.random.default_rng(7)
    plant = LinearPlant(rng.normal(size=(24, 6)) * 0.5, np.zeros(6))
    return PlantTask(plant, rng.uniform(-0.05, 0.05, size=6), PlaneCamera(bad), success), plant


def run(task, seed=0, feature=None, controller=None, **loop):
    perception = DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01))
    cfg = LoopConfig(**{"explore_samples": EXPLORE, "explore_settle_s": 0.1, "return_settle_s": 0.1,
                        "min_time_s": 10.0, "seed": seed, **loop})
    return run_episode(task, perception, feature or VertexFeature(), BroydenJacobian(), controller or GainServo(),
                       cfg)


def episode(bad=lambda i: False, seed=0, **loop):
    task, plant = make_task(bad)
    return run(task, seed, **loop), plant


def test_loop_converges_on_an_analytic_plant():
    log, plant = episode()
    assert log.failure_reason is None
    assert log.gt_error[-1] < 1e-4
    assert np.all(np.abs(log.u) <= 0.05 + 1e-12)
    assert plant.stops >= 1  # the robot is stopped at the end of every episode


def test_success_is_not_latched_and_uses_the_last_stretch():
    tracker = SuccessTracker(tolerance=1.0, hold_s=2.0)
    for t, e in [(0.0, 0.5), (1.0, 0.5), (2.0, 0.5), (3.0, 5.0), (4.0, 0.5)]:
        tracker.update(t, e)
        if t == 2.0:
            assert tracker.success_time == 0.0
    assert tracker.success_time is None  # it left tolerance after holding: no success any more
    tracker.update(6.0, 0.5)
    assert tracker.success_time == 4.0  # the start of the last stretch


def test_success_hold_survives_float_rounding():
    tracker = SuccessTracker(tolerance=1.0, hold_s=2.0)
    tracker.update(0.3, 0.1)
    tracker.update(2.3, 0.1)  # 2.3 - 0.3 = 1.9999999999999998
    assert tracker.success_time == 0.3


class DriftAway:
    """A controller that servos well, then drives away from the goal once it has converged."""

    def __init__(self, after_s):
        self.inner, self.after_s = GainServo(), after_s

    def reset(self, s0, s_goal, t0):
        self.inner.reset(s0, s_goal, t0)

    def __call__(self, s, q, t, model):
        return np.full(len(q), 0.05) if t > self.after_s else self.inner(s, q, t, model)


def test_an_error_that_leaves_tolerance_after_holding_is_a_failure():
    task, _ = make_task(success=SuccessConfig(tolerance=1e-3, hold_s=0.5, max_time_s=15.0))
    log = run(task, controller=DriftAway(after_s=8.0), min_time_s=14.0)
    assert np.any(log.gt_error[log.t < 8.0] < 1e-3)  # it did hold inside tolerance
    assert log.gt_error[-1] > 1e-3
    assert log.failure_reason == "timeout" and log.info["success_time_s"] is None


def test_rows_are_aligned_in_time():
    log, plant = episode()
    # the first row is the state at servo start, before any command: its error is the start error
    start = np.mean(np.linalg.norm(plant.vertices(np.zeros(6)) - make_task()[0].goal.vertices, axis=1))
    assert log.gt_error[0] == pytest.approx(start, rel=1e-9)
    assert log.t[0] == 0.0
    # each row's q plus its command over one tick is the next row's q (command sent from that state)
    np.testing.assert_allclose(log.q[1:], log.q[:-1] + log.u[:-1] * 0.1, atol=1e-12)
    # success_time is the first tick whose ground truth is inside tolerance, to the end
    inside = log.gt_error < 1e-3
    first = np.flatnonzero(~inside)[-1] + 1
    assert log.info["success_time_s"] == pytest.approx(log.t[first])


def test_bad_frames_give_zero_commands_and_no_nan():
    log, plant = episode(bad=lambda i: i % 4 == 3)
    bad = np.isnan(log.s).any(axis=1)
    assert bad.sum() >= 5
    np.testing.assert_array_equal(log.u[bad], 0.0)
    assert np.all(np.isfinite(log.u)) and all(np.all(np.isfinite(u)) for u in plant.sent)
    assert log.failure_reason is None and log.gt_error[-1] < 1e-3


def test_a_camera_that_never_works_ends_as_bad_frames_after_exactly_max_bad_frames():
    log, plant = episode(bad=lambda i: i > EXPLORE + 1, max_bad_frames=5)  # after the servo's first read
    assert log.failure_reason == "bad_frames"
    assert sum(text.startswith("bad frame") for _, text in log.events) == 5
    assert all(np.all(np.isfinite(u)) for u in plant.sent)


def test_bad_frames_during_setup_are_ridden_through():
    log, _ = episode(bad=lambda i: i in (0, 3, 4, 9))  # the first exploration reads included
    assert log.failure_reason is None, log.failure_reason
    assert sum("(explore)" in text for _, text in log.events) == 4
    assert log.info["explore_samples"] == EXPLORE


def test_a_second_episode_on_the_same_task_starts_from_the_start():
    task, _ = make_task()
    feature = VertexFeature()
    first = run(task, feature=feature)
    second = run(task, feature=feature)
    assert task.resets == 2 and len(feature.resets) == 2
    assert second.gt_error[0] == pytest.approx(first.gt_error[0])
    np.testing.assert_array_equal(first.u, second.u)


def test_same_seed_same_run():
    a, _ = episode(seed=3)
    b, _ = episode(seed=3)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_array_equal(a.gt_error, b.gt_error)


def test_a_diverging_simulation_is_a_recorded_failure():
    task, plant = make_task()
    original = plant.apply

    def apply(u, dt):
        if plant.time > 12.0:  # after the exploration, during the servo
            raise SimulationDiverged("test: blew up")
        original(u, dt)

    plant.apply = apply
    log = run(task, min_time_s=30.0)
    assert log.failure_reason == "diverged"
    assert any("blew up" in text for _, text in log.events)
    assert len(log.t) > 10 and np.all(np.isfinite(log.u))
    assert plant.stops >= 1


class Buggy:
    """A feature that works, then raises an untyped exception (a bug) on its ``n``-th call."""

    dim, point_dim, unit = 24, 3, "m"

    def __init__(self, n):
        self.n, self.calls = n, 0

    def reset(self, info):
        pass

    def fit(self, percepts):
        pass

    def __call__(self, percept):
        self.calls += 1
        if self.calls == self.n:
            raise IndexError("index 12 is out of bounds for axis 1 with size 12")
        return np.asarray(percept.gt_vertices).ravel()


@pytest.mark.parametrize("n, phase", [(1, "goal"), (5, "explore"), (40, "servo")])
def test_an_untyped_exception_in_a_stage_stops_the_robot_and_names_the_stage(n, phase):
    task, plant = make_task()
    log = run(task, feature=Buggy(n))
    assert log.failure_reason == f"{phase}/feature: IndexError: index 12 is out of bounds for axis 1 with size 12"
    assert plant.stops >= 1
    assert any(text.startswith("traceback:") and "IndexError" in text for _, text in log.events)


def test_frame_gate_rejects_frozen_and_delayed_frames():
    from shapeservo.errors import StaleFrame

    gate = FrameGate(max_age_s=0.15)
    gate.check(plane_frame(stamp=1.0), now=1.0)
    with pytest.raises(StaleFrame, match="not newer"):
        gate.check(plane_frame(stamp=1.0), now=1.1)
    with pytest.raises(StaleFrame, match="old"):
        gate.check(plane_frame(stamp=1.05), now=1.3)
    gate.check(plane_frame(stamp=1.2), now=1.3)


def test_a_frozen_camera_gives_stale_frame_events_and_zero_commands():
    task, plant = make_task()
    frozen = plane_frame(stamp=0.0)
    camera_capture = task.camera.capture
    calls = {"n": 0}

    def capture():
        calls["n"] += 1
        return frozen if 30 <= calls["n"] < 34 else camera_capture()

    task.camera.capture = capture
    log = run(task)
    stale = [t for t, text in log.events if "not newer" in text or "old" in text]
    assert len(stale) == 4 and log.failure_reason is None
    on_stale = np.isin(log.t, stale)
    assert on_stale.sum() == 4 and np.all(log.u[on_stale] == 0) and np.all(np.isnan(log.s[on_stale]))


def test_delayed_frames_are_stale_beyond_max_frame_age():
    from shapeservo.faults import FaultConfig, with_faults

    task, plant = make_task()
    ok = run(with_faults(task, FaultConfig(delay_frames=1)), max_frame_age_s=0.15)  # 0.1 s old: accepted
    assert ok.failure_reason is None and not np.isnan(ok.s).any()
    task, plant = make_task()
    late = run(with_faults(task, FaultConfig(delay_frames=2)), max_frame_age_s=0.15)  # 0.2 s old
    assert late.failure_reason == "bad_frames" and len(late.t) == 0
    stale = [text for _, text in late.events if text.startswith("bad frame")]
    assert len(stale) == 20 and all("old" in text or "not newer" in text for text in stale)


def test_frame_stamps_that_are_not_times_or_in_the_future_are_refused_and_not_kept():
    from shapeservo.errors import StaleFrame

    gate = FrameGate(max_age_s=0.15)
    for stamp in (float("nan"), 5.0):
        with pytest.raises(StaleFrame):
            gate.check(plane_frame(stamp=stamp), now=1.0)
    assert gate.last_stamp is None
    gate.check(plane_frame(stamp=1.0), now=1.0)


class Broken:
    """Wraps the plant task and breaks one thing, the way a buggy stage or robot would."""

    @staticmethod
    def controller_returns_text(task, plant):
        class Text(GainServo):
            def __call__(self, s, q, t, model):
                return "fast"

        return {"controller": Text()}, "servo/control: ValueError"

    @staticmethod
    def feature_returns_text(task, plant):
        class Text(VertexFeature):
            def __call__(self, percept):
                return ["x"] * 24

        return {"feature": Text()}, "goal/feature: ValueError"

    @staticmethod
    def ground_truth_raises(task, plant):
        def ground_truth():
            raise RuntimeError("gt bug")

        task.ground_truth = ground_truth
        return {}, "explore/task: RuntimeError: gt bug"

    @staticmethod
    def reset_raises(task, plant):
        def reset():
            raise RuntimeError("reset bug")

        task.reset = reset
        return {}, "setup/task: RuntimeError: reset bug"

    @staticmethod
    def feature_without_reset(task, plant):
        class NoReset:
            dim, point_dim, unit = 24, 3, "m"

            def fit(self, percepts):
                pass

            def __call__(self, percept):
                return np.asarray(percept.gt_vertices).ravel()

        return {"feature": NoReset()}, "setup/feature: AttributeError"


    @staticmethod
    def feature_without_unit(task, plant):
        class NoUnit(VertexFeature):
            unit = property(lambda self: (_ for _ in ()).throw(AttributeError("no unit")))

        return {"feature": NoUnit()}, "setup/feature: AttributeError: no unit"

    @staticmethod
    def robot_state_raises(task, plant):
        original = plant.state

        def state():
            if plant.time > 12.0:  # in the servo
                raise ConnectionError("robot link down")
            return original()

        plant.state = state
        return {}, "servo/robot: ConnectionError: robot link down"


@pytest.mark.parametrize("how", [n for n in vars(Broken) if not n.startswith("_")])
def test_nothing_escapes_the_episode_and_the_robot_is_stopped(how):
    task, plant = make_task()
    kwargs, reason = getattr(Broken, how)(task, plant)
    log = run(task, **kwargs)
    assert log.failure_reason.startswith(reason), log.failure_reason
    assert plant.stops >= 1


def test_a_failed_setup_keeps_the_features_error_name():
    """A robot the loop cannot wrap (no command space) ends the episode at setup; its metrics name
    the feature's own error (RMS per point, m), so a bench table gets no stray column."""
    task, plant = make_task()
    task.robot = SimpleNamespace(stop=plant.stop)
    log = run(task)
    assert log.failure_reason.startswith("setup/setup: AttributeError") and plant.stops >= 1
    assert (log.feature_point_dim, log.feature_unit) == (3, "m")
    assert feature_error_name(log) == "feature_point_rms_m"


def test_a_robot_that_cannot_stop_is_recorded_not_raised():
    task, plant = make_task()

    def stop():
        raise ConnectionError("robot link down")

    plant.stop = stop
    log = run(task)
    assert any("stop failed: ConnectionError" in text for _, text in log.events)
    assert log.failure_reason == "stop/robot: ConnectionError: robot link down"


def test_the_watchdog_is_armed_for_the_servo_only():
    task, plant = make_task()

    class SlowFit(BroydenJacobian):
        def fit(self, batch):
            import time

            time.sleep(0.5)  # longer than the watchdog: must not stop the robot during setup
            super().fit(batch)

    perception = DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01))
    cfg = LoopConfig(explore_samples=EXPLORE, explore_settle_s=0.1, return_settle_s=0.1, min_time_s=10.0,
                     watchdog_s=0.3)
    log = run_episode(task, perception, VertexFeature(), SlowFit(), GainServo(), cfg)
    assert not any("watchdog" in text for _, text in log.events)
    assert log.failure_reason is None


def test_loop_config_rejects_nonsense():
    from shapeservo.errors import BadInput

    for bad in ({"rate_hz": 0}, {"max_bad_frames": 0}, {"max_frame_age_s": -1}, {"watchdog_s": 0.0},
                {"explore_samples": 1}, {"min_time_s": float("nan")}):
        with pytest.raises(BadInput):
            LoopConfig(**bad)


def test_stages_get_the_task_object_info():
    task, _ = make_task()
    task.object_info = ObjectInfo(kind="rope", radius=0.01)
    feature = VertexFeature()
    run(task, feature=feature)
    assert feature.resets == [ObjectInfo(kind="rope", radius=0.01)]


def test_events_share_the_servo_clock():
    log, _ = episode(bad=lambda i: i in (3, 20))  # one bad frame in the exploration, one in the servo
    bad = [(t, text) for t, text in log.events if text.startswith("bad frame")]
    assert len(bad) == 2
    (t_explore, text_explore), (t_servo, text_servo) = bad
    assert "(explore)" in text_explore and t_explore < 0  # before the servo: negative servo time
    assert 0 <= t_servo <= log.t[-1] and t_servo in log.t
    assert [t for t, _ in log.events] == sorted(t for t, _ in log.events)


def test_loop_rate_outside_sane_bounds_is_refused():
    from shapeservo.errors import BadInput

    for rate in (1e-9, 1e6):
        with pytest.raises(BadInput, match="rate_hz"):
            LoopConfig(rate_hz=rate)


def test_unexplained_motion_is_what_the_jacobian_does_not_predict():
    from shapeservo.loop import unexplained_motion

    rng = np.random.default_rng(3)
    J = rng.normal(size=(6, 2))
    model = BroydenJacobian()
    du_samples = rng.normal(size=(10, 2))
    model.fit(ExplorationBatch.from_differences(du_samples @ J.T, du_samples))  # fitted on ds = J du exactly
    s_prev, q_prev, du = np.zeros(6), np.zeros(2), np.array([0.01, -0.02])
    assert unexplained_motion(model, J @ du, q_prev + du, s_prev, q_prev, 3) == pytest.approx(0.0, abs=1e-9)
    jump = np.array([0.03, 0, 0, 0.03, 0, 0])  # both points 3 cm off, the robot still
    assert unexplained_motion(model, jump, q_prev, s_prev, q_prev, 3) == pytest.approx(0.03)
    assert unexplained_motion(model, jump, q_prev, None, None, 3) == 0.0
    assert unexplained_motion(BroydenJacobian(), jump, q_prev, s_prev, q_prev, 3) == pytest.approx(0.03)  # unfitted


def test_a_learned_feature_is_fitted_on_the_exploration_before_any_reading():
    from shapeservo.errors import NotFitted

    class Learned(VertexFeature):
        """Stacked vertices minus their mean over the fit percepts (needs its fit, like PCA)."""

        def __init__(self):
            super().__init__()
            self.mean, self.fitted_on = None, 0

        def fit(self, percepts):
            self.fitted_on = len(percepts)
            self.mean = np.mean([np.asarray(p.gt_vertices).ravel() for p in percepts], axis=0)

        def __call__(self, percept):
            if self.mean is None:
                raise NotFitted("fit me first")
            return np.asarray(percept.gt_vertices).ravel() - self.mean

    task, _ = make_task()
    feature = Learned()
    log = run(task, feature=feature)
    assert feature.fitted_on == EXPLORE + 1 and log.info["explore_samples"] == EXPLORE
    assert log.failure_reason is None and log.gt_error[-1] < 1e-3


def test_exploration_stays_inside_the_command_space():
    """Offsets wider than the room around the start are drawn again until they fit the box, so the
    exploration cannot end the episode with a target that Safety would never let it reach."""
    task, plant = make_task()
    q0 = plant.q.copy()
    space = plant.command_space
    lower, upper = q0 - 0.004, q0 + 0.004
    lower[0], upper[0] = q0[0] - 0.03, q0[0] + 1e-4  # the start all but on the box's upper face
    plant.command_space = CommandSpace(space.kind, space.labels, space.velocity_limit, lower, upper)
    log = run(task, explore_amplitude=0.02)
    assert not (log.failure_reason or "").startswith("explore"), log.failure_reason
    assert log.info["explore_samples"] == EXPLORE
    visited = np.array(plant.visited)
    assert np.all(visited >= lower - 1e-12) and np.all(visited <= upper + 1e-12)
    assert np.ptp(visited[:, 0]) > 0.005  # the wide axis was explored widely


def test_a_command_space_says_what_it_contains():
    space = CommandSpace("cartesian_velocity", tuple("abcdef"), np.ones(6), -np.ones(6), np.ones(6),
                         max_separation=0.5)
    assert space.contains(np.zeros(6))
    assert not space.contains(np.array([0.3, 0, 0, -0.3, 0, 0]))  # 0.6 m apart
    assert not space.contains(np.array([1.5, 0, 0, 1.5, 0, 0]))  # outside the box
    with pytest.raises(BadInput):
        space.contains(np.zeros(5))


def test_a_funnel_controller_is_recorded_and_held_on_the_analytic_plant():
    """ppc with Broyden on the linear plant: its funnels are in the log every tick, the error never
    leaves them (funnel_violations 0) and ends inside rho_inf (1 mm)."""
    task, _ = make_task()
    ppc = PrescribedPerformance(PpcConfig(tau=(0.4, 0.4, 0.4), rho_inf=(1e-3, 1e-3, 1e-3), max_speed=0.05))
    log = run(task, controller=ppc, min_time_s=15.0)
    assert log.funnel is not None and log.funnel.shape == (len(log.t), 2, 24)
    lower, upper = log.funnel[0]
    assert np.all(lower < log.s[0] - log.s_goal) and np.all(log.s[0] - log.s_goal < upper)
    assert episode_metrics(log, 0.1)["funnel_violations"] == 0 == ppc.funnel_violations
    assert np.max(np.abs(log.s[-1] - log.s_goal)) < 1e-3


def test_a_tasks_after_success_runs_once_the_servo_succeeded_and_lands_in_the_metrics():
    task, plant = make_task()
    calls = []

    def after_success(robot):
        calls.append(robot.state().q.copy())
        return {"laid": True}

    task.after_success = after_success
    log = run(task)
    assert log.failure_reason is None and len(calls) == 1
    np.testing.assert_allclose(calls[0], plant.q)  # called with the servo's (Safety-wrapped) robot, at the end
    assert episode_metrics(log, 0.1)["after_success"] == {"laid": True}
    failed, _ = make_task(success=SuccessConfig(tolerance=1e-9, hold_s=0.5, max_time_s=2.0))
    failed.after_success = after_success
    assert run(failed).failure_reason == "timeout" and len(calls) == 1  # no success, no after_success


class SingularJacobianModel(BroydenJacobian):
    """Broyden whose Jacobian estimate turns to zeros, or NaN, after the fit."""

    def __init__(self, bad: float) -> None:
        super().__init__()
        self.bad = bad

    def jacobian(self, s, q):
        return np.full_like(super().jacobian(s, q), self.bad)


@pytest.mark.parametrize("bad", [0.0, np.nan])
def test_a_singular_or_non_finite_jacobian_under_ppc_gives_zero_commands_and_events(bad):
    task, plant = make_task(success=SuccessConfig(tolerance=1e-3, hold_s=0.5, max_time_s=1.0))
    ppc = PrescribedPerformance()
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01)), VertexFeature(),
                      SingularJacobianModel(bad), ppc, LoopConfig(explore_samples=EXPLORE, explore_settle_s=0.1,
                                                                   return_settle_s=0.1, min_time_s=10.0))
    assert log.failure_reason == "timeout" and np.all(log.u == 0) and np.all(np.isfinite(log.u))
    zero = [text for _, text in log.events if text.startswith("zero command")]
    assert len(zero) == len(log.t) and all("Jacobian" in text or "J" in text for text in zero)


def test_a_motion_sum_hands_over_the_secant_once_it_is_long_enough():
    """0.4 mm steps against a 1 mm threshold: a pair every third step, its ds and du the sums."""
    learning = MotionSum(1e-3)
    q = [np.array([4e-4 * k, 0.0]) for k in range(8)]
    s = [np.array([10.0 * k]) for k in range(8)]
    pairs = [learning.motion(sk, qk) for sk, qk in zip(s, q)]
    assert [k for k, p in enumerate(pairs) if p is not None] == [3, 6]  # |du| 1.2 mm at 3, from 3 at 6
    np.testing.assert_allclose(pairs[3][0], [30.0])
    np.testing.assert_allclose(pairs[3][1], [1.2e-3, 0.0])
    np.testing.assert_allclose(pairs[6][1], q[6] - q[3])
    learning.restart()  # a bad frame: the next call only starts
    assert learning.motion(s[7], q[7]) is None and learning.motion(s[0], q[0]) is not None
    every = MotionSum(0.0)
    assert every.motion(s[0], q[0]) is None and np.allclose(every.motion(s[0], q[0])[1], 0.0)


class PairLog(BroydenJacobian):
    """Broyden that keeps every (ds, du) the loop gives it."""

    def __init__(self) -> None:
        super().__init__()
        self.pairs: list[tuple[np.ndarray, np.ndarray]] = []

    def observe(self, s, q, ds, du):
        self.pairs.append((ds.copy(), du.copy()))
        super().observe(s, q, ds, du)


@pytest.mark.parametrize("threshold", [0.0, 0.004])
def test_the_model_learns_each_tick_or_the_summed_motion_of_slow_ticks(threshold):
    """learn_min_motion 0: one pair per pair of ticks (000 V-B). 4 mm: the pairs are secants
    between the ticks where the sum reached 4 mm, each at least that long, and they chain."""
    task, _ = make_task()
    model = PairLog()
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01)), VertexFeature(),
                      model, GainServo(), LoopConfig(explore_samples=EXPLORE, explore_settle_s=0.1,
                                                     return_settle_s=0.1, min_time_s=10.0,
                                                     learn_min_motion=threshold))
    assert log.failure_reason is None and log.gt_error[-1] < 1e-3
    du = np.array([p[1] for p in model.pairs])
    if threshold == 0.0:
        assert len(du) == len(log.t) - 1
        np.testing.assert_allclose(du, np.diff(log.q, axis=0), atol=1e-15)
        return
    assert 3 <= len(du) < (len(log.t) - 1) / 2 and np.all(np.linalg.norm(du, axis=1) >= threshold)
    ticks = [0]  # the ticks where a pair was handed over chain: each starts where the last ended
    for d in du:
        ends = [k for k in range(ticks[-1] + 1, len(log.t)) if np.allclose(log.q[k] - log.q[ticks[-1]], d, atol=1e-15)]
        assert ends, "a pair that is no secant between logged ticks"
        short = np.linalg.norm(log.q[ticks[-1] + 1:ends[0]] - log.q[ticks[-1]], axis=1)
        assert np.all(short < threshold), "handed over later than the first tick that reached the threshold"
        ticks.append(ends[0])
    assert np.all(np.linalg.norm(log.q[ticks[-1] + 1:] - log.q[ticks[-1]], axis=1) < threshold)  # none left over
    np.testing.assert_allclose(np.array([p[0] for p in model.pairs]),
                               np.array([log.s[b] - log.s[a] for a, b in zip(ticks, ticks[1:])]), atol=1e-12)
