"""Every simulated task whose robot takes six velocities as a Gymnasium environment:
shapeservo/RopeReshape-v0 (rope-reshape-v0), shapeservo/TowelBend-v0, FabricPeg-v0, SheetBend-v0,
TowelFold-v0 and Sponge-v0 (paper 000's), SpongeShape-v0, RopeDocking-v0 and ScarfDressing-v0
(paper 001's, the UR10e-like arm), and ClothOccluded-v0 (cloth-occluded-v0: a box sweeping between
the camera and the cloth). The dough tasks (a hand's force setpoints, 002) and ply-comanip-v0 (a
tool's twist beside a human, 003) are no envs: the constructor refuses them, and real tasks, with
BadInput; ``shapeservo run`` runs them.

## Tracker
``tracker=`` ("cpd", "graph-tsdf"; default None or "none": none) puts that Tracker between the perception and
the feature, as ``shapeservo run --tracker`` does: the goal is tracked as a sequence of its own
(along its path where the task keeps it, ``goal.keep_path``), the exploration's every tick is
followed, and each reset begins a new sequence at its first frame (so that the same seed gives
the same observations). The observed
``cloud`` is the tracker's answer, resampled to the perception's N points (seeded by the reset's
seed): a completed cloud holds any number of points. A lost track is a bad frame.

## Observation
Dict: ``cloud`` (N, 3) world points of the object from rendered depth (or the tracker's), ``feature`` (m,) and
``goal_feature`` (m,) (the task's paper feature by default, or ``feature=``), ``robot_state`` (6,)
gripper positions or joint angles. float32. A learned feature (fpfh-pca) is fitted when the task is built (the
first reset, and a reset with another seed than the task's), on the loop's exploration
(``loop.explore_*``), before the goal feature is read; a reset with the task's seed, or none,
keeps the task, its goal and the fit. A reset with a seed restarts the random streams (the
perception's resampling, the camera's depth noise) and one without goes on with them.
``reset``'s info also holds ``events``: what the tracker met on the goal's path when the task was
built (empty otherwise).

## Action
(6,) stacked Cartesian velocities of the left and right gripper in m/s, within the robot's limit
(``grippers.max_speed``, 0.1 m/s), or the arm's six joint velocities in rad/s (``arm.max_joint_speed``,
0.04 rad/s); Safety still saturates, keeps the workspace box (joint limits) and the gripper
distance, and zeroes non-finite actions; ``info["safety"]`` lists what it did on the step (its
event kinds: "velocity_saturated", "non_finite_or_bad_shape", ...). An action that is not (6,)
real numbers, or a step before ``reset`` or after ``close``, raises BadInput.

## Reward
-(feature error against the goal feature, RMS per point, in the feature's unit: m for point
features such as rope-curve or the keypoints, a dimensionless RMS per component for fpfh-pca).
On a bad frame (no usable cloud) the observation keeps the last good feature, the reward repeats
the last one and ``info["bad_frame"]`` is True; a reset retries the camera (holding still) until it reads a frame.
A tracker that loses the object is such a bad frame, and starts over on the next one: its answers
then begin a new sequence, whose points need not correspond to those before (``info["tracker_restarts"]``
counts such restarts since the reset, 0 without a tracker; a policy that compares clouds across
steps should start over where it changes).

## Episode end
terminated when the ground-truth shape error has stayed below the task's tolerance for hold_s;
truncated at ``success.max_time_s`` of simulated time, i.e. ``env.unwrapped.max_episode_steps`` =
ceil(max_time_s * loop.rate_hz) steps (600 at 10 Hz and 60 s by default; the env truncates itself,
so gymnasium's ``spec.max_episode_steps`` is None: the count depends on the overrides).

## Overrides
``overrides=``: ``key=value`` strings, as ``shapeservo run --set`` takes them; a single string is one
override.

## Vector envs
``gymnasium.vector.SyncVectorEnv`` works as is; ``AsyncVectorEnv`` needs ``context="spawn"`` (or
"forkserver") once this process has rendered: MuJoCo's EGL rendering does not survive fork, and a
process forked after rendering refuses to render (RenderingUnavailable at the first reset) rather
than hang in its first render.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from shapeservo.builder import Method, build, resolve, tracker_name
from shapeservo.envs import ENV_TASKS
from shapeservo.errors import BadInput
from shapeservo.loop import (
    SuccessTracker,
    TrackerStage,
    fit_on_exploration,
    observe,
    perceive_goal,
    point_rms,
    tracker_sequence,
)
from shapeservo.perception.depth_pipeline import DepthPerception
from shapeservo.registry import FEATURES, TASKS, real_task
from shapeservo.robots.safety import Safety
from shapeservo.tasks import mean_vertex_error
from shapeservo.tasks.sim_task import EPISODE_NOISE


class ShapeServoEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "rope-reshape-v0", feature: str | None = None, overrides: tuple[str, ...] = (),
                 render_mode: str | None = None, tracker: str | None = None) -> None:
        if real_task(task):
            raise BadInput(f"{task} runs on real devices, which only shapeservo run drives (it asks before the "
                           "first motion); the Gymnasium env runs simulated tasks only")
        if task not in ENV_TASKS.values():
            raise BadInput(f"{task} is no Gymnasium env (its robot takes no six velocities); shapeservo run runs it. "
                           f"The envs' tasks: {', '.join(ENV_TASKS.values())}")
        self.render_mode = render_mode
        self._task_name = task
        self._overrides = (overrides,) if isinstance(overrides, str) else tuple(overrides)
        tracker = tracker_name(tracker)
        run = resolve(task, Method(feature=feature, tracker=tracker), 0, self._overrides, runs_model=False)
        self._method = Method(feature=str(run.method.feature), tracker=tracker)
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
        self._robot: Safety | None = None  # the episode's, from reset
        self._task_seed: int | None = None
        self._tracker: TrackerStage | None = None
        self._sequence = 0  # the tracker's sequence at the last reset (info's restarts count from it)

    def _build(self, seed: int) -> None:
        """A task (world and goal) for ``seed`` and its stages: the goal's feature read (tracked
        by the tracker, where there is one) and a learned feature fitted on the exploration."""
        run = resolve(self._task_name, self._method, seed, self._overrides, runs_model=False)  # no model here
        self.close()
        self._task_seed = None  # set once the whole build has succeeded: a failed one is built again
        try:
            self._build_stages(run, seed)
        except BaseException:
            self.close()
            raise
        self._task_seed = seed

    def _build_stages(self, run: Any, seed: int) -> None:
        self._task = TASKS.factory(self._task_name)(run.configs["task"], seed=seed)
        self._perception = DepthPerception(run.configs["perception"])
        self._feature = FEATURES.factory(self._feature_name)(run.configs["feature"])
        self._point_dim = self._feature.point_dim
        tracker = build(run, "tracker")
        self._tracker = None if tracker is None else TrackerStage(tracker)
        self._perception.reset(self._task.object_info)
        self._feature.reset(self._task.object_info)
        goal = self._task.goal
        goal_percept, self._goal_events = perceive_goal(self._perception, goal.frame, goal.vertices, self._tracker,
                                                        goal.path)  # before the exploration, as in an episode
        if self._feature.learned:
            self._fit_feature(run.configs["loop"], seed)
        self._goal_s = self._feature(goal_percept)

    def _fit_feature(self, loop: Any, seed: int) -> None:
        """The loop's exploration (settled random offsets around the start; it needs no model or
        controller, a tracker follows it) and the feature's fit on its percepts; the task is reset
        after it."""
        robot = Safety(self._task.robot)
        fit_on_exploration(self._task, self._perception, self._feature, loop, robot, seed, self._tracker)
        robot.close()
        self._task.reset()

    def _capture(self) -> bool:
        """Read a frame into the current feature and cloud; False (and both kept) on a bad frame."""
        try:
            self._s, percept = observe(self._task, self._perception, self._feature, {}, tracker=self._tracker)
        except BadInput:
            return False
        points = np.asarray(percept.cloud.points)
        n = self.observation_space["cloud"].shape[0]
        if self._tracker is not None and len(points) != n:  # a tracker's answer: any number of points
            points = points[self._resample.choice(len(points), n, replace=len(points) < n)]
        self._cloud = points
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
        events: list[str] = []
        rebuild = self._task is None or (seed is not None and seed != self._task_seed)
        if rebuild:
            self._build(seed if seed is not None else (self._task_seed or 0))
            events = list(self._goal_events)  # what the tracker met on the goal's path
        else:  # the same task: its goal's feature and the feature's fit stay
            self._task.reset()
        if rebuild or seed is not None:  # the random streams restart with a seed, and go on without one
            self._perception.reset(self._task.object_info)
            self._resample = np.random.default_rng(self._task_seed)
            if hasattr(self._task, "restart_noise"):
                self._task.restart_noise(EPISODE_NOISE)
        if self._tracker is not None:
            self._tracker.start()  # a new sequence from the reset's first frame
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
        self._sequence = tracker_sequence(self._tracker)  # the reset's own
        self._bad_frame = False
        self._reward = self._reward_now()
        return self._obs(), {**self._info(), "events": events}

    def _reward_now(self) -> float:
        return -point_rms(self._s - self._goal_s, self._point_dim)

    def _info(self) -> dict[str, Any]:
        gt = mean_vertex_error(self._task.ground_truth(), self._task.goal.vertices)
        return {"gt_error": gt, "bad_frame": self._bad_frame, "time": self._t,
                "tracker_restarts": tracker_sequence(self._tracker) - self._sequence}

    def _ready(self, call: str) -> None:
        """BadInput unless the env holds a task that a reset has begun an episode on."""
        if self._task is None or self._robot is None:
            raise BadInput(f"{self._task_name} env: {call} before reset() (or after close())")

    def step(self, action: np.ndarray):
        self._ready("step")
        want = f"{self._task_name} env: the action must be {self.action_space.shape} real numbers (the action space)"
        try:
            u = np.asarray(action)
        except (TypeError, ValueError) as exc:  # a ragged list, say
            raise BadInput(f"{want}, got {exc}") from exc
        if u.shape != self.action_space.shape or u.dtype.kind not in "iuf":
            raise BadInput(f"{want}, got shape {u.shape} of {u.dtype}")
        before = len(self._robot.events)
        self._robot.apply(u.astype(float), self._dt)
        self._t += self._dt
        self._steps += 1
        self._bad_frame = not self._capture()
        if not self._bad_frame:
            self._reward = self._reward_now()
        info = {**self._info(), "safety": [event.kind for event in self._robot.events[before:]]}
        self._success.update(self._t, info["gt_error"])
        terminated = self._success.success_time is not None
        truncated = self._steps >= self.max_episode_steps
        return self._obs(), self._reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._task is None:
            raise BadInput(f"{self._task_name} env: render before reset() (or after close())")
        return self._task.camera.render_rgb()

    def close(self) -> None:
        """The task's world and renderer, and the tracker's worker (graph-tsdf's fusion process)."""
        if self._task is not None:
            self._task.close()
            self._task = None
        self._robot = None
        if self._tracker is not None and hasattr(self._tracker.tracker, "close"):
            self._tracker.tracker.close()
        self._tracker = None
