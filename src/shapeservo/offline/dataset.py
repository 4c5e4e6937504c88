"""Offline datasets (000 VII-B): pairs of feature velocity and gripper velocity from random motions.

``collect`` builds a task and its method's perception and feature by name (``shapeservo.builder``),
then moves the robot, through Safety, to seeded random offsets of up to ``loop.explore_amplitude``
around the start at ``loop.explore_speed``, with ``move_to``, as the loop's exploration does but
without settling: one frame is read after every control tick of 1 / ``loop.rate_hz`` s. The random
stream is the loop's exploration stream of the seed. The feature is fitted on the first
min(frames, 100) percepts (a no-op for analytic features) and every stored s is read with that fit.

File (HDF5, format version 1), F frames: datasets s (F, m) features, q (F, n) robot coordinates,
t (F,) robot clock (s); ds (F-1, m) = (s[k+1] - s[k]) rate_hz, the feature velocity (feature unit
per s), du (F-1, n), the velocity Safety sent between frame k and frame k+1 (m/s for grippers).
Attributes: format, format_version, task, feature, feature_unit, seed, rate_hz,
shapeservo_version, command_labels (JSON list), config (JSON of the resolved run), fit_frames (the
frames the feature was fitted on, 0 for a feature that fits nothing; a file without it: min(F, 100)
for a learned feature, else 0). Written to a
temporary file in the same folder, then renamed, so a crash never leaves half a dataset.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

import shapeservo
from shapeservo.builder import Method, build, check_fit, resolve
from shapeservo.errors import BadInput, CorruptFile, ShapeServoError
from shapeservo.features import Feature
from shapeservo.loop import EXPLORE_STREAM, LoopConfig, call_stage, check_state, explore_target, perceive, read_feature
from shapeservo.offline.files import atomic_path, attr_text, output_file
from shapeservo.perception import Perception
from shapeservo.registry import FEATURES
from shapeservo.robots.motion import move_to
from shapeservo.robots.safety import Safety
from shapeservo.tasks import Task
from shapeservo.types import Percept, RobotState, as_array, check_number

FORMAT = "shapeservo-offline-dataset"
FORMAT_VERSION = 1
FIT_FRAMES = 100  # 000 VII-B initialises its models with 100 frames of random motion
ARRAYS = ("s", "q", "t", "ds", "du")


@dataclass(frozen=True)
class OfflineDataset:
    """F >= 2 frames of ``task`` at ``rate_hz``: s (F, m), q (F, n), t (F,) strictly increasing;
    ds (F-1, m) feature velocities, du (F-1, n) commanded velocities (see the module's docstring).
    command_labels: (n,) names of du's components (e.g. "left_x"). config: the resolved run.
    fit_frames: the first frames the feature was fitted on (0: a feature that fits nothing), which a
    split must keep among its training frames (``evaluate.check_split``)."""

    task: str
    feature: str
    seed: int
    rate_hz: float
    s: np.ndarray
    q: np.ndarray
    t: np.ndarray
    ds: np.ndarray
    du: np.ndarray
    command_labels: tuple[str, ...]
    feature_unit: str = ""
    version: str = shapeservo.__version__
    config: Mapping[str, Any] = field(default_factory=dict)
    fit_frames: int = 0

    def __post_init__(self) -> None:
        for name in ("task", "feature", "feature_unit", "version"):
            if not isinstance(getattr(self, name), str):
                raise BadInput(f"dataset.{name} must be text, got {getattr(self, name)!r}")
        check_number("dataset.seed", self.seed, integer=True)
        check_number("dataset.rate_hz", self.rate_hz, above=0)
        s = as_array("dataset.s", self.s, (None, None), finite=True)
        frames = len(s)
        if frames < 2 or s.shape[1] < 1:
            raise BadInput(f"dataset.s: needs at least 2 frames of >= 1 component, got shape {s.shape}")
        q = as_array("dataset.q", self.q, (frames, None), finite=True)
        t = as_array("dataset.t", self.t, (frames,), finite=True)
        if not np.all(np.diff(t) > 0):
            raise BadInput("dataset.t: the frame times must increase strictly")
        labels = tuple(self.command_labels)
        if len(labels) != q.shape[1] or not all(isinstance(x, str) for x in labels):
            raise BadInput(f"dataset.command_labels: expected {q.shape[1]} names, got {self.command_labels!r}")
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "ds", as_array("dataset.ds", self.ds, (frames - 1, s.shape[1]), finite=True))
        object.__setattr__(self, "du", as_array("dataset.du", self.du, (frames - 1, q.shape[1]), finite=True))
        object.__setattr__(self, "command_labels", labels)
        check_number("dataset.fit_frames", self.fit_frames, integer=True, at_least=0, at_most=frames)


class _TickRecorder:
    """A Robot in front of Safety for ``move_to``: it forwards every command and, until ``frames``
    frames are read, records what was sent and reads the next frame (s, q, t). Percepts wait for
    the feature's fit until min(frames, FIT_FRAMES) of them are read."""

    def __init__(self, robot: Safety, perceived: Callable[[], Percept], feature: Feature, frames: int,
                 tick: Callable[[], Any]) -> None:
        self.robot = robot
        self.command_space = robot.command_space
        self.perceived = perceived
        self.feature = feature
        self.frames = frames
        self.tick = tick
        self.fit_frames = min(frames, FIT_FRAMES)
        self.fitted = False
        self.waiting: list[Percept] = []  # read, waiting for the feature's fit
        self.s: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        self.t: list[float] = []
        self.u: list[np.ndarray] = []

    @property
    def full(self) -> bool:
        return len(self.q) >= self.frames

    def state(self) -> RobotState:
        return self.robot.state()

    def stop(self) -> None:
        self.robot.stop()

    def apply(self, u: np.ndarray, dt: float) -> np.ndarray:
        sent = call_stage("robot", self.robot.apply, u, dt)
        if not self.full:
            self.u.append(sent)
            self.read()
        return sent

    def read(self) -> None:
        """Record the robot's state and the frame now; a bad frame raises BadInput naming it."""
        state = call_stage("robot", self.robot.state)
        check_state(state)
        try:
            self.waiting.append(self.perceived())
        except BadInput as exc:
            raise BadInput(f"collect: frame {len(self.q)} at t = {state.stamp:.3f} s: {exc}") from exc
        self.q.append(state.q)
        self.t.append(state.stamp)
        if not self.fitted and len(self.waiting) == self.fit_frames:
            call_stage("feature", self.feature.fit, self.waiting)  # a failed fit is a StageFailed
            self.fitted = True
        if self.fitted:
            for k, percept in enumerate(self.waiting, len(self.s)):
                try:
                    self.s.append(read_feature(self.feature, percept, tolerate=(BadInput,)))
                except BadInput as exc:
                    raise BadInput(f"collect: frame {k}: {exc}") from exc
            self.waiting.clear()
        self.tick()


def collect(task_name: str, frames: int, out_path: str | Path, seed: int = 0, overrides: Sequence[str] = (),
            progress: bool = True, feature: str | None = None) -> OfflineDataset:
    """Record ``frames`` frames of random motion on ``task_name`` (its method's feature, or
    ``feature``) with ``key=value`` overrides, write them to ``out_path`` and return them."""
    check_number("frames", frames, integer=True, at_least=2)
    output_file(out_path, "collect")  # before the simulation, not after it
    run = resolve(task_name, Method(feature=feature), seed, tuple(overrides), explores=False)
    if not getattr(FEATURES.factory(run.method.feature), "ordered", True):
        raise BadInput(f"dataset collect: feature {run.method.feature} is an unordered point set (its point i is not "
                       "the same from frame to frame), so its frame-to-frame differences, the velocities ds the "
                       "dataset holds, mean nothing; record an ordered feature (the task's own, or --feature)")
    check_fit(run.method.feature, run.configs["feature"], min(frames, FIT_FRAMES),
              f"dataset collect's first min(frames, {FIT_FRAMES}) frames",
              lambda count: f"record {count} frames or more")
    perception: Perception = build(run, "perception")
    feat: Feature = build(run, "feature")
    cfg: LoopConfig = run.configs["loop"]
    task: Task = call_stage("task", build, run, "task")
    try:
        with tqdm(total=frames, desc=f"collect {task_name}", unit="frame", disable=not progress) as bar:
            s, q, t, du = record(task, perception, feat, cfg, frames, bar.update)
        dataset = OfflineDataset(
            task=task_name, feature=run.method.feature, seed=seed, rate_hz=cfg.rate_hz, s=s, q=q, t=t,
            ds=np.diff(s, axis=0) * cfg.rate_hz, du=du, command_labels=task.robot.command_space.labels,
            feature_unit=feat.unit, config=run.as_dict(),
            fit_frames=fit_frames(run.method.feature, frames))
    finally:
        task.close()
    save(dataset, out_path)
    return dataset


def record(task: Task, perception: Perception, feature: Feature, cfg: LoopConfig, frames: int,
           tick: Callable[[], Any] = lambda: None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random motions from the start of a built task, one frame per control tick (``tick()`` after
    each): s (F, m), q (F, n), t (F,) and the commands sent between frames du (F-1, n). The
    stages are reset with the task's object facts; the robot is stopped on every exit."""
    call_stage("task", task.reset)
    info = task.object_info
    call_stage("perception", perception.reset, info)
    call_stage("feature", feature.reset, info)
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(EXPLORE_STREAM,)))
    dt = 1.0 / cfg.rate_hz
    with Safety(task.robot) as robot:
        recorder = _TickRecorder(robot, lambda: perceive(task, perception, {}), feature, frames, tick)
        q0 = recorder.state().q
        recorder.read()
        while not recorder.full:
            target = explore_target(robot.command_space, q0, cfg.explore_amplitude, rng)
            move_to(recorder, target, cfg.explore_speed, dt, until="target")
    n = robot.command_space.dim
    return (np.array(recorder.s), np.array(recorder.q), np.array(recorder.t),
            np.array(recorder.u).reshape(-1, n))


def save(dataset: OfflineDataset, path: str | Path) -> Path:
    """Write ``dataset`` to ``path`` (HDF5, the module's format) atomically; its folder is created."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for name in ARRAYS:
            f.create_dataset(name, data=getattr(dataset, name))
        f.attrs.update({
            "format": FORMAT, "format_version": FORMAT_VERSION, "task": dataset.task,
            "feature": dataset.feature, "feature_unit": dataset.feature_unit, "seed": dataset.seed,
            "rate_hz": dataset.rate_hz, "shapeservo_version": dataset.version,
            "command_labels": json.dumps(list(dataset.command_labels)), "config": json.dumps(dataset.config),
            "fit_frames": dataset.fit_frames,
        })
    return Path(path)


def _number(value: Any) -> Any:
    """An HDF5 numeric attribute (a NumPy scalar) as a Python number for ``check_number``; other
    values (text, arrays) as they are, for it to refuse rather than convert."""
    return value.item() if isinstance(value, np.integer | np.floating) else value


def fit_frames(feature: str, frames: int) -> int:
    """The first frames collect fits ``feature`` on in a recording of ``frames``: min(frames,
    FIT_FRAMES) for a learned feature (or one this shapeservo does not know, as a file written
    before the fit_frames attribute may name), none for one that fits nothing."""
    try:
        learned = getattr(FEATURES.factory(feature), "learned", True)
    except ShapeServoError:  # a feature of another version: taken as learned
        learned = True
    return min(frames, FIT_FRAMES) if learned else 0


def load(path: str | Path) -> OfflineDataset:
    """The dataset at ``path``; CorruptFile when it is missing, not HDF5, truncated, not one of
    ours, of another format version, or holds arrays of the wrong shape or non-finite values."""
    path = Path(path)
    if not path.is_file():
        raise CorruptFile(f"{path}: no such dataset file")
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            if attr_text(attrs.get("format")) != FORMAT:
                raise CorruptFile(f"{path}: not a shapeservo offline dataset (attribute format is "
                                  f"{attrs.get('format')!r}, expected {FORMAT!r})")
            version = attrs.get("format_version")
            if not (isinstance(version, int | np.integer) and version == FORMAT_VERSION):
                shown = repr(_number(version))  # 99, 1.0 or '1' (text): as written, not as NumPy's repr
                raise CorruptFile(f"{path}: format version {shown}, this shapeservo reads {FORMAT_VERSION}")
            missing = [k for k in ARRAYS if not isinstance(f.get(k), h5py.Dataset)]
            if missing:
                raise CorruptFile(f"{path}: no dataset {', '.join(missing)}")
            arrays = {k: f[k][()] for k in ARRAYS}
        return OfflineDataset(
            task=attr_text(attrs["task"]), feature=attr_text(attrs["feature"]), seed=_number(attrs["seed"]),
            rate_hz=_number(attrs["rate_hz"]), command_labels=tuple(json.loads(attr_text(attrs["command_labels"]))),
            feature_unit=attr_text(attrs["feature_unit"]), version=attr_text(attrs["shapeservo_version"]),
            config=json.loads(attr_text(attrs["config"])), **arrays,
            fit_frames=_number(attrs.get("fit_frames", fit_frames(attr_text(attrs["feature"]), len(arrays["s"])))))
    except CorruptFile:
        raise
    except (OSError, KeyError, TypeError, ValueError) as exc:  # BadInput and JSON errors are ValueErrors
        raise CorruptFile(f"{path}: cannot read the dataset ({type(exc).__name__}: {exc})") from exc

