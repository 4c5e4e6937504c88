"""Shared fixtures: an analytic plant behind the real loop, and small simulated task settings."""

from __future__ import annotations

import functools
import importlib.util
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from shapeservo.tasks import Goal, SuccessConfig
from shapeservo.types import CameraIntrinsics, CommandSpace, Frame, ObjectInfo, RobotState


@functools.cache
def benchmark_module(name: str) -> ModuleType:
    """benchmarks/<name>.py, loaded from its file (an installed package, a dependency's, also calls
    itself ``benchmarks`` and would shadow the folder)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # where dataclasses look up the module's string annotations
    spec.loader.exec_module(module)
    return module


# small, fast rope-reshape settings for closed-loop tests (results stay within the stated bounds)
SMALL_SIM = (
    "camera.width=320", "camera.height=240", "start_settle_s=2.0", "goal.settle_s=2.0",
    "loop.explore_samples=20", "loop.min_time_s=6.0",
)


class LinearPlant:
    """Robot over q (n,) whose 'object vertices' are V = base + (J_true q).reshape(V, 3)."""

    def __init__(self, J_true: np.ndarray, q0: np.ndarray, limit: float = 0.05) -> None:
        self.J_true = J_true
        self.q = q0.astype(float).copy()
        self.time = 0.0
        n = len(q0)
        self.command_space = CommandSpace("cartesian_velocity", tuple(f"q{i}" for i in range(n)),
                                          np.full(n, limit), np.full(n, -10.0), np.full(n, 10.0))
        self.sent: list[np.ndarray] = []
        self.visited: list[np.ndarray] = []  # q after every apply
        self.stops = 0

    def state(self) -> RobotState:
        return RobotState(self.q.copy(), self.time)

    def apply(self, u: np.ndarray, dt: float) -> None:
        self.sent.append(np.array(u))
        self.q = self.q + u * dt
        self.visited.append(self.q.copy())
        self.time += dt

    def stop(self) -> None:
        self.stops += 1

    def vertices(self, q: np.ndarray) -> np.ndarray:
        return (self.J_true @ q).reshape(-1, 3) + np.arange(len(self.J_true) // 3)[:, None] * [0.05, 0, 0]


def plane_frame(depth_value: float = 1.0, size: tuple[int, int] = (64, 48), stamp: float = 0.0) -> Frame:
    """A frame looking at a fronto-parallel plane at ``depth_value`` m, all pixels the object."""
    w, h = size
    depth = np.full((h, w), depth_value)
    return Frame(depth=depth, intrinsics=CameraIntrinsics.from_fovy(w, h, 45.0), T_world_cam=np.eye(4),
                 stamp=stamp, segmentation=np.ones((h, w), dtype=np.int32))


class PlaneCamera:
    """Frames of a plane stamped with ``clock.time``; ``bad`` decides per call index whether the
    depth is all NaN."""

    def __init__(self, bad=lambda i: False, clock=None) -> None:
        self.calls = 0
        self.bad = bad
        self.clock = clock

    def capture(self) -> Frame:
        i = self.calls
        self.calls += 1
        f = plane_frame(stamp=self.clock.time if self.clock is not None else 0.0)
        if self.bad(i):
            return Frame(depth=np.full_like(f.depth, np.nan), intrinsics=f.intrinsics,
                         T_world_cam=f.T_world_cam, stamp=f.stamp, segmentation=f.segmentation)
        return f


class PlantTask:
    """A Task over LinearPlant: goal = the vertices at q_goal; ground truth from the plant."""

    def __init__(self, plant: LinearPlant, q_goal: np.ndarray, camera: PlaneCamera,
                 success: SuccessConfig | None = None) -> None:
        self.config = None
        self.robot = plant
        self.camera = camera
        if camera.clock is None:
            camera.clock = plant
        self.success = success or SuccessConfig(tolerance=1e-3, hold_s=0.5, max_time_s=20.0)
        self.goal = Goal(frame=plane_frame(), vertices=plant.vertices(q_goal), q=q_goal)
        self.object_info = ObjectInfo(kind="plane")
        self.q_start = plant.q.copy()
        self.resets = 0

    def ground_truth(self) -> np.ndarray:
        return self.robot.vertices(self.robot.q)

    def reset(self) -> None:
        self.robot.q, self.robot.time = self.q_start.copy(), 0.0
        self.resets += 1

    def close(self) -> None:
        pass


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """torch on one thread in every test: its OpenMP workers spin-wait, and on 2 cores shared with
    another test worker a second thread makes each op wait for a scheduler tick (the keypoint
    network's tests took 5x longer; one fit of the enn model on 26 pairs took 11-12 s on two threads
    against 0.3-0.4 s on one, beside a two-worker bench, and its fuzz tests some 15 minutes)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
