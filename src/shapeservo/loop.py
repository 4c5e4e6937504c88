"""The servo loop: camera -> perception -> feature -> controller -> Safety -> robot, timed per stage.

Only Protocols are used here, so the same loop drives a simulated task or a real robot. Before
servoing, ``explore`` gathers settled random motions around the start to fit the model (001 IV-B
records 100 such samples), then the robot returns to the start.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from shapeservo.control import Controller
from shapeservo.errors import BadInput, NotFitted, ShapeServoError, SimulationDiverged, SingularJacobian
from shapeservo.features import Feature
from shapeservo.models import DeformationModel
from shapeservo.perception import Perception
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.tasks import Task, mean_vertex_error
from shapeservo.types import EpisodeLog, Percept

STAGES = ("render", "perception", "feature", "model", "control", "physics")


@dataclass(frozen=True)
class LoopConfig:
    """rate_hz: control rate. explore_*: the initial-model exploration (samples of settled random
    offsets of up to ``explore_amplitude`` m per axis). The servo stops once the task's success has
    held and at least ``min_time_s`` s have passed (``stop_on_success``), or at the task's limit."""

    rate_hz: float = 10.0
    explore_samples: int = 40
    explore_amplitude: float = 0.01
    explore_settle_s: float = 0.5
    explore_speed: float = 0.05
    return_settle_s: float = 1.0
    max_bad_frames: int = 20
    stop_on_success: bool = True
    min_time_s: float = 10.0
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise BadInput(f"loop.rate_hz must be positive, got {self.rate_hz}")
        if self.explore_samples < 2:
            raise BadInput("loop.explore_samples must be at least 2")


def observe(task: Task, perception: Perception, feature: Feature,
            timer: dict[str, float]) -> tuple[np.ndarray, Percept]:
    """Capture, perceive and read the feature, timing each stage into ``timer`` (ms).

    Returns s (m,) and the percept it was read from; raises BadInput on a bad frame."""
    t0 = time.perf_counter()
    frame = task.camera.capture()
    t1 = time.perf_counter()
    cloud = perception(frame)
    t2 = time.perf_counter()
    percept = Percept(frame=frame, cloud=cloud, gt_vertices=task.ground_truth())
    s = feature(percept)
    t3 = time.perf_counter()
    timer["render"], timer["perception"], timer["feature"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3
    s = np.asarray(s, dtype=float)
    if not np.all(np.isfinite(s)):
        raise BadInput("feature: non-finite values")
    return s, percept


def explore(task: Task, robot: Safety, read: Callable[[], np.ndarray], cfg: LoopConfig,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Settled random offsets around the current q; returns consecutive differences ds (M, m), du (M, n)."""
    q0 = robot.state().q
    qs, ss = [q0], [read()]
    for _ in range(cfg.explore_samples):
        offset = rng.uniform(-cfg.explore_amplitude, cfg.explore_amplitude, size=q0.shape)
        move_to(robot, q0 + offset, cfg.explore_speed, dt=1.0 / cfg.rate_hz)
        hold(robot, cfg.explore_settle_s, dt=1.0 / cfg.rate_hz)
        try:
            s = read()
        except BadInput:
            continue
        qs.append(robot.state().q)
        ss.append(s)
    move_to(robot, q0, cfg.explore_speed, dt=1.0 / cfg.rate_hz)
    hold(robot, cfg.return_settle_s, dt=1.0 / cfg.rate_hz)
    return np.diff(np.array(ss), axis=0), np.diff(np.array(qs), axis=0)


@dataclass
class SuccessTracker:
    """Success = ground-truth error below ``tolerance`` for ``hold_s`` without a break."""

    tolerance: float
    hold_s: float
    held_since: float | None = None
    success_time: float | None = None

    def update(self, t: float, gt_error: float) -> None:
        if not gt_error < self.tolerance:
            self.held_since = None
            return
        self.held_since = t if self.held_since is None else self.held_since
        if self.success_time is None and t - self.held_since >= self.hold_s:
            self.success_time = t


@dataclass
class Recorder:
    """Rows of one episode, turned into an EpisodeLog at the end."""

    m: int
    n: int
    rows: dict[str, list] = field(default_factory=lambda: defaultdict(list))
    latency: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in STAGES})

    def add(self, t: float, s: np.ndarray, q: np.ndarray, u: np.ndarray, vertices: np.ndarray | None,
            goal: np.ndarray | None, timer: dict[str, float]) -> float:
        """Record one tick; returns its ground-truth error (NaN without ground truth)."""
        known = vertices is not None and goal is not None
        gt = mean_vertex_error(vertices, goal) if known else np.nan
        for key, value in (("t", t), ("s", s), ("q", q), ("u", u), ("gt", gt)):
            self.rows[key].append(value)
        self.rows["gt_axis"].append(np.mean(np.abs(vertices - goal), axis=0) if known else np.full(3, np.nan))
        for k in STAGES:
            self.latency[k].append(timer.get(k, np.nan))
        return gt

    def log(self, s_goal: np.ndarray, events: list[tuple[float, str]], failure: str | None,
            info: dict) -> EpisodeLog:
        r = self.rows
        ticks = len(r["t"])
        return EpisodeLog(
            t=np.array(r["t"]), s=np.array(r["s"]).reshape(ticks, self.m), s_goal=s_goal,
            q=np.array(r["q"]).reshape(ticks, self.n), u=np.array(r["u"]).reshape(ticks, self.n),
            gt_error=np.array(r["gt"]), gt_axis_error=np.array(r["gt_axis"]).reshape(ticks, 3),
            latency_ms={k: np.array(v) for k, v in self.latency.items()},
            events=tuple(events), failure_reason=failure, info=info,
        )


def run_episode(task: Task, perception: Perception, feature: Feature, model: DeformationModel,
                controller: Controller, cfg: LoopConfig | None = None) -> EpisodeLog:
    """One servo episode on a built task; failures are recorded with their reason, never raised."""
    cfg = cfg or LoopConfig()
    dt = 1.0 / cfg.rate_hz
    robot = Safety(task.robot)
    timer: dict[str, float] = {}
    events: list[tuple[float, str]] = []
    info: dict[str, float | int | None] = {"success_time_s": None}
    recorder = Recorder(feature.dim, robot.command_space.dim)
    wall0 = time.perf_counter()
    goal_vertices = task.goal.vertices

    def read() -> np.ndarray:
        return observe(task, perception, feature, timer)[0]

    s_goal = np.zeros(feature.dim)
    try:
        s_goal = np.asarray(feature(Percept(task.goal.frame, perception(task.goal.frame), goal_vertices)), float)
        t_explore = robot.state().stamp
        ds, du = explore(task, robot, read, cfg, np.random.default_rng(cfg.seed))
        model.fit(ds, du)
        info["explore_samples"] = len(ds)
        info["explore_time_s"] = robot.state().stamp - t_explore
        t0 = robot.state().stamp
        controller.reset(read(), s_goal, 0.0)
    except ShapeServoError as exc:
        failure = "diverged" if isinstance(exc, SimulationDiverged) else f"setup: {exc}"
        events.append((0.0, f"setup: {exc}"))
        info["wall_time_s"] = time.perf_counter() - wall0
        return recorder.log(s_goal, events, failure, info)

    success = SuccessTracker(task.success.tolerance, task.success.hold_s)
    failure: str | None = None
    s_prev = q_prev = None
    bad_run = 0
    n_ticks = int(np.ceil(task.success.max_time_s * cfg.rate_hz))
    for _ in tqdm(range(n_ticks), desc="servo", unit="tick", disable=not cfg.progress, leave=False):
        state = robot.state()
        t, q = state.stamp - t0, state.q
        timer.clear()
        u = np.zeros(robot.command_space.dim)
        try:
            s = read()
            bad_run = 0
        except BadInput as exc:
            s, s_prev = np.full(len(s_goal), np.nan), None
            bad_run += 1
            events.append((t, f"bad frame: {exc}"))
            if bad_run > cfg.max_bad_frames:
                failure = "bad_frames"
                break
        if bad_run == 0:
            u = _command(model, controller, s, q, s_prev, q_prev, t, timer, events)
            s_prev, q_prev = s, q
        tp = time.perf_counter()
        try:
            sent = robot.apply(u, dt)
        except SimulationDiverged as exc:
            events.append((t, str(exc)))
            failure = "diverged"
            break
        timer["physics"] = (time.perf_counter() - tp) * 1e3
        success.update(t, recorder.add(t, s, q, sent, task.ground_truth(), goal_vertices, timer))
        if cfg.stop_on_success and success.success_time is not None and t >= cfg.min_time_s:
            break
    if failure is None and success.success_time is None:
        failure = "timeout"
    events.extend((e.time - t0, f"safety: {e.kind}") for e in robot.events)
    info["success_time_s"] = success.success_time
    info["wall_time_s"] = time.perf_counter() - wall0
    return recorder.log(s_goal, events, failure, info)


def _command(model: DeformationModel, controller: Controller, s: np.ndarray, q: np.ndarray,
             s_prev: np.ndarray | None, q_prev: np.ndarray | None, t: float, timer: dict[str, float],
             events: list[tuple[float, str]]) -> np.ndarray:
    """Update the model with the last motion, then ask the controller; a zero command (and an
    event) when the model cannot be inverted or rejects its input."""
    tm = tc = time.perf_counter()
    u = np.zeros(len(q))
    try:
        if s_prev is not None and q_prev is not None:
            model.observe(s, q, s - s_prev, q - q_prev)
        tc = time.perf_counter()
        u = controller(s, q, t, model)
    except (SingularJacobian, NotFitted, BadInput) as exc:
        events.append((t, f"zero command: {exc}"))
    timer["model"], timer["control"] = (tc - tm) * 1e3, (time.perf_counter() - tc) * 1e3
    return u
