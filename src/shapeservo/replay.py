"""Perception, tracking, feature and model, open loop, over a recorded session (``shapeservo replay``).

The frames go through the stages in the order the loop captured them, each to the use the loop
made of it (``recording.py``'s roles): the goal's frame first (a tracker's sequence of its own,
from the first frame of the goal's path when the task kept one),
then the exploration's frames, on which a learned feature fits and from which the model fits (the
frames a tracker followed between them go through perception, a copy of it as in the loop, and
the tracker alone), then
the servo's start and its ticks; a frame the loop's frame gate refused is a bad frame here too. So
a session replayed with the stages it ran with reads the live run's features exactly; other
stages read what they would have seen on the same frames. The model learns online from the
recorded motions (its observe of every tick) and, when it is a Jacobian model, says how well it
predicted each tick's feature change before seeing it.
"""

from __future__ import annotations

import copy
import json
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from shapeservo.builder import Method, ResolvedRun, build, recorded
from shapeservo.config import from_dict
from shapeservo.errors import (
    BadInput,
    ConfigError,
    CorruptFile,
    NotFitted,
    ShapeServoError,
    SingularJacobian,
    StageFailed,
)
from shapeservo.loop import (
    FOLLOW,
    SERVO_START,
    TRACKER_STAGE,
    LoopConfig,
    MotionSum,
    TrackerStage,
    call_stage,
    exploration_batch,
    given_goal,
    perceive_goal,
    predicted_change,
    read_feature,
)
from shapeservo.offline.files import atomic_path, output_folder, write_text_atomic
from shapeservo.perception import Perception
from shapeservo.recording import RUN_TOPIC, FrameEntry, Session, exactly, read_session
from shapeservo.robots.rosbag import RosbagCamera, to_ns
from shapeservo.types import Frame, Percept


@dataclass
class Replay:
    """What a replay read: per servo tick t (T,) s on the servo clock, s (T, m) (NaN where the
    frame was bad), q and u (T, n) as recorded, model_error (T,) |J ds_predicted - ds| (NaN where
    there was nothing to predict or no Jacobian); s_goal (m,); ms: per stage, the time (ms) of
    every call; events: (the robot's clock, text)."""

    run: ResolvedRun
    t: np.ndarray
    s: np.ndarray
    s_goal: np.ndarray
    q: np.ndarray
    u: np.ndarray
    model_error: np.ndarray
    ms: dict[str, list[float]]
    events: list[tuple[float, str]]


class _Stages:
    """The replayed run's perception, tracker, feature and model, each call timed."""

    def __init__(self, run: ResolvedRun, session: Session) -> None:
        self.perception, self.feature = build(run, "perception"), build(run, "feature")
        self.model = build(run, "model")
        tracker = build(run, "tracker")
        self.tracker = None if tracker is None else TrackerStage(tracker)
        self.ms: dict[str, list[float]] = defaultdict(list)
        info = session.object_info
        call_stage("perception", lambda: self.perception.reset(info))
        call_stage("feature", lambda: self.feature.reset(info))

    def timed(self, stage: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """``fn(*args, **kwargs)``, its time (ms) kept under ``stage``."""
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.ms[stage].append((time.perf_counter() - t0) * 1e3)

    def percept(self, frame: Frame, perception: Perception | None = None) -> Percept:
        """Perceive (by ``perception``, else the run's) and track one frame; BadInput on a bad one,
        as in the loop."""
        perception = self.perception if perception is None else perception
        cloud = self.timed("perception", call_stage, "perception", perception, frame, tolerate=(BadInput,))
        if self.tracker is not None:
            cloud = self.timed(TRACKER_STAGE, self.tracker, cloud)
        return Percept(frame=frame, cloud=cloud)

    def read(self, percept: Percept) -> np.ndarray:
        return self.timed("feature", read_feature, self.feature, percept, tolerate=(BadInput,))


def _frames(session: Session) -> list[tuple[FrameEntry, Frame]]:
    """Every capture with its frame (a repeat takes the previous one)."""
    camera = RosbagCamera(session.camera)
    out: list[tuple[FrameEntry, Frame]] = []
    try:
        for entry in session.frames:
            if entry.repeat and out:
                out.append((entry, out[-1][1]))
                continue
            frame = camera.capture()
            if abs(frame.stamp - entry.stamp) > 1e-6:
                raise CorruptFile(f"{session.path}: the frame stamped {frame.stamp:.9f} s is listed as "
                                  f"{entry.stamp:.9f} s in /shapeservo/frames: the streams do not match")
            out.append((entry, exactly(frame, entry.stamp, entry.pose)))
    finally:
        camera.close()
    return out


def goal_frames(session: Session, keep_path: bool) -> tuple[list[Frame], Frame]:
    """The goal's path (its frames, oldest first; read past and dropped unless ``keep_path``) and
    its frame, each with its exact stamp and pose; CorruptFile when the goal's stream does not hold
    the frames its run description lists."""
    assert session.goal_camera is not None
    listed = (*session.goal["path"], session.goal)
    camera = RosbagCamera(session.goal_camera)
    try:
        frames = []
        for k, given in enumerate(listed):
            try:
                frame = camera.capture()
            except BadInput as exc:
                raise CorruptFile(f"{session.path}: the goal's stream ends after {k} of the {len(listed)} frames "
                                  f"{RUN_TOPIC} lists ({exc})") from exc
            if abs(frame.stamp - given["stamp"]) > 1e-6:
                raise CorruptFile(f"{session.path}: frame {k} of the goal's stream is stamped {frame.stamp:.9f} s, "
                                  f"listed as {given['stamp']:.9f} s in {RUN_TOPIC}: the streams do not match")
            if keep_path or k == len(listed) - 1:
                frames.append(exactly(frame, given["stamp"], given["pose"]))
    finally:
        camera.close()
    return frames[:-1], frames[-1]


def replay(path: str | Path, method: Method | None = None, overrides: tuple[str, ...] = (),
           progress: bool = False) -> Replay:
    """Replay the session at ``path`` with the recorded stages, or those ``method`` names (tracker
    "none": without one), and ``key=value`` overrides of their configs."""
    session = read_session(path)
    run = recorded(session.run, method or Method(), overrides)
    stages = _Stages(run, session)
    events: list[tuple[float, str]] = []
    goal = None
    if session.goal_camera is not None:
        path, frame = goal_frames(session, keep_path=stages.tracker is not None)
        goal, notes = perceive_goal(stages.perception, frame, None, stages.tracker, path)
        events.extend((session.goal["stamp"], note) for note in notes)
    between = copy.deepcopy(stages.perception)  # the loop's copy for the frames it follows (Episode.following)
    explore: list[tuple[Percept, np.ndarray]] = []
    s0: np.ndarray | None = None
    by_clock: dict[int, np.ndarray] = {}  # a servo tick's robot clock (ns, as the bag stamps it) -> its reading
    s_goal: np.ndarray | None = None
    for entry, frame in tqdm(_frames(session), desc="replay", unit="frame", disable=not progress):
        if entry.role == FOLLOW:  # tracked and dropped, as the loop does (a refused one: never perceived)
            if entry.refused is None:
                try:
                    stages.percept(frame, between)
                except BadInput:
                    pass
            continue
        if entry.role != "explore" and s_goal is None:
            s_goal = _fit(stages, goal, explore, events, session.goal.get("s"))
        if entry.refused is not None:  # the live loop's frame gate refused it: a bad frame, never perceived
            events.append((entry.clock, f"bad frame ({entry.role}): {entry.refused}"))
            continue
        try:
            percept = stages.percept(frame)
            s = None if entry.role == "explore" else stages.read(percept)
        except BadInput as exc:
            events.append((entry.clock, f"bad frame ({entry.role}): {exc}"))
            continue
        if entry.role == "explore":
            explore.append((percept, entry.q))
        elif entry.role == SERVO_START:
            s0 = s if s0 is None else s0  # the first readable one, as the loop's settled read
        else:
            by_clock[to_ns(entry.clock)] = s
    if s_goal is None:
        s_goal = _fit(stages, goal, explore, events, session.goal.get("s"))
    m, ticks = stages.feature.dim, len(session.tick_t)
    missing = np.full(m, np.nan)  # a tick whose frame was bad or never came
    s_ticks = np.array([(s0 if s0 is not None else missing) if k == 0 else by_clock.get(to_ns(clock), missing)
                        for k, clock in enumerate(session.tick_t)]).reshape(ticks, m)
    t = np.round(session.tick_t - (session.tick_t[0] if ticks else 0.0), 9)
    learning = MotionSum(_learn_min_motion(session))
    model_error = _online(stages, session.tick_t, s_ticks, session.tick_q, events, learning)
    return Replay(run, t, s_ticks, s_goal, session.tick_q, session.tick_u, model_error, stages.ms, events)


def _fit(stages: _Stages, goal: Percept | None, explore: list[tuple[Percept, np.ndarray]],
         events: list[tuple[float, str]], given: np.ndarray | None) -> np.ndarray:
    """The feature's fit on the exploration's percepts, the goal's s (m,) (read from its percept,
    or ``given``), the model's fit."""
    percepts = [p for p, _ in explore]
    if len(percepts) < 2:
        raise BadInput(f"the recording holds {len(percepts)} readable exploration frames, need 2: the live run "
                       "ended in its exploration (its metrics.json says why)")
    call_stage("feature", stages.feature.fit, percepts)
    s_goal = given_goal(stages.feature, given) if goal is None else read_feature(stages.feature, goal)
    batch = exploration_batch(stages.feature, percepts, [q for _, q in explore], events)
    call_stage("model", stages.model.fit, batch)
    return s_goal


def _learn_min_motion(session: Session) -> float:
    """The recorded loop's ``learn_min_motion``, checked as LoopConfig checks it; its default 0,
    what the loop did then, in a recording made before the setting existed. CorruptFile when the
    recording has no loop settings or they are not valid."""
    config = session.run.get("config")
    loop = config.get("loop") if isinstance(config, dict) else None
    if not isinstance(loop, dict):
        raise CorruptFile(f"the recording's run holds no loop settings (config.loop: {loop!r})")
    try:
        return from_dict(LoopConfig, loop, path="loop").learn_min_motion
    except (ConfigError, BadInput) as exc:
        raise CorruptFile(f"the recording's loop settings are not valid: {exc}") from exc


def _online(stages: _Stages, clock: np.ndarray, s: np.ndarray, q: np.ndarray,
            events: list[tuple[float, str]], learning: MotionSum) -> np.ndarray:
    """The model's observe of the readable ticks' motions (at the robot's ``clock`` (T,)), summed
    by ``learning`` as the loop sums them, a bad tick restarting the sum (the loop also leaves out
    a tick its feature-jump check held; the replay, open loop, learns from it), and before it the
    error |J(s_prev, q_prev) dq - ds| of its prediction of each tick's motion from the one before
    (NaN where it cannot predict)."""
    model = stages.model
    error = np.full(len(s), np.nan)
    tolerated = (SingularJacobian, NotFitted, BadInput)
    for k in range(len(s)):
        if not np.all(np.isfinite(s[k])):
            learning.restart()
            continue
        try:  # a model that cannot predict still learns, as the loop's jump check lets it
            if k and np.all(np.isfinite(s[k - 1])) and hasattr(model, "jacobian"):
                predicted = predicted_change(model, s[k - 1], q[k - 1], q[k] - q[k - 1])
                error[k] = float(np.linalg.norm(predicted - (s[k] - s[k - 1])))
        except ShapeServoError as exc:  # any, as the loop's unexplained_motion (StageFailed names its stage)
            events.append((float(clock[k]), str(exc) if isinstance(exc, StageFailed) else f"model: {exc}"))
        motion = learning.motion(s[k], q[k])
        if motion is None:
            continue
        try:
            stages.timed("model", call_stage, "model", model.observe, s[k], q[k], *motion, tolerate=tolerated)
        except tolerated as exc:
            events.append((float(clock[k]), f"model: {exc}"))
    return error


def summary(result: Replay) -> dict[str, Any]:
    """Ticks, bad frames, the model's prediction error and each stage's latency (p50 / p95 ms)."""
    finite = result.model_error[np.isfinite(result.model_error)]
    return {
        "task": result.run.task, "method": result.run.method.name, "seed": result.run.seed,
        "ticks": len(result.t), "bad_servo_frames": int(np.sum(~np.all(np.isfinite(result.s), axis=1))),
        "model_prediction_error_rms": float(np.sqrt(np.mean(finite**2))) if len(finite) else None,
        "latency_ms": {stage: {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
                               "calls": len(v)} for stage, v in result.ms.items() if v},
        "events": [{"t": t, "text": text} for t, text in result.events],
    }


def max_abs_difference(result: Replay, live: Path) -> float | None:
    """max |s_replay - s_live| over the ticks and components both read (a live run's
    trajectory.npz); None when their shapes differ or no tick was read by both."""
    with np.load(live) as data:
        s = data["s"]
    if s.shape != result.s.shape:
        return None
    both = np.isfinite(s) & np.isfinite(result.s)
    return float(np.max(np.abs(s - result.s)[both])) if both.any() else None


def write(result: Replay, out: Path) -> Path:
    """``out``/trajectory.npz (t, s, s_goal, q, u, model_error), replay.json and features.png."""
    from shapeservo.viz.figures import plot_feature_trajectory

    output_folder(out, "replay results")
    with atomic_path(out / "trajectory.npz") as tmp, open(tmp, "wb") as file:
        np.savez_compressed(file, t=result.t, s=result.s, s_goal=result.s_goal, q=result.q, u=result.u,
                            model_error=result.model_error)
    write_text_atomic(out / "replay.json", json.dumps(summary(result), indent=2) + "\n")
    title = f"replay: {result.run.task} {result.run.method.name} seed {result.run.seed}"
    plot_feature_trajectory(result.t, result.s, result.s_goal, result.model_error, out / "features.png", title)
    return out
