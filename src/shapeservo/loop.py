"""The servo loop: camera -> perception -> [tracker] -> feature -> controller -> Safety -> robot,
timed per stage.

Only Protocols are used here, so the same loop drives a simulated task or a real robot. Before
servoing, ``explore`` gathers settled random motions around the start to fit the model (001 IV-B
records 100 such samples), then the robot returns to the start.

Every row of the EpisodeLog describes one instant: t, s, q and the ground-truth error are read
before the command u of that row is sent. The loop is the last line of defence: a bad frame, a
stale frame or an uninvertible model gives a zero command and an event; any other exception out
of a stage (typed or not) stops the robot and ends the episode as a failure that names the phase,
the stage and the message, with the traceback kept in the events.
"""

from __future__ import annotations

import copy
import math
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np
from tqdm import tqdm

from shapeservo.control import Controller
from shapeservo.errors import (
    BadInput,
    GraspLost,
    NotFitted,
    RobotFault,
    ShapeServoError,
    SimulationDiverged,
    SingularJacobian,
    StageFailed,
    StaleFrame,
    TrackLost,
)
from shapeservo.features import Feature
from shapeservo.models import DeformationModel
from shapeservo.perception import Perception
from shapeservo.robots.motion import MOVE_TIMEOUT_S, MOVE_TOL, hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.tasks import Task, mean_vertex_error
from shapeservo.tracking import Tracker
from shapeservo.types import (
    CommandSpace,
    EpisodeLog,
    ExplorationBatch,
    Frame,
    ObjectInfo,
    Percept,
    PointCloud,
    RobotState,
    TeachRecord,
    TeachSample,
    as_array,
    check_number,
)

STAGES = ("render", "perception", "feature", "model", "control", "physics")  # timed on every tick
SERVO_START = "servo start"  # the phase (and a recorded frame's role) of the servo's first reading
FOLLOW = "follow"  # a recorded frame's role: one the tracker followed between the exploration's readings
TRACKER_STAGE = "tracker"  # timed too when the episode has a tracker
MIN_RATE_HZ, MAX_RATE_HZ = 0.1, 10_000.0  # a control tick between 0.1 ms and 10 s
EXPLORE_STREAM = 1  # the exploration's random stream: SeedSequence(seed, spawn_key=(1,)), apart from the others
EXPLORE_DRAWS = 100  # offsets drawn for one exploration target before the last one is shrunk to fit
R = TypeVar("R")


MAX_EXPLORE_SAMPLES = 10_000  # each a settled move of half a second or more, every percept kept


@dataclass(frozen=True)
class LoopConfig:
    """rate_hz: control rate. explore_*: the initial-model exploration (samples of settled random
    offsets of up to ``explore_amplitude`` m per axis); ``explore_samples`` 0 explores nothing and
    fits neither feature nor model (a method that learns from teaching, 002's, or needs no fit).
    The servo stops once the task's success holds and at least ``min_time_s`` s have passed
    (``stop_on_success``), or at the task's limit.

    max_bad_frames: that many consecutive bad frames end the episode. max_frame_age_s: a frame
    older than this (robot clock minus frame stamp), or stamped ahead of the robot's clock by more,
    is stale. max_feature_jump_m: a feature in metres that moves more than this between
    consecutive good frames (RMS per point) is treated as a slipped grasp for that tick: zero
    command, no model update; None disables it (features in other units are not checked).
    watchdog_s: during the servo, Safety stops the robot when no command came for that long (wall
    clock); None disables it. max_estimate_age_periods: the servo's stale-estimate limit in control
    periods (003 III-D: 1.5); Safety stops the robot when the estimate behind a command is older
    (robot clock minus the stamp of the frame it was computed from); None disables it.
    learn_min_motion: the model learns from the motion since the last pair it was given once that
    motion |du| reaches this (in q's units); 0 (the default, 000 V-B) gives it every tick's. A slow
    servo's ticks each move less than a model's own ``min_motion`` (skipped: feature noise would
    swamp them), so without it a model that maps the error to small motions never learns again;
    with it, slow ticks add up to one longer secant (ds, du) whose feature change stands above the
    noise. A bad frame or a feature jump restarts the sum (the jump left out).
    """

    rate_hz: float = 10.0
    explore_samples: int = 40
    explore_amplitude: float = 0.01
    explore_settle_s: float = 0.5
    explore_speed: float = 0.05
    return_settle_s: float = 1.0
    max_bad_frames: int = 20
    max_frame_age_s: float = 0.15
    max_feature_jump_m: float | None = 0.02
    stop_on_success: bool = True
    min_time_s: float = 10.0
    watchdog_s: float | None = 5.0
    max_estimate_age_periods: float | None = None
    learn_min_motion: float = 0.0
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        positive = ("rate_hz", "explore_amplitude", "explore_speed", "max_frame_age_s")
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise BadInput(f"loop.{name} must be a positive number, got {value}")
        for name in ("explore_settle_s", "return_settle_s", "min_time_s", "learn_min_motion"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise BadInput(f"loop.{name} must be a number >= 0, got {value}")
        for name in ("max_feature_jump_m", "watchdog_s", "max_estimate_age_periods"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise BadInput(f"loop.{name} must be positive or null, got {value}")
        if not MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ:
            raise BadInput(f"loop.rate_hz must lie in [{MIN_RATE_HZ}, {MAX_RATE_HZ}] Hz, got {self.rate_hz}")
        if self.explore_samples == 1 or not 0 <= self.explore_samples <= MAX_EXPLORE_SAMPLES:
            raise BadInput(f"loop.explore_samples must be 0 (no exploration) or 2 to {MAX_EXPLORE_SAMPLES}, "
                           f"got {self.explore_samples}")
        if self.max_bad_frames < 1:
            raise BadInput(f"loop.max_bad_frames must be at least 1, got {self.max_bad_frames}")
        check_number("loop.seed", self.seed, integer=True, at_least=0)


class Observer(Protocol):
    """Sees what an episode's stages see, in order (``shapeservo run --record``): ``frame`` every
    captured frame with its role ("explore", "follow": one a tracker followed between the exploration's
    readings, "servo start", "servo"), the robot coordinate q (n,)
    the loop pairs it with (an exploration sample's settled q), the robot's clock when it was
    asked for, and why the frame gate refused it (None: accepted); ``tick`` every servo tick's
    robot clock, q (n,) and the command u (n,) Safety sent (a servo frame's clock is its tick's)."""

    def frame(self, role: str, frame: Frame, q: np.ndarray, clock: float, refused: str | None) -> None: ...

    def tick(self, stamp: float, q: np.ndarray, u: np.ndarray) -> None: ...


class FaultHooks(Protocol):
    """What the loop tells a fault injector (``shapeservo.faults``): when the servo phase starts."""

    def arm(self, t0: float) -> None: ...


def call_stage(stage: str, fn: Callable[..., R], *args: Any, tolerate: tuple[type[BaseException], ...] = ()) -> R:
    """``fn(*args)``; any exception but the ``tolerate``d ones comes out as StageFailed(stage, exc)
    (a StageFailed from a stage that ``fn`` called, as it came: it names that stage)."""
    try:
        return fn(*args)
    except (StageFailed, *tolerate):
        raise
    except Exception as exc:
        raise StageFailed(stage, exc) from exc


@dataclass
class FrameGate:
    """Rejects frames that are not fresh: not newer than the last accepted one (a frozen camera)
    or older than ``max_age_s`` on the robot's clock (a delayed one)."""

    max_age_s: float
    last_stamp: float | None = None

    def check(self, frame: Frame, now: float) -> None:
        if not np.isfinite(frame.stamp):
            raise StaleFrame(f"frame stamp {frame.stamp} is not a time")
        if frame.stamp - now > self.max_age_s:
            raise StaleFrame(f"frame stamp {frame.stamp:.3f} s lies ahead of the robot's clock {now:.3f} s")
        if self.last_stamp is not None and not frame.stamp > self.last_stamp:
            raise StaleFrame(f"frame stamp {frame.stamp:.3f} s is not newer than the last one {self.last_stamp:.3f} s")
        if now - frame.stamp > self.max_age_s:
            raise StaleFrame(f"frame is {now - frame.stamp:.3f} s old, more than {self.max_age_s} s")
        self.last_stamp = frame.stamp


@dataclass
class TrackerStage:
    """A Tracker in the loop: the first cloud after ``start()`` becomes its reference (a bad one
    is retried on the next), every cloud is then answered by it; its BadInput (a bad cloud, a
    lost track) is a bad frame, any other error StageFailed("tracker"). After a lost track
    (TrackLost) the next cloud starts it over: what it inferred of hidden parts is lost, the
    stream of answers goes on as a new sequence. ``sequence`` counts the resets, so a reader can
    tell two answers of one sequence (whose points correspond, for a tracker that keeps them)
    from answers on either side of a restart (which need not)."""

    tracker: Tracker
    started: bool = False
    sequence: int = 0

    def start(self) -> None:
        """The next cloud begins a new sequence (the goal's, then the episode's)."""
        self.started = False

    def __call__(self, cloud: PointCloud) -> PointCloud:
        if not self.started:
            call_stage(TRACKER_STAGE, self.tracker.reset, cloud, tolerate=(BadInput,))
            self.started = True
            self.sequence += 1
        try:
            tracked = call_stage(TRACKER_STAGE, self.tracker, cloud, tolerate=(BadInput,))
        except TrackLost:
            self.started = False
            raise
        if not isinstance(tracked, PointCloud):
            raise StageFailed(TRACKER_STAGE, TypeError(f"returned {type(tracked).__name__}, expected a PointCloud"))
        return tracked


def tracker_sequence(tracker: TrackerStage | None) -> int:
    """``tracker``'s sequence (``TrackerStage.sequence``) of its last answer; 0 without a tracker."""
    return 0 if tracker is None else tracker.sequence


def perceive(task: Task, perception: Perception, timer: dict[str, float], gate: FrameGate | None = None,
             now: float | None = None, tracker: TrackerStage | None = None,
             seen: Callable[[Frame, str | None], None] | None = None) -> Percept:
    """Capture, perceive and track (when there is a tracker), timing each into ``timer`` (ms);
    ``seen(frame, refused)`` after the frame gate (refused: why it refused the frame, else None).
    A bad or stale frame, or a tracker that lost the object, raises BadInput; any other failure of
    a stage raises StageFailed naming it."""
    t0 = time.perf_counter()
    frame = call_stage("camera", task.camera.capture, tolerate=(BadInput,))
    t1 = time.perf_counter()
    if gate is not None and now is not None:
        try:
            gate.check(frame, now)
        except StaleFrame as exc:
            if seen is not None:
                seen(frame, str(exc))
            raise
    if seen is not None:
        seen(frame, None)
    cloud = call_stage("perception", perception, frame, tolerate=(BadInput,))
    t2 = time.perf_counter()
    timer["render"], timer["perception"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3
    if tracker is not None:
        try:
            cloud = tracker(cloud)
        finally:  # a call that loses the track costs its time too
            timer[TRACKER_STAGE] = (time.perf_counter() - t2) * 1e3
    return Percept(frame=frame, cloud=cloud, gt_vertices=call_stage("task", task.ground_truth))


def observe(task: Task, perception: Perception, feature: Feature, timer: dict[str, float],
            gate: FrameGate | None = None, now: float | None = None,
            tracker: TrackerStage | None = None,
            seen: Callable[[Frame, str | None], None] | None = None) -> tuple[np.ndarray, Percept]:
    """``perceive``, then read the feature (timed too): s (m,) and the percept it was read from."""
    percept = perceive(task, perception, timer, gate, now, tracker, seen)
    t0 = time.perf_counter()
    s = read_feature(feature, percept, tolerate=(BadInput,))
    timer["feature"] = (time.perf_counter() - t0) * 1e3
    return s, percept


def as_output(stage: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A stage's output as a float array of ``shape``; StageFailed(stage) when it is not one (a
    stage returning text or the wrong size is a bug, not a bad frame)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError) as exc:
        raise StageFailed(stage, exc) from exc
    if arr.shape != shape:
        raise StageFailed(stage, BadInput(f"returned shape {arr.shape}, expected {shape}"))
    return arr


def read_feature(feature: Feature, percept: Percept, tolerate: tuple[type[BaseException], ...] = ()) -> np.ndarray:
    """s (m,) of ``percept``; a non-finite s is a BadInput (a bad frame), a malformed one StageFailed."""
    s = as_output("feature", call_stage("feature", feature, percept, tolerate=tolerate), (feature.dim,))
    if not np.all(np.isfinite(s)):
        raise BadInput(f"feature: non-finite values in {s}")
    return s


def perceive_goal(perception: Perception, frame: Frame, vertices: np.ndarray | None,
                  tracker: TrackerStage | None, path: Sequence[Frame] = ()) -> tuple[Percept, list[str]]:
    """The goal's percept: its frame perceived and, with a tracker, tracked as a sequence of its
    own (the goal was recorded apart from the episode): from the first of the frames of its
    ``path`` (``Goal.path``) to the goal's; the tracker then starts over. A frame of the path that
    is bad or loses the track is passed over, as the loop passes over a bad frame; a track lost on
    the goal's frame itself, in a sequence the path began, starts over on it (a sequence of one, as
    a goal without a path), and one lost on a sequence the goal's frame began is raised (a retry
    would repeat it). The path is perceived by a copy of ``perception``, so its random draws (a
    random resampling) are the same with a tracker as without. Also returns what happened so
    (event texts; none without a tracker)."""
    notes: list[str] = []
    if tracker is not None:
        missed = 0
        on_path = copy.deepcopy(perception)  # the path's draws leave the goal's and the episode's alone
        for seen in path:
            try:
                tracker(call_stage("perception", on_path, seen, tolerate=(BadInput,)))
            except BadInput:
                missed += 1
        if missed:
            notes.append(f"goal: the tracker passed over {missed} of the {len(path)} frames of the goal's path "
                         "(bad, or the track lost)")
    cloud = call_stage("perception", perception, frame)
    if tracker is None:
        return Percept(frame, cloud, vertices), notes
    fresh = not tracker.started  # no path, or the track lost on its last frames: a sequence of one already
    try:
        try:
            tracked = tracker(cloud)
        except TrackLost:
            if fresh:
                raise  # starting over would repeat the same call
            notes.append("goal: the track was lost on the goal's frame; its cloud is a sequence of one frame")
            tracked = tracker(cloud)
    finally:
        tracker.start()  # the episode's first cloud is the next reference
    return Percept(frame, tracked, vertices), notes


def perceive_teaching(perception: Perception, records: tuple[TeachRecord, ...]) -> list[TeachSample]:
    """What a task taught (002 III: known forces and the frames of the shapes before and after),
    perceived into the clouds a teach-and-transfer model learns from."""
    return [TeachSample(r.forces, call_stage("perception", perception, r.initial),
                        call_stage("perception", perception, r.final)) for r in records]


def given_goal(feature: Feature, s: Any) -> np.ndarray:
    """A goal given as its feature s: (feature.dim,) finite numbers, else BadInput."""
    try:
        return as_array("goal feature s", s, (feature.dim,), finite=True)
    except BadInput as exc:
        raise BadInput(f"{exc} (the goal file's feature must be the run's feature, of {feature.dim} components)") \
            from exc


def exploration_batch(feature: Feature, percepts: list[Percept], qs: list[np.ndarray],
                      events: list[tuple[float, str]]) -> ExplorationBatch:
    """The settled (s, q) of the exploration, read with the fitted feature; a sample whose
    feature cannot be read is left out with an event (its neighbours still pair up)."""
    kept_s, kept_q = [], []
    for percept, q in zip(percepts, qs):
        try:
            kept_s.append(read_feature(feature, percept, tolerate=(BadInput,)))
            kept_q.append(q)
        except BadInput as exc:
            events.append((percept.frame.stamp, f"bad frame (explore): {exc}"))
    if len(kept_s) < 2:
        raise BadFrames(f"{len(kept_s)} readable exploration samples, need at least 2")
    return ExplorationBatch(s=np.array(kept_s), q=np.array(kept_q))


def check_state(state: RobotState) -> None:
    """Raise GraspLost when the robot reports a gripper that no longer holds the object, and
    StageFailed("robot") when its state is not finite (Safety then refuses to move it)."""
    if not (np.all(np.isfinite(state.q)) and (state.q_target is None or np.all(np.isfinite(state.q_target)))):
        raise StageFailed("robot", BadInput(f"non-finite robot state q={state.q}, q_target={state.q_target}"))
    if state.grasped is not None and not all(state.grasped):
        lost = [i for i, g in enumerate(state.grasped) if not g]
        raise GraspLost(f"gripper(s) {lost} report no grasp at t={state.stamp:.3f} s")


def predicted_change(model: DeformationModel, s: np.ndarray, q: np.ndarray, du: np.ndarray) -> np.ndarray:
    """The feature change J(s, q) du (m,) that a Jacobian model predicts for the motion du (n,);
    its refusals as ShapeServoError, any other error in it as StageFailed("model")."""
    return call_stage("model", lambda: np.asarray(model.jacobian(s, q), float) @ du, tolerate=(ShapeServoError,))


def unexplained_motion(model: DeformationModel, s: np.ndarray, q: np.ndarray, s_prev: np.ndarray | None,
                       q_prev: np.ndarray | None, point_dim: int) -> float:
    """RMS per point of the feature change since the last good frame that the robot's own motion
    does not explain: ds - J du for a Jacobian model (ds when it has no Jacobian yet), 0 without
    a previous frame. A slipped grasp moves the object with the robot still; a fast but normal
    motion moves it as J predicts."""
    if s_prev is None or q_prev is None:
        return 0.0
    ds, du = s - s_prev, q - q_prev
    predicted: np.ndarray | float = 0.0
    if hasattr(model, "jacobian"):
        try:
            predicted = predicted_change(model, s_prev, q_prev, du)
        except ShapeServoError:  # not fitted, singular, a fault in it: nothing to predict with
            predicted = 0.0
    residual = ds - predicted
    return point_rms(residual, point_dim) if np.all(np.isfinite(residual)) else point_rms(ds, point_dim)


class MotionSum:
    """The motion a model has not yet learnt from (LoopConfig.learn_min_motion): from the (s, q)
    where it began to the latest, handed over once |du| reaches ``min_motion`` (0: every step)."""

    def __init__(self, min_motion: float) -> None:
        self.min_motion = min_motion
        self._start: tuple[np.ndarray, np.ndarray] | None = None

    def restart(self, s: np.ndarray | None = None, q: np.ndarray | None = None) -> None:
        """Begin the next motion at (s, q), or (None) at the next call of :meth:`motion`."""
        self._start = None if s is None or q is None else (s, q)

    def motion(self, s: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(ds (m,), du (n,)) from the start to (s, q) when |du| >= ``min_motion``, (s, q) then
        starting the next; None while it is shorter, or when there was no start (then (s, q) is)."""
        if self._start is None:
            self._start = (s, q)
            return None
        s0, q0 = self._start
        if float(np.linalg.norm(q - q0)) < self.min_motion:
            return None
        self._start = (s, q)
        return s - s0, q - q0


def point_rms(delta: np.ndarray, point_dim: int) -> float:
    """RMS over points of the norm of ``delta`` (m,) split into points of ``point_dim`` components."""
    return float(np.sqrt(np.mean(np.sum(delta.reshape(-1, point_dim) ** 2, axis=1))))


@dataclass
class SuccessTracker:
    """Success = ground-truth error below ``tolerance`` without a break for at least ``hold_s`` up
    to the latest update. ``success_time`` is the start of that last stretch (None otherwise): an
    error that leaves the tolerance clears it, so success always describes the episode's end."""

    tolerance: float
    hold_s: float
    held_since: float | None = None
    last_time: float | None = None

    def update(self, t: float, gt_error: float) -> None:
        self.last_time = t
        if not gt_error < self.tolerance:  # NaN (no ground truth) is never inside
            self.held_since = None
        elif self.held_since is None:
            self.held_since = t

    @property
    def success_time(self) -> float | None:
        if self.held_since is None or self.last_time is None:
            return None
        # ticks are sums of dt: compare with a tolerance, or 2.3 - 0.3 >= 2.0 fails
        return self.held_since if self.last_time - self.held_since >= self.hold_s - 1e-9 else None


@dataclass
class Recorder:
    """Rows of one episode, turned into an EpisodeLog at the end."""

    m: int
    n: int
    point_dim: int = 1
    unit: str = ""
    ordered: bool = True
    stages: tuple[str, ...] = STAGES
    rows: dict[str, list] = field(default_factory=lambda: defaultdict(list))
    latency: dict[str, list[float]] = field(init=False)

    def __post_init__(self) -> None:
        self.latency = {k: [] for k in self.stages}

    def add(self, t: float, s: np.ndarray, q: np.ndarray, u: np.ndarray, gt: float,
            gt_axis: np.ndarray, timer: dict[str, float], funnel: np.ndarray | None = None) -> None:
        """Record one tick: the state at ``t`` and the command ``u`` sent from it; ``funnel``
        (2, m) the controller's error bounds at ``t``, given on every tick or on none."""
        for key, value in (("t", t), ("s", s), ("q", q), ("u", u), ("gt", gt), ("gt_axis", gt_axis)):
            self.rows[key].append(value)
        if funnel is not None:
            self.rows["funnel"].append(funnel)
        for k in self.stages:
            self.latency[k].append(timer.get(k, np.nan))

    def log(self, s_goal: np.ndarray, events: list[tuple[float, str]], failure: str | None,
            info: dict) -> EpisodeLog:
        r = self.rows
        ticks = len(r["t"])
        funnel = np.array(r["funnel"]).reshape(ticks, 2, self.m) if r.get("funnel") else None
        return EpisodeLog(
            t=np.array(r["t"]), s=np.array(r["s"]).reshape(ticks, self.m), s_goal=s_goal,
            q=np.array(r["q"]).reshape(ticks, self.n), u=np.array(r["u"]).reshape(ticks, self.n),
            gt_error=np.array(r["gt"]), gt_axis_error=np.array(r["gt_axis"]).reshape(ticks, 3),
            latency_ms={k: np.array(v) for k, v in self.latency.items()},
            events=tuple(events), failure_reason=failure, info=info,
            feature_point_dim=self.point_dim, feature_unit=self.unit, funnel=funnel, feature_ordered=self.ordered,
        )


def ground_truth_error(task: Task) -> tuple[float, np.ndarray]:
    """Mean vertex error (m) and mean absolute error per world axis (3,) now; NaN without ground truth."""
    vertices, goal = call_stage("task", task.ground_truth), task.goal.vertices
    if vertices is None or goal is None:
        return np.nan, np.full(3, np.nan)
    return mean_vertex_error(vertices, goal), np.mean(np.abs(vertices - goal), axis=0)


def funnel_bounds(controller: Controller, t: float) -> np.ndarray | None:
    """(2, m) the controller's error bounds (lower, upper) at servo time t, None without a funnel."""
    funnel = getattr(controller, "funnel", None)
    return None if funnel is None else np.array(call_stage("control", funnel, t), dtype=float)


def explore_target(space: CommandSpace, q0: np.ndarray, amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """q0 (n,) plus a uniform offset of up to ``amplitude`` per axis that ``space`` admits: each
    axis drawn within the box, redrawn while the separation limit refuses it, and, should every
    draw be refused, the last offset halved until it fits (q0 itself the last resort). From a q0
    outside the space the offset is taken as drawn (Safety then limits the motion)."""
    if not space.contains(q0):
        return q0 + rng.uniform(-amplitude, amplitude, size=q0.shape)
    low = np.maximum(-amplitude, space.position_lower - q0)
    high = np.minimum(amplitude, space.position_upper - q0)
    offset = np.zeros_like(q0)
    for _ in range(EXPLORE_DRAWS):
        offset = rng.uniform(low, high)
        if space.contains(q0 + offset):
            return q0 + offset
    for _ in range(EXPLORE_DRAWS):
        offset = offset / 2
        if space.contains(q0 + offset):
            return q0 + offset
    return q0


@dataclass
class Episode:
    """The state of one running episode: its stages, clock, events and rows."""

    task: Task
    perception: Perception
    feature: Feature
    model: DeformationModel
    controller: Controller
    cfg: LoopConfig
    robot: Safety
    gate: FrameGate
    recorder: Recorder
    tracker: TrackerStage | None = None
    observer: Observer | None = None
    events: list[tuple[float, str]] = field(default_factory=list)  # (robot clock, text)
    timer: dict[str, float] = field(default_factory=dict)
    t0: float = 0.0  # robot clock at the episode's start, then at the servo's start
    last_stamp: float = float("nan")  # the robot clock at the last state read
    last_target: np.ndarray | None = None  # the robot's q_target at this tick (a hand's force setpoints)
    captured_at: float = -math.inf  # the robot clock at the last capture

    @property
    def dt(self) -> float:
        return 1.0 / self.cfg.rate_hz

    def state(self) -> RobotState:
        state = call_stage("robot", self.robot.state)
        self.last_stamp = state.stamp
        return state

    def clock(self) -> float:
        """The robot's clock (s) for an event's time; when the robot cannot tell (a real robot
        after a fault), its clock at the last state read (NaN before any)."""
        try:
            return self.robot.state().stamp
        except Exception:  # an event's time must not hide the failure being recorded
            return self.last_stamp

    def servo_events(self) -> list[tuple[float, str]]:
        """Every event (the loop's and Safety's) on the servo clock, t - t0: negative before the servo."""
        events = self.events + [(e.time, f"safety: {e.kind}: {e.detail}") for e in self.robot.events]
        return sorted(((round(t - self.t0, 9), text) for t, text in events), key=lambda e: e[0])

    def seen(self, role: str, q: np.ndarray, clock: float) -> Callable[[Frame, str | None], None] | None:
        """The observer's frame hook for a capture of ``role`` paired with q (n,) at the robot's
        ``clock``; None without an observer."""
        observer = self.observer
        return None if observer is None else lambda frame, refused: observer.frame(role, frame, q, clock, refused)

    def read(self, state: RobotState | None = None, role: str = "servo") -> tuple[np.ndarray, float]:
        """One feature reading s (m,) from a fresh frame (BadInput on a bad or stale one) and that
        frame's stamp (robot clock, s); ``state``: the robot's, when the caller has just read it."""
        state = self.state() if state is None else state
        self.captured_at = state.stamp
        s, percept = observe(self.task, self.perception, self.feature, self.timer, self.gate, state.stamp,
                             self.tracker, self.seen(role, state.q, state.stamp))
        return s, percept.frame.stamp

    def settled(self, phase: str, read: Callable[[], R]) -> R:
        """``read()`` during setup: a bad frame is an event, then the robot holds one tick and the
        camera is asked again, up to ``max_bad_frames`` times (the servo phase's tolerance)."""
        for attempt in range(self.cfg.max_bad_frames):
            try:
                return read()
            except BadInput as exc:
                self.events.append((self.clock(), f"bad frame ({phase}): {exc}"))
                if attempt + 1 < self.cfg.max_bad_frames:
                    call_stage("robot", hold, self.robot, self.dt, self.dt)
        raise BadFrames(f"{self.cfg.max_bad_frames} consecutive bad frames during {phase}")

    def read_settled(self, phase: str) -> tuple[np.ndarray, float]:
        return self.settled(phase, lambda: self.read(role=phase))

    def following(self) -> tuple[Callable[[], None] | None, list[int]]:
        """With a tracker, ``each`` for the exploration's motions: every tick's frame (role
        FOLLOW) is tracked and dropped, so the tracker follows the object through each offset
        instead of meeting it an offset (up to two amplitudes per axis) away. A tick at the robot
        clock of the last capture (a reading just taken) and a frame the gate finds stale are
        skipped; frames that are bad or lose track are counted in the list's one entry. (None,
        [0]) without a tracker. They are perceived by a copy of the perception, so a random
        resampling draws for the readings what it draws without a tracker (a camera's own depth
        noise, drawn at each capture, does go on through them). On a real robot each exploration
        tick then carries a capture and the tracker, as a servo tick does."""
        missed = [0]
        if self.tracker is None:
            return None, missed
        between = copy.deepcopy(self.perception)  # its draws leave the readings' alone, as without a tracker

        def follow() -> None:
            state = self.state()
            if state.stamp <= self.captured_at:
                return
            self.captured_at = state.stamp
            try:
                perceive(self.task, between, {}, self.gate, state.stamp, self.tracker,
                         self.seen(FOLLOW, state.q, state.stamp))
            except StaleFrame:
                return
            except BadInput:
                missed[0] += 1
        return follow, missed

    def explore(self, rng: np.random.Generator) -> tuple[list[Percept], list[np.ndarray]]:
        """Settled random offsets around the current q: the percept and q (n,) at the start and
        after each offset, then back to the start (a tracker follows every tick in between,
        ``following``). Features are read after the feature's fit."""
        cfg, robot = self.cfg, self.robot
        q0 = self.state().q
        follow, missed = self.following()

        def perceived(q: np.ndarray) -> Callable[[], Percept]:
            def capture() -> Percept:
                now = self.captured_at = self.state().stamp
                return perceive(self.task, self.perception, self.timer, self.gate, now, self.tracker,
                                self.seen("explore", q, now))
            return capture

        qs, percepts = [q0], [self.settled("explore", perceived(q0))]
        first = last = tracker_sequence(self.tracker)  # the first reading's
        try:
            for _ in range(cfg.explore_samples):
                target = explore_target(robot.command_space, q0, cfg.explore_amplitude, rng)
                call_stage("robot", move_to, robot, target, cfg.explore_speed, self.dt, MOVE_TOL, MOVE_TIMEOUT_S,
                           "target", follow)
                call_stage("robot", hold, robot, cfg.explore_settle_s, self.dt, follow)
                state = self.state()
                check_state(state)
                qs.append(state.q)
                percepts.append(self.settled("explore", perceived(state.q)))
                last = tracker_sequence(self.tracker)  # the last reading's
            call_stage("robot", move_to, robot, q0, cfg.explore_speed, self.dt, MOVE_TOL, MOVE_TIMEOUT_S, "measured",
                       follow)
            call_stage("robot", hold, robot, cfg.return_settle_s, self.dt, follow)
        finally:  # also when the exploration fails: the misses may say why
            if missed[0]:
                self.events.append((self.clock(), f"exploration: {missed[0]} frames followed between readings were "
                                                  "bad or lost track"))
            if last != first:  # a restart after the last reading (on the way back) spans no two readings
                self.events.append((self.clock(), f"exploration: the tracker started over {last - first} times "
                                                  "between readings (its tracks were lost), so its readings span "
                                                  "sequences whose points need not correspond"))
        return percepts, qs

    def command(self, s: np.ndarray, q: np.ndarray, motion: tuple[np.ndarray, np.ndarray] | None,
                t: float) -> np.ndarray:
        """Update the model with ``motion`` (ds (m,), du (n,)) ending at (s, q) (None: no update), then
        ask the controller at servo time ``t``; a zero command (and an event) when the model cannot
        be inverted or rejects its input."""
        tm = tc = time.perf_counter()
        u = self.robot.command_space.hold(self.last_target)
        tolerated = (SingularJacobian, NotFitted, BadInput)
        try:
            if motion is not None:
                call_stage("model", self.model.observe, s, q, *motion, tolerate=tolerated)
            tc = time.perf_counter()
            u = as_output("control", call_stage("control", self.controller, s, q, t, self.model, tolerate=tolerated),
                          q.shape)
        except tolerated as exc:
            self.events.append((self.t0 + t, f"zero command: {exc}"))
            u = self.robot.command_space.hold(self.last_target)
        self.timer["model"], self.timer["control"] = (tc - tm) * 1e3, (time.perf_counter() - tc) * 1e3
        return u


def fit_on_exploration(task: Task, perception: Perception, feature: Feature, cfg: LoopConfig, robot: Safety,
                       seed: int, tracker: TrackerStage | None = None) -> None:
    """Fit a learned ``feature`` on the loop's exploration of ``seed`` (its EXPLORE_STREAM: the
    same offsets an episode of that seed explores), without a model or controller; the robot is
    left where the exploration ends (back at its start) for the caller to reset the task. A
    ``tracker`` answers every cloud and follows every tick, as in an episode. What the Gymnasium
    env and the benchmarks that rebuild an episode share."""
    episode = Episode(task, perception, feature, None, None, cfg, robot,  # type: ignore[arg-type]
                      FrameGate(cfg.max_frame_age_s), Recorder(1, robot.command_space.dim), tracker)
    percepts, _ = episode.explore(np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(EXPLORE_STREAM,))))
    feature.fit(percepts)


class BadFrames(ShapeServoError):
    """Too many consecutive bad frames."""


def _failure_reason(phase: str, exc: ShapeServoError) -> str:
    """The failure_reason of an episode ended by ``exc``: "diverged", "bad_frames", "grasp_lost",
    "robot_fault: <message>" (a real robot's protective stop and the like), or
    "<phase>/<stage>: <error>: <message>"."""
    error = exc.error if isinstance(exc, StageFailed) else exc
    if isinstance(error, RobotFault):
        return f"robot_fault: {error}"
    if isinstance(error, SimulationDiverged):
        return "diverged"
    if isinstance(error, BadFrames):
        return "bad_frames"
    if isinstance(error, GraspLost):
        return "grasp_lost"
    return f"{phase}/{exc}" if isinstance(exc, StageFailed) else f"{phase}: {type(exc).__name__}: {exc}"


def _feature_facts(feature: Feature) -> tuple[int, int, str, bool]:
    """(dim, point_dim, unit, ordered) of ``feature``, what an episode's log records of it."""
    return (int(feature.dim), int(feature.point_dim), str(feature.unit), bool(getattr(feature, "ordered", True)))


def run_episode(task: Task, perception: Perception, feature: Feature, model: DeformationModel,
                controller: Controller, cfg: LoopConfig | None = None,
                faults: FaultHooks | None = None, tracker: Tracker | None = None,
                observer: Observer | None = None) -> EpisodeLog:
    """One servo episode on a built task; failures are recorded with their reason, never raised.

    The task is reset to its start, the stages are reset with the task's object facts, the model is
    fitted on the exploration, then the servo runs until success has held (after ``min_time_s``)
    or the task's time limit. The robot is stopped on every exit path.

    A ``tracker`` answers every cloud before the feature reads it: the goal's cloud as a sequence
    of its own (the goal was recorded apart from the episode; from its path's first frame when the
    task kept them), then the episode's clouds from the exploration's first on, so goal and live
    clouds reach the feature processed alike. An ``observer`` sees every captured frame and servo
    tick (``Observer``)."""
    cfg = cfg or LoopConfig()
    info: dict[str, Any] = {"success_time_s": None}
    wall0 = time.perf_counter()
    try:
        robot = Safety(task.robot)  # its watchdog is armed when the servo starts
        dims = call_stage("feature", lambda: _feature_facts(feature))
        stages = STAGES if tracker is None else (*STAGES, TRACKER_STAGE)
        ep = Episode(task, perception, feature, model, controller, cfg, robot, FrameGate(cfg.max_frame_age_s),
                     Recorder(dims[0], robot.command_space.dim, *dims[1:], stages=stages),
                     None if tracker is None else TrackerStage(tracker), observer)
        success = SuccessTracker(task.success.tolerance, task.success.hold_s)
    except Exception as exc:  # not even an episode to run: a log that says why
        error = exc if isinstance(exc, StageFailed) else StageFailed("setup", exc)
        events = [(0.0, f"setup: {error}"), (0.0, f"traceback:\n{error.traceback}")]
        try:
            task.robot.stop()
        except Exception as stop_exc:
            events.append((0.0, f"stop failed: {type(stop_exc).__name__}: {stop_exc}"))
        info["wall_time_s"] = time.perf_counter() - wall0
        try:  # the feature's own error name where it can say it (a bench's table then has no stray column)
            facts = _feature_facts(feature)[1:]
        except Exception:
            facts = ()
        return Recorder(0, 0, *facts).log(np.zeros(0), events, _failure_reason("setup", error), info)
    s_goal = np.zeros(ep.recorder.m)
    phase, failure = "setup", None
    try:
        call_stage("task", task.reset)
        ep.t0 = ep.state().stamp
        object_info: ObjectInfo = task.object_info
        call_stage("perception", lambda: perception.reset(object_info))
        call_stage("feature", lambda: feature.reset(object_info))
        phase = "goal"
        goal = task.goal
        goal_percept = None
        if goal.frame is not None:
            goal_percept, notes = perceive_goal(perception, goal.frame, goal.vertices, ep.tracker, goal.path)
            ep.events.extend((ep.clock(), note) for note in notes)
        teaching = getattr(task, "teaching", None)
        if teaching and hasattr(model, "teach"):
            phase = "teach"
            samples = perceive_teaching(perception, tuple(teaching))
            call_stage("model", model.teach, samples)
        phase = "explore"
        t_explore = ep.state().stamp
        if cfg.explore_samples:
            percepts, qs = ep.explore(np.random.default_rng(np.random.SeedSequence(cfg.seed,
                                                                                  spawn_key=(EXPLORE_STREAM,))))
            call_stage("feature", feature.fit, percepts)  # a learned feature (PCA of 000 IV-B) fits here
        phase = "goal"
        s_goal = read_feature(feature, goal_percept) if goal_percept is not None else given_goal(feature, goal.s)
        phase = "explore"
        if cfg.explore_samples:
            batch = exploration_batch(feature, percepts, qs, ep.events)
            call_stage("model", model.fit, batch)
        info["explore_samples"] = len(batch.ds) if cfg.explore_samples else 0
        info["explore_time_s"] = ep.state().stamp - t_explore
        phase = "servo"
        s0, stamp0 = ep.read_settled(SERVO_START)
        ep.t0 = ep.state().stamp
        call_stage("control", controller.reset, s0, s_goal, 0.0)
        robot.watchdog_s = cfg.watchdog_s
        periods = cfg.max_estimate_age_periods
        robot.max_estimate_age_s = None if periods is None else periods / cfg.rate_hz
        if faults is not None:
            faults.arm(ep.t0)
        _servo(ep, s_goal, success, (s0, stamp0))
        if success.success_time is not None and hasattr(task, "after_success"):
            phase = "after success"  # a task's last act once its shape is reached (001's scarf descends)
            info["after_success"] = call_stage("task", task.after_success, robot)
        if hasattr(task, "final_metrics"):
            phase = "evaluation"  # measures of the final shape only the task can take (002's Chamfer)
            info["task_metrics"] = call_stage("task", task.final_metrics)
    except Exception as exc:  # the last line of defence: whatever a stage did, the episode is recorded
        error = exc if isinstance(exc, ShapeServoError) else StageFailed("loop", exc)
        failure = _failure_reason(phase, error)
        ep.events.append((ep.clock(), f"{phase}: {error}"))
        if isinstance(error, StageFailed):
            ep.events.append((ep.clock(), f"traceback:\n{error.traceback}"))
        del error  # its traceback holds this frame: the stages (a tracker's worker process) would wait for gc
    finally:
        try:
            robot.close()  # stops the robot
        except Exception as exc:  # a robot that cannot be stopped: say so, keep the log
            failure = failure or f"stop/robot: {type(exc).__name__}: {exc}"
            ep.events.append((ep.clock(), f"stop failed: {type(exc).__name__}: {exc}"))
    if failure is None and success.success_time is None:
        failure = "timeout"
    info["success_time_s"] = success.success_time if failure is None else None
    info["wall_time_s"] = time.perf_counter() - wall0
    return ep.recorder.log(s_goal, ep.servo_events(), failure, info)


def _servo(ep: Episode, s_goal: np.ndarray, success: SuccessTracker, first: tuple[np.ndarray, float]) -> None:
    """The servo ticks until success has held past ``min_time_s`` or the task's time limit (robot
    clock). The first tick uses ``first``, s0 (m,) and its frame's stamp, read at the same instant
    for the controller's reset. Each command goes to Safety with the stamp of the frame it was
    computed from (its stale-estimate check); a tick without a good frame holds, with no stamp, and
    so does the first tick after the tracker started over (its answer begins a new sequence, which
    no motion check or learnt pair may span)."""
    cfg, robot, task = ep.cfg, ep.robot, ep.task
    point_dim = ep.recorder.point_dim
    # a set of points (a cloud) has no per-point motion to check
    jump_limit = cfg.max_feature_jump_m if ep.recorder.unit == "m" and ep.recorder.ordered else None
    s_prev = q_prev = None  # the last good frame's
    sequence = tracker_sequence(ep.tracker)  # of the last good frame (the servo's start's first)
    learning = MotionSum(cfg.learn_min_motion)
    pending: tuple[np.ndarray, float] | None = first
    bad_run = 0
    n_ticks = int(np.ceil(task.success.max_time_s * cfg.rate_hz - 1e-9))
    for _ in tqdm(range(n_ticks), desc="servo", unit="tick", disable=not cfg.progress, leave=False):
        state = ep.state()
        t, q = round(state.stamp - ep.t0, 9), state.q  # sums of physics steps: drop their rounding noise
        if t >= task.success.max_time_s - 1e-9:
            break
        check_state(state)
        if pending is None:
            ep.timer.clear()
        gt, gt_axis = ground_truth_error(task)
        ep.last_target = state.q_target
        u = robot.command_space.hold(state.q_target)  # a skipped tick holds still (and a hand's forces)
        stamp: float | None = None  # of the frame u is computed from; a bad frame's hold needs none
        try:
            s, stamp = ep.read(state) if pending is None else pending
            pending = None
            bad_run = 0
        except BadInput as exc:
            s, s_prev = np.full(len(s_goal), np.nan), None
            learning.restart()
            bad_run += 1
            ep.events.append((state.stamp, f"bad frame: {exc}"))
            if bad_run >= cfg.max_bad_frames:
                raise BadFrames(f"{bad_run} consecutive bad frames") from exc
        if bad_run == 0:
            jump = unexplained_motion(ep.model, s, q, s_prev, q_prev, point_dim) if jump_limit is not None else 0.0
            if tracker_sequence(ep.tracker) != sequence:  # s is of another sequence than the frames before it
                sequence = tracker_sequence(ep.tracker)
                ep.events.append((state.stamp, "tracker restarted: its answers begin a new sequence (the last track "
                                               "was lost); holding this tick, model not updated"))
                learning.restart(s, q)
            elif jump_limit is not None and jump > jump_limit:
                ep.events.append((state.stamp, f"feature jump: {jump:.4g} m per point in one tick that the robot's "
                                               f"motion does not explain (limit {jump_limit} m); holding, model "
                                               "not updated"))
                learning.restart(s, q)  # the next motion is learnt from here, the jump left out
            else:
                u = ep.command(s, q, learning.motion(s, q), t)
            s_prev, q_prev = s, q
        tp = time.perf_counter()
        sent = call_stage("robot", robot.apply, u, ep.dt, stamp)
        ep.timer["physics"] = (time.perf_counter() - tp) * 1e3
        if ep.observer is not None:
            ep.observer.tick(state.stamp, q, sent)
        ep.recorder.add(t, s, q, sent, gt, gt_axis, ep.timer, funnel_bounds(ep.controller, t))
        success.update(t, gt)
        if cfg.stop_on_success and success.success_time is not None and t >= cfg.min_time_s:
            break
