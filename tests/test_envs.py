"""The Gymnasium adapter passes Gymnasium's own env checker and never rewards a camera dropout."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shapeservo.envs  # noqa: F401  (registers the ids)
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
    env.close()
