"""The Gymnasium adapter passes Gymnasium's own env checker."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shapeservo.envs  # noqa: F401  (registers the ids)
from tests.conftest import SMALL_SIM

pytestmark = pytest.mark.sim


def test_rope_env_passes_the_checker_and_steps():
    env = gym.make("shapeservo/RopeReshape-v0", overrides=(*SMALL_SIM, "perception.num_points=512"),
                   render_mode="rgb_array")
    check_env(env.unwrapped)
    obs, info = env.reset(seed=5)
    assert obs["cloud"].shape == (512, 3) and obs["feature"].shape == (24,)
    obs, reward, terminated, truncated, info = env.step(np.zeros(6, np.float32))
    assert reward == pytest.approx(-np.linalg.norm(obs["feature"] - obs["goal_feature"]), rel=1e-5)
    assert info["gt_error"] > 0.01 and not terminated
    assert env.render().shape == (240, 320, 3)
    env.close()
