"""The Gymnasium adapter passes Gymnasium's own env checker and never rewards a camera dropout."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shapeservo.envs  # noqa: F401  (registers the ids)
from shapeservo.errors import BadInput
from tests.conftest import SMALL_SIM

pytestmark = pytest.mark.sim


def test_rope_env_passes_the_checker_and_steps():
    overrides = (*SMALL_SIM, "perception.num_points=512", "success.max_time_s=0.5", "success.hold_s=0.2",
                 "loop.rate_hz=20")
    env = gym.make("shapeservo/RopeReshape-v0", overrides=overrides, render_mode="rgb_array")
    check_env(env.unwrapped)
    assert env.action_space.high[0] == pytest.approx(0.1)  # the robot's limit, not the servo's saturation
    assert env.unwrapped.max_episode_steps == 10  # 0.5 s at 20 Hz
    obs, info = env.reset(seed=5)
    assert obs["cloud"].shape == (512, 3) and obs["feature"].shape == (24,)
    obs, reward, terminated, truncated, info = env.step(np.zeros(6, np.float32))
    e = (obs["feature"] - obs["goal_feature"]).reshape(-1, 3)
    assert reward == pytest.approx(-np.sqrt(np.mean(np.sum(e**2, axis=1))), rel=1e-4)
    assert info["gt_error"] > 0.01 and not terminated
    steps = 1
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(np.zeros(6, np.float32))
        steps += 1
    assert steps == 10
    assert env.render().shape == (240, 320, 3)

    # a camera dropout: the reward stays what it was, never the goal's 0
    base = env.unwrapped
    env.reset(seed=5)
    _, r_good, *_ = env.step(np.zeros(6, np.float32))
    capture = base._task.camera.capture

    def dropout():
        frame = capture()
        return type(frame)(depth=np.full_like(frame.depth, np.nan), intrinsics=frame.intrinsics,
                           T_world_cam=frame.T_world_cam, stamp=frame.stamp, segmentation=frame.segmentation)

    base._task.camera.capture = dropout
    _, r_bad, _, _, info = env.step(np.zeros(6, np.float32))
    assert info["bad_frame"] and r_bad == pytest.approx(r_good) and r_bad < -0.01
    base._task.camera.capture = capture

    # an action of another shape or kind is an error, never a silent zero; what Safety did is in info
    for bad in (np.zeros(3), np.zeros(7), np.zeros((2, 6)), None, "abc", [[0.0] * 6, [0.0]], np.zeros(6, bool)):
        with pytest.raises(BadInput, match=r"the action must be \(6,\)"):
            env.step(bad)
    *_, info = env.step(np.full(6, np.nan))
    assert info["safety"] == ["non_finite_or_bad_shape"]
    *_, info = env.step(np.array([1.0, 0, 0, 0, 0, 0]))  # 10x the speed limit
    assert "velocity_saturated" in info["safety"]
    *_, info = env.step(np.zeros(6, int))
    assert info["safety"] == []
    env.close()
    env.close()  # twice is fine
    for call in (lambda: env.step(np.zeros(6)), env.render):
        with pytest.raises(BadInput, match=r"before reset\(\) \(or after close\(\)\)"):
            call()


OCCLUDED = (*SMALL_SIM, "perception.num_points=512", "success.max_time_s=0.3", "success.hold_s=0.1",
            "goal.settle_s=0.5", "start_settle_s=1.0")


def test_the_occluded_cloth_env_passes_the_checker_with_a_tracker():
    """The same seed gives the same observations with graph-tsdf between perception and feature,
    and the cloud is the tracker's answer resampled to N points (the goal's path is not kept, this
    task's default, and the fusion runs on a thread here, for time: the next test tracks the path
    with the fusion's worker process); close() ends the tracker's worker."""
    env = gym.make("shapeservo/ClothOccluded-v0", feature="oracle-vertices", tracker="graph-tsdf",
                   overrides=(*OCCLUDED, "tracker.fusion_process=false"))
    check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    assert obs["cloud"].shape == (512, 3) and info["events"] == []
    tracker = env.unwrapped._tracker.tracker
    env.close()
    assert tracker._fusion is None and env.unwrapped._tracker is None


def test_the_occluded_cloth_env_fits_its_feature_on_the_tracked_exploration_and_restarts_the_track_on_reset():
    """fpfh-pca (10 components on this task) is fitted on the exploration the tracker followed, and
    every reset starts the tracker's sequence over on its first frame; the user's goal.keep_path=true
    wins over the task's default (off), and the goal is tracked along its path."""
    env = gym.make("shapeservo/ClothOccluded-v0", tracker="graph-tsdf",
                   overrides=(*OCCLUDED, "loop.explore_samples=11", "loop.explore_settle_s=0.2",
                              "goal.keep_path=true"))
    base = env.unwrapped
    obs, info = env.reset(seed=3)
    assert obs["feature"].shape == (10 + 9,) and base._tracker.started and len(base._task.goal.path) > 10
    tracker, calls = base._tracker.tracker, []

    class Spy:
        def reset(self, cloud):
            calls.append("reset")
            tracker.reset(cloud)

        def __call__(self, cloud):
            calls.append(len(cloud.points))
            return tracker(cloud)

        def close(self):
            tracker.close()

    base._tracker.tracker = Spy()
    assert info["tracker_restarts"] == 0
    obs, reward, _, _, info = env.step(np.zeros(6, np.float32))
    assert calls == [512] and np.isfinite(reward)  # the perception's cloud, tracked: no new sequence
    assert info["tracker_restarts"] == 0
    calls.clear()
    _, info = env.reset()
    assert calls == ["reset", 512]  # started over on the reset's first frame
    assert info["tracker_restarts"] == 0  # a reset's new sequence is no restart
    base._tracker.started = False  # as a lost track leaves it: the next frame starts it over
    *_, info = env.step(np.zeros(6, np.float32))
    assert calls[-2:] == ["reset", 512] and info["tracker_restarts"] == 1
    env.close()
    assert tracker._fusion is None  # the worker ended with the env


def test_a_seeded_reset_restarts_the_random_streams_keeps_the_task_and_a_failed_build_is_built_again(monkeypatch):
    """With depth noise and random resampling: reset(seed=1) twice observes the same cloud on the
    same task (no rebuild), reset() without a seed goes on with the streams (another cloud), and a
    reset whose build failed half way builds that seed again instead of keeping the last goal."""
    from shapeservo.envs import servo_env

    overrides = (*SMALL_SIM, "perception.num_points=256", "camera.depth_noise=0.002")
    env = gym.make("shapeservo/RopeReshape-v0", tracker="none", overrides=overrides)
    base = env.unwrapped
    first, _ = env.reset(seed=1)
    task = base._task
    second, _ = env.reset()
    third, _ = env.reset(seed=1)
    assert base._task is task and base._tracker is None
    assert not np.array_equal(first["cloud"], second["cloud"])
    assert np.array_equal(first["cloud"], third["cloud"]) and np.array_equal(first["feature"], third["feature"])

    def unreadable(*args, **kwargs):
        raise BadInput("a goal frame the perception refuses")

    real = servo_env.perceive_goal
    monkeypatch.setattr(servo_env, "perceive_goal", unreadable)
    with pytest.raises(BadInput, match="refuses"):
        env.reset(seed=2)
    monkeypatch.setattr(servo_env, "perceive_goal", real)
    again, _ = env.reset(seed=2)
    assert base._task_seed == 2 and not np.array_equal(again["goal_feature"], first["goal_feature"])
    env.close()


def test_a_single_override_string_is_one_override():
    """Not split into characters ("override 'c': expected key=value"): the value's own error comes back."""
    from shapeservo.envs.servo_env import ShapeServoEnv
    from shapeservo.errors import ConfigError

    with pytest.raises(ConfigError, match="camera.width"):
        ShapeServoEnv("rope-reshape-v0", overrides="camera.width=wide")
    with pytest.raises(BadInput, match="explore_samples >= 30"):  # and the stage checks of resolve
        ShapeServoEnv("rope-reshape-v0", feature="fpfh-pca", overrides="loop.explore_samples=20")
    # the env runs no model: a feature that fits nothing may explore nothing (the task's broyden is not asked)
    with pytest.raises(BadInput, match="lab-v0 runs on real devices.*the Gymnasium env runs simulated tasks only"):
        ShapeServoEnv("lab-v0")
    for task in ("dough-indent-v0", "dough-square-v0", "ply-comanip-v0"):  # no six velocities: not an AttributeError
        with pytest.raises(BadInput, match=f"{task} is no Gymnasium env .*The envs' tasks: rope-reshape-v0, "):
            ShapeServoEnv(task)
    still = ShapeServoEnv("rope-reshape-v0", overrides="loop.explore_samples=0")
    assert still.observation_space["feature"].shape == (24,)
