"""Fault injection for simulated episodes: a camera that drops, freezes, delays or corrupts frames,
and timed grasp slips, grasp releases and physics blow-ups.

``FaultConfig`` is a config section every task accepts (``--set faults.drop_prob=0.1``);
``with_faults(task, cfg)`` wraps a built task so the loop sees the faults through the same Camera
and Robot Protocols it always uses. Camera faults act from the first capture after the goal was
recorded (exploration included); timed faults fire at servo time ``*_at_s`` (the loop arms them when
the servo starts). What fired is kept in ``FaultyTask.injected``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from shapeservo.errors import BadInput, ConfigError, FrameDropped
from shapeservo.robots import Camera, Robot
from shapeservo.tasks import Task
from shapeservo.types import CommandSpace, Frame, RobotState, check_number

FAULT_STREAM = 2  # the faults' random stream: SeedSequence(seed, spawn_key=(2,)), apart from the others
MAX_DELAY_FRAMES = 1000


@dataclass(frozen=True)
class FaultConfig:
    """drop_prob: a capture delivers no frame (FrameDropped). freeze_prob: the camera returns its
    previous frame again (same stamp). delay_frames: every frame arrives that many captures late
    (the first captures, with no older frame yet, deliver the oldest there is).
    depth_noise_std: Gaussian depth noise (m) on every return. hole_fraction: that fraction of the
    pixels returns nothing (0 m). huge_depth_every: every k-th capture reads ``huge_depth`` m on
    every pixel (0 disables). release_at_s / slip_at_s / blowup_at_s: servo time (s) at which the
    ``gripper``'s grasp releases, slips ``slip_distance`` m along the object, or the physics is
    kicked to a blow-up (None: never)."""

    drop_prob: float = 0.0
    freeze_prob: float = 0.0
    delay_frames: int = 0
    depth_noise_std: float = 0.0
    hole_fraction: float = 0.0
    huge_depth_every: int = 0
    huge_depth: float = 1e30
    release_at_s: float | None = None
    slip_at_s: float | None = None
    slip_distance: float = 0.04
    blowup_at_s: float | None = None
    gripper: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop_prob", "freeze_prob", "hole_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise BadInput(f"faults.{name} must lie in [0, 1], got {value}")
        if not 0 <= self.delay_frames <= MAX_DELAY_FRAMES:
            raise BadInput(f"faults.delay_frames must lie in [0, {MAX_DELAY_FRAMES}], got {self.delay_frames}")
        if self.huge_depth_every < 0 or self.gripper < 0:
            raise BadInput("faults.huge_depth_every and faults.gripper must be >= 0")
        if not (np.isfinite(self.depth_noise_std) and self.depth_noise_std >= 0):
            raise BadInput(f"faults.depth_noise_std must be a number >= 0, got {self.depth_noise_std}")
        if not (np.isfinite(self.slip_distance) and self.slip_distance > 0):
            raise BadInput(f"faults.slip_distance must be positive, got {self.slip_distance}")
        for name in ("release_at_s", "slip_at_s", "blowup_at_s"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value >= 0):
                raise BadInput(f"faults.{name} must be a time >= 0 s or null, got {value}")
        check_number("faults.seed", self.seed, integer=True, at_least=0)
        check_number("faults.huge_depth", self.huge_depth, above=0)  # 0 or less reads as no return, not huge

    @property
    def any(self) -> bool:
        """Whether any fault is asked for."""
        return self != FaultConfig(seed=self.seed)


class FaultTarget(Protocol):
    """What a task offers for the timed faults (a simulated task implements them)."""

    def release_grasp(self, gripper: int) -> None: ...

    def slip_grasp(self, gripper: int, distance: float) -> None: ...

    def blow_up(self) -> None: ...


class FaultyCamera:
    """Camera protocol over ``camera`` with the camera faults of ``cfg``; seeded, so the same
    seed drops the same frames."""

    def __init__(self, camera: Camera, cfg: FaultConfig) -> None:
        self.camera = camera
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.injected: list[tuple[float, str]] = []
        # one stream per kind of fault, so switching one on does not change the others' draws
        streams = np.random.SeedSequence(self.cfg.seed, spawn_key=(FAULT_STREAM,)).spawn(4)
        self._drop, self._freeze, self._noise, self._holes = (np.random.default_rng(s) for s in streams)
        self._history: deque[Frame] = deque(maxlen=self.cfg.delay_frames + 1)
        self._last: Frame | None = None
        self._count = 0

    def capture(self) -> Frame:
        c = self.cfg
        self._count += 1
        self._history.append(self.camera.capture())
        frame = self._history[0]
        # each enabled fault draws on every capture, whatever the others do
        drop, freeze = self._drop.random() < c.drop_prob, self._freeze.random() < c.freeze_prob
        noise = self._noise.normal(0.0, c.depth_noise_std, frame.depth.shape) if c.depth_noise_std > 0 else None
        holes = self._holes.random(frame.depth.shape) < c.hole_fraction if c.hole_fraction > 0 else None
        if freeze and self._last is not None:
            self.injected.append((frame.stamp, "camera froze"))
            return self._last
        if drop:
            self.injected.append((frame.stamp, "frame dropped"))
            raise FrameDropped(f"camera: capture {self._count} delivered no frame")
        depth = np.array(frame.depth)
        if noise is not None:
            depth = np.where(depth > 0, depth + noise, depth)
        if holes is not None:
            depth[holes] = 0.0
        if c.huge_depth_every and self._count % c.huge_depth_every == 0:
            depth[:] = c.huge_depth
            self.injected.append((frame.stamp, f"depth {c.huge_depth:g} m on every pixel"))
        self._last = replace(frame, depth=depth)
        return self._last

    def __getattr__(self, name: str) -> Any:  # render_rgb, close, intrinsics, ... of the real camera
        return getattr(self.camera, name)


class FaultyRobot:
    """Robot protocol over ``robot`` that fires the timed faults of ``cfg`` on ``target`` once the
    servo time (robot clock minus the armed t0) reaches them."""

    def __init__(self, robot: Robot, target: FaultTarget, cfg: FaultConfig) -> None:
        self.robot = robot
        self.target = target
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.injected: list[tuple[float, str]] = []
        self._t0: float | None = None
        self._pending = {name: at for name, at in (("release", self.cfg.release_at_s),
                                                   ("slip", self.cfg.slip_at_s),
                                                   ("blowup", self.cfg.blowup_at_s)) if at is not None}

    def arm(self, t0: float) -> None:
        self._t0 = t0

    @property
    def command_space(self) -> CommandSpace:  # read through: a slip shortens the separation limit
        return self.robot.command_space

    def state(self) -> RobotState:
        return self.robot.state()

    def apply(self, u: np.ndarray, dt: float) -> None:
        if self._t0 is not None and self._pending:
            now = self.robot.state().stamp
            for name, at in list(self._pending.items()):
                if now - self._t0 >= at - 1e-9:
                    del self._pending[name]
                    self._fire(name, now)
        self.robot.apply(u, dt)

    def _fire(self, name: str, t: float) -> None:
        """Fire fault ``name`` now (robot clock ``t``)."""
        g = self.cfg.gripper
        if name == "release":
            self.target.release_grasp(g)
            self.injected.append((t, f"gripper {g} released its grasp"))
        elif name == "slip":
            self.target.slip_grasp(g, self.cfg.slip_distance)
            self.injected.append((t, f"gripper {g} slipped {self.cfg.slip_distance} m"))
        else:
            self.target.blow_up()
            self.injected.append((t, "physics kicked to a blow-up"))

    def stop(self) -> None:
        self.robot.stop()


@dataclass
class FaultyTask:
    """A Task whose camera and robot carry the faults of ``cfg``; everything else is ``task``'s."""

    task: Task
    cfg: FaultConfig
    camera: FaultyCamera = field(init=False)
    robot: FaultyRobot = field(init=False)
    _t0: float | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        timed = [n for n in ("release_at_s", "slip_at_s", "blowup_at_s") if getattr(self.cfg, n) is not None]
        missing = [m for m in ("release_grasp", "slip_grasp", "blow_up") if not hasattr(self.task, m)]
        if timed and missing:
            raise ConfigError(f"faults {timed}: task {type(self.task).__name__} cannot inject them (no {missing})")
        grasped = self.task.robot.state().grasped
        if timed and grasped is not None and self.cfg.gripper >= len(grasped):
            raise ConfigError(f"faults.gripper {self.cfg.gripper}: the robot has {len(grasped)} grippers")
        self.camera = FaultyCamera(self.task.camera, self.cfg)
        self.robot = FaultyRobot(self.task.robot, self.task, self.cfg)

    def __getattr__(self, name: str) -> Any:  # config, goal, success, object_info, ground_truth, ...
        if name in ("task", "cfg", "_t0"):
            raise AttributeError(name)
        return getattr(self.task, name)

    @property
    def injected(self) -> list[tuple[float, str]]:
        """(servo time, what) of every fault that fired; negative times fell before the servo."""
        t0 = self._t0 or 0.0
        return sorted(((t - t0, what) for t, what in self.camera.injected + self.robot.injected),
                      key=lambda e: e[0])

    def arm(self, t0: float) -> None:
        self._t0 = t0
        self.robot.arm(t0)

    def reset(self) -> None:
        self._t0 = None
        self.task.reset()
        self.camera.reset()
        self.robot.reset()

    def close(self) -> None:
        self.task.close()


def with_faults(task: Task, cfg: FaultConfig) -> Task | FaultyTask:
    """``task`` itself when ``cfg`` asks for no fault, else a FaultyTask around it."""
    return FaultyTask(task, cfg) if cfg.any else task
