"""Every simulated task as a Gymnasium environment: shapeservo/RopeReshape-v0 (rope-reshape-v0),
shapeservo/TowelBend-v0, FabricPeg-v0, SheetBend-v0, TowelFold-v0 and Sponge-v0 (paper 000's),
SpongeShape-v0, RopeDocking-v0 and ScarfDressing-v0 (paper 001's, the UR10e-like arm).

## Observation
Dict: ``cloud`` (N, 3) world points of the object from rendered depth, ``feature`` (m,) and
``goal_feature`` (m,) (the task's paper feature by default, or ``feature=``), ``robot_state`` (6,)
gripper positions or joint angles. float32. A learned feature (fpfh-pca) is fitted once per task seed, on the
loop's exploration (``loop.explore_*``) run when that seed is first reset, before the goal
feature is read.

## Action
(6,) stacked Cartesian velocities of the left and right gripper in m/s, within the robot's limit
(``grippers.max_speed``, 0.1 m/s), or the arm's six joint velocities in rad/s (``arm.max_joint_speed``,
0.04 rad/s); Safety still saturates, keeps the workspace box (joint limits) and the gripper
distance, and zeroes non-finite actions.

## Reward
-(feature error, RMS per point, m) against the goal feature. On a bad frame (no usable cloud)
the observation keeps the last good feature, the reward repeats the last one and
``info["bad_frame"]`` is True; a reset retries the camera (holding still) until it reads a frame.

## Episode end
terminated when the ground-truth shape error has stayed below the task's tolerance for hold_s;
truncated at ``success.max_time_s`` of simulated time, i.e. ``max_episode_steps`` =
ceil(max_time_s * loop.rate_hz) steps (600 at 10 Hz and 60 s by default).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from shapeservo.builder import Method, resolve
from shapeservo.errors import BadInput
from shapeservo.loop import SuccessTracker, fit_on_exploration, observe, point_rms
from shapeservo.perception.depth_pipeline import DepthPerception
from shapeservo.registry import FEATURES, TASKS
from shapeservo.robots.safety import Safety
from shapeservo.tasks import mean_vertex_error
from shapeservo.types import Percept


class ShapeServoEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "rope-reshape-v0", feature: str | None = None, overrides: tuple[str, ...] = (),
                 render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self._task_name = task
        self._overrides = tuple(overrides)
        run = resolve(task, Method(feature=feature), 0, self._overrides)
        self._feature_name = feature = str(run.method.feature)
        loop, task = run.configs["loop"], run.configs["task"]
        self._dt = 1.0 / loop.rate_hz
        self._max_bad_frames = loop.max_bad_frames
        self.max_episode_steps = int(np.ceil(task.success.max_time_s * loop.rate_hz - 1e-9))
        n = run.configs["perception"].num_points
        m = FEATURES.factory(feature)(run.configs["feature"]).dim
        max_speed = task.command_speed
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
        run = resolve(self._task_name, Method(feature=self._feature_name), seed, self._overrides)
        if self._task is None or seed != self._task_seed:
            if self._task is not None:
                self._task.close()
            self._task = TASKS.factory(self._task_name)(run.configs["task"], seed=seed)
            self._task_seed = seed
        else:
            self._task.reset()
        self._perception = DepthPerception(run.configs["perception"])
        self._feature = FEATURES.factory(self._feature_name)(run.configs["feature"])
        self._point_dim = self._feature.point_dim
        self._perception.reset(self._task.object_info)
        self._feature.reset(self._task.object_info)
        if self._feature.learned:
            self._fit_feature(run.configs["loop"], seed)
        goal = self._task.goal
        self._goal_s = self._feature(Percept(goal.frame, self._perception(goal.frame), goal.vertices))

    def _fit_feature(self, loop: Any, seed: int) -> None:
        """The loop's exploration (settled random offsets around the start; it needs no model or
        controller) and the feature's fit on its percepts; the task is reset after it."""
        robot = Safety(self._task.robot)
        fit_on_exploration(self._task, self._perception, self._feature, loop, robot, seed)
        robot.close()
        self._task.reset()

    def _capture(self) -> bool:
        """Read a frame into the current feature and cloud; False (and both kept) on a bad frame."""
        try:
            self._s, percept = observe(self._task, self._perception, self._feature, {})
        except BadInput:
            return False
        self._cloud = np.asarray(percept.cloud.points)
        return True

    def _obs(self) -> dict[str, np.ndarray]:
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
        self._perception.reset(self._task.object_info)
        self._feature.reset(self._task.object_info)
        self._robot = Safety(self._task.robot)
        self._t, self._steps = 0.0, 0
        self._success = SuccessTracker(self._task.success.tolerance, self._task.success.hold_s)
        for _ in range(self._max_bad_frames):
            if self._capture():
                break
            self._robot.apply(np.zeros(6), self._dt)  # hold still and ask the camera again
        else:
            raise BadInput(f"{self._task_name} env reset: {self._max_bad_frames} bad frames in a row, no observation")
        self._bad_frame = False
        self._reward = self._reward_now()
        return self._obs(), self._info()

    def _reward_now(self) -> float:
        return -point_rms(self._s - self._goal_s, self._point_dim)

    def _info(self) -> dict[str, Any]:
        gt = mean_vertex_error(self._task.ground_truth(), self._task.goal.vertices)
        return {"gt_error": gt, "bad_frame": self._bad_frame, "time": self._t}

    def step(self, action: np.ndarray):
        self._robot.apply(np.asarray(action, dtype=float), self._dt)
        self._t += self._dt
        self._steps += 1
        self._bad_frame = not self._capture()
        if not self._bad_frame:
            self._reward = self._reward_now()
        info = self._info()
        self._success.update(self._t, info["gt_error"])
        terminated = self._success.success_time is not None
        truncated = self._steps >= self.max_episode_steps
        return self._obs(), self._reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self._task.camera.render_rgb()

    def close(self) -> None:
        if self._task is not None:
            self._task.close()
            self._task = None
