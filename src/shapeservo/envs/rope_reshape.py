"""shapeservo/RopeReshape-v0: the rope-reshape-v0 task as a Gymnasium environment.

## Observation
Dict: ``cloud`` (N, 3) world points of the rope from rendered depth, ``feature`` (m,) and
``goal_feature`` (m,) (rope-curve by default), ``robot_state`` (6,) gripper positions. float32.

## Action
(6,) stacked Cartesian velocities of the left and right gripper in m/s, within +-max_speed;
Safety still saturates, keeps the workspace box and zeroes non-finite actions.

## Reward
-||feature - goal_feature|| (m).

## Episode end
terminated when the ground-truth shape error stays below the task's tolerance for hold_s;
truncated at max_time_s (600 steps at 10 Hz by default).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from shapeservo.bench.runner import Method, resolve
from shapeservo.errors import BadInput
from shapeservo.loop import SuccessTracker, observe
from shapeservo.perception.depth_pipeline import DepthPerception
from shapeservo.registry import FEATURES, TASKS
from shapeservo.robots.safety import Safety
from shapeservo.tasks import mean_vertex_error
from shapeservo.types import Percept


class RopeReshapeEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, feature: str = "rope-curve", overrides: tuple[str, ...] = (),
                 render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self._feature_name = feature
        self._overrides = tuple(overrides)
        run = resolve("rope-reshape-v0", Method(feature=feature), 0, self._overrides)
        self._dt = 1.0 / run.configs["loop"].rate_hz
        n = run.configs["perception"].num_points
        m = FEATURES.factory(feature)(run.configs["feature"]).dim
        max_speed = run.configs["controller"].max_speed
        self.observation_space = gym.spaces.Dict({
            "cloud": gym.spaces.Box(-np.inf, np.inf, (n, 3), np.float32),
            "feature": gym.spaces.Box(-np.inf, np.inf, (m,), np.float32),
            "goal_feature": gym.spaces.Box(-np.inf, np.inf, (m,), np.float32),
            "robot_state": gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
        })
        self.action_space = gym.spaces.Box(-max_speed, max_speed, (6,), np.float32)
        self._task: Any = None
        self._task_seed: int | None = None

    def _build(self, seed: int) -> None:
        """A task (world and goal) for ``seed``, rebuilt only when the seed changes."""
        run = resolve("rope-reshape-v0", Method(feature=self._feature_name), seed, self._overrides)
        if self._task is None or seed != self._task_seed:
            if self._task is not None:
                self._task.close()
            self._task = TASKS.factory("rope-reshape-v0")(run.configs["task"], seed=seed)
            self._task_seed = seed
        else:
            self._task.reset()
        self._perception = DepthPerception(run.configs["perception"])
        self._feature = FEATURES.factory(self._feature_name)(run.configs["feature"])
        goal = self._task.goal
        self._goal_s = self._feature(Percept(goal.frame, self._perception(goal.frame), goal.vertices))

    def _observe(self) -> dict[str, np.ndarray]:
        timer: dict[str, float] = {}
        try:
            self._s, percept = observe(self._task, self._perception, self._feature, timer)
            self._cloud = np.asarray(percept.cloud.points)
        except BadInput:
            self._bad_frame = True
        return {
            "cloud": self._cloud.astype(np.float32),
            "feature": self._s.astype(np.float32),
            "goal_feature": self._goal_s.astype(np.float32),
            "robot_state": self._task.robot.state().q.astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._task is None or seed is not None:
            self._build(seed if seed is not None else (self._task_seed or 0))
        else:
            self._task.reset()
        self._robot = Safety(self._task.robot)
        self._t = 0.0
        self._success = SuccessTracker(self._task.success.tolerance, self._task.success.hold_s)
        self._bad_frame = False
        self._s = self._goal_s.copy()
        self._cloud = np.zeros(self.observation_space["cloud"].shape)
        obs = self._observe()
        return obs, self._info()

    def _info(self) -> dict[str, Any]:
        gt = mean_vertex_error(self._task.ground_truth(), self._task.goal.vertices)
        return {"gt_error": gt, "bad_frame": self._bad_frame, "time": self._t}

    def step(self, action: np.ndarray):
        self._bad_frame = False
        self._robot.apply(np.asarray(action, dtype=float), self._dt)
        self._t += self._dt
        obs = self._observe()
        info = self._info()
        self._success.update(self._t, info["gt_error"])
        terminated = self._success.success_time is not None
        truncated = self._t >= self._task.success.max_time_s
        reward = -float(np.linalg.norm(self._s - self._goal_s))
        return obs, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._task.camera.render_rgb()

    def close(self) -> None:
        if self._task is not None:
            self._task.close()
            self._task = None
