"""Point-cloud sequences that train the self-supervised keypoint network (001 V-C).

001 V-C records, per object, 600 clouds of 2048 points: 400 along slow motions from the initial to
desired shapes and 200 static at the desired ones. ``record`` does the same in simulation:
sequence j builds the task with seed ``seed + j`` (its own goal), moves the robot through Safety
from the start to the goal's coordinates in equal joint steps at the goal's speed, reading one
cloud after each step, then holds still and reads the static clouds (so only a simulated task whose
goal is robot coordinates can be recorded, ``check_recordable``: not 002's dough presses nor 003's
ply). Clouds come from the task's
rendered depth through its method's perception, resampled as 001 V-C does whatever the task's loop
uses (``TRAINING_SAMPLING``: random points, duplicates moved by 0.5 mm of noise; a stride
resampling of a cloud with fewer points than 2048 repeats points exactly, and the geodesic
loss on such clouds grew a hundredfold); an override given to ``record`` still wins.
Each cloud's geodesic distances are computed once here (``offline.geodesic.anchor_geodesics``):
the geodesic loss (001 eqs. 11-12) reads them at training time.

Layout of ``DIR``: ``manifest.json`` (format, version, task, seed, the split of clouds into
sequences, the geodesic settings, the overrides and the task and perception settings they resolve
to, the object's region of interest) and one HDF5 file per
sequence, ``seq_<j>.h5``: ``points`` (F, N, 3) float32 world frame (m), ``static`` (F,) bool,
``q`` (F, n), ``geodesic/anchors`` (F, M), ``geodesic/assignment`` (F, N), ``geodesic/distances``
(F, M, M) float16 (m); and, for evaluation only (training never reads them), the simulator's
``vertices`` (F, V, 3) and ``rest_vertices`` (V, 3), the object at the task's start. Every file is
written whole to a temporary name and renamed, so a killed run loses at most the sequence it was
recording, and a rerun with the same arguments records only the sequences still missing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

import shapeservo
from shapeservo.builder import Method, ResolvedRun, build, resolve
from shapeservo.config import from_saved, to_dict
from shapeservo.errors import BadInput, ConfigError, CorruptFile
from shapeservo.loop import call_stage
from shapeservo.offline.files import MANIFEST, atomic_path, attr_text, claim, read_manifest, write_manifest
from shapeservo.offline.geodesic import AnchorGeodesics, anchor_geodesics
from shapeservo.registry import TASKS
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.types import as_array, check_number

FORMAT = "shapeservo-keypoint-dataset"
FORMAT_VERSION = 1
WHAT = "keypoint dataset"
STATIC_SETTLE_S = 1.0  # the object settles at the goal before the static clouds are read
STATIC_INTERVAL_S = 0.1


@dataclass(frozen=True)
class KeypointDatasetConfig:
    """clouds: in all (001 V-C: 600), split evenly over ``sequences`` goals; ``static_fraction`` of
    each sequence's clouds are read at rest at its goal (001: 200 of 600). Geodesics: ``anchors``
    farthest-point anchors and a ``geodesic_k``-nearest-neighbour graph per cloud."""

    clouds: int = 600
    sequences: int = 10
    static_fraction: float = 1 / 3
    anchors: int = 256
    geodesic_k: int = 10

    def __post_init__(self) -> None:
        check_number("clouds", self.clouds, integer=True, at_least=2)
        check_number("sequences", self.sequences, integer=True, at_least=1)
        check_number("static_fraction", self.static_fraction, at_least=0, at_most=1)
        check_number("anchors", self.anchors, integer=True, at_least=2)
        check_number("geodesic_k", self.geodesic_k, integer=True, at_least=1)
        if self.clouds < 2 * self.sequences:
            raise BadInput(f"clouds: {self.clouds} cannot make {self.sequences} sequences of at least 2 clouds")

    def split(self, sequence: int) -> tuple[int, int]:
        """(moving, static) clouds of sequence ``sequence``: the clouds shared evenly, the first
        sequences taking the remainder; at least one moving cloud (the start)."""
        count = self.clouds // self.sequences + (sequence < self.clouds % self.sequences)
        static = min(int(round(count * self.static_fraction)), count - 1)
        return count - static, static


@dataclass(frozen=True)
class KeypointSequence:
    """One recorded sequence (see the module's docstring for the arrays and their units)."""

    index: int
    seed: int
    points: np.ndarray
    static: np.ndarray
    q: np.ndarray
    geodesics: tuple[AnchorGeodesics, ...]
    vertices: np.ndarray
    rest_vertices: np.ndarray


@dataclass(frozen=True)
class KeypointDataset:
    """A recorded dataset: its manifest and its sequences in order."""

    path: Path
    manifest: dict[str, Any]
    sequences: tuple[KeypointSequence, ...]

    @property
    def task(self) -> str:
        return str(self.manifest["task"])

    @property
    def roi(self) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        return _manifest_roi(self.path, self.manifest)

    @property
    def num_clouds(self) -> int:
        return sum(len(s.points) for s in self.sequences)


TRAINING_SAMPLING = "perception.sampling=random"


def sequence_path(out: Path, index: int) -> Path:
    return out / f"seq_{index:04d}.h5"


def recording_run(task_name: str, seed: int, overrides: tuple[str, ...]) -> ResolvedRun:
    """The run a sequence is recorded with: the task's defaults, then ``TRAINING_SAMPLING``, then
    ``overrides`` (which win)."""
    return resolve(task_name, Method(), seed, (TRAINING_SAMPLING, *overrides), explores=False)  # no exploration


def record(task_name: str, out: str | Path, cfg: KeypointDatasetConfig | None = None, seed: int = 0,
           overrides: tuple[str, ...] = (), progress: bool = True) -> KeypointDataset:
    """Record the dataset of ``task_name`` into folder ``out`` (see the module's docstring); the
    sequences already there (a killed run's) are kept and not recorded again. BadInput when ``out``
    holds another dataset (task, seed, split, overrides, or the task and perception settings they
    resolve to: a task whose camera changed since records into a new folder) and, before anything
    is built or written, for a task it cannot record (``check_recordable``)."""
    cfg = cfg or KeypointDatasetConfig()
    out = Path(out)
    check_recordable(task_name)
    run = recording_run(task_name, seed, overrides)
    setup = {part: to_dict(run.configs[part]) for part in ("task", "perception")}
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "task": task_name, "seed": seed,
                "config": asdict(cfg), "overrides": list(overrides), "setup": setup,
                "shapeservo_version": shapeservo.__version__}
    same = ("task", "seed", "config", "overrides", "setup")
    manifest.update({k: v for k, v in claim(out, manifest, same, WHAT).items() if k == "roi"})
    missing = [j for j in range(cfg.sequences) if not _readable(sequence_path(out, j))]
    total = sum(sum(cfg.split(j)) for j in missing)
    with tqdm(total=total, desc=f"keypoint clouds {task_name}", unit="cloud", disable=not progress) as bar:
        for j in missing:
            roi = _record_sequence(task_name, out, cfg, j, seed + j, overrides, bar.update)
            if "roi" not in manifest:
                manifest["roi"] = roi
                write_manifest(out, manifest)
    return load(out)


def _moves_to_goal(task_name: str) -> bool:
    """Whether ``task_name`` is a ``SimTask``: simulated, its goal robot coordinates reached at the
    goal's speed (imported here: it brings MuJoCo, which training and evaluation do without)."""
    from shapeservo.tasks.sim_task import SimTask

    return issubclass(TASKS.factory(task_name), SimTask)


def recordable_tasks() -> list[str]:
    """The tasks ``record`` can record."""
    return [name for name in TASKS.names() if _moves_to_goal(name)]


def check_recordable(task_name: str) -> None:
    """BadInput, before anything is built or written, when ``record`` cannot record ``task_name``:
    a task whose goal is no robot coordinates to move to in steps (002's dough presses, 003's
    co-manipulated ply, real devices). UnknownName for a task that is not registered."""
    if not _moves_to_goal(task_name):
        raise BadInput(f"{task_name}: a keypoint dataset moves the robot to the goal's coordinates, which this "
                       f"task has not; record one of {', '.join(recordable_tasks())}")


def _record_sequence(task_name: str, out: Path, cfg: KeypointDatasetConfig, index: int, seed: int,
                     overrides: tuple[str, ...], tick: Callable[[int], Any]) -> list[list[float]] | None:
    """Record sequence ``index`` with task seed ``seed`` into its file; returns the object's ROI."""
    run = recording_run(task_name, seed, overrides)
    perception = build(run, "perception")
    task = call_stage("task", build, run, "task")
    try:
        call_stage("task", task.reset)
        perception.reset(task.object_info)
        rest = task.ground_truth()
        moving, static = cfg.split(index)
        clouds: list[np.ndarray] = []
        vertices: list[np.ndarray] = []
        qs: list[np.ndarray] = []

        def read() -> None:
            frame = task.camera.capture()
            try:
                clouds.append(perception(frame).points)
            except BadInput as exc:
                raise BadInput(f"{task_name} sequence {index} (seed {seed}), cloud {len(clouds)}: {exc}") from exc
            vertices.append(task.ground_truth())
            qs.append(robot.state().q)
            tick(1)

        with Safety(task.robot) as robot:
            q0, goal = robot.state().q, task.goal.q
            speed = task.config.goal.speed
            for k in range(moving):
                if k:
                    move_to(robot, q0 + (goal - q0) * k / max(moving - 1, 1), speed)
                read()
            hold(robot, STATIC_SETTLE_S)
            for _ in range(static):
                hold(robot, STATIC_INTERVAL_S)
                read()
        roi = task.object_info.roi
    finally:
        task.close()
    points = np.asarray(clouds)
    geodesics = [anchor_geodesics(p, anchors=min(cfg.anchors, len(p)), k=cfg.geodesic_k) for p in points]
    static_flags = np.arange(len(points)) >= moving
    _write_sequence(sequence_path(out, index), index, seed, points, static_flags, np.asarray(qs), geodesics,
                    np.asarray(vertices), rest)
    return None if roi is None else [list(map(float, roi[0])), list(map(float, roi[1]))]


def _write_sequence(path: Path, index: int, seed: int, points: np.ndarray, static: np.ndarray, q: np.ndarray,
                    geodesics: list[AnchorGeodesics], vertices: np.ndarray, rest: np.ndarray) -> None:
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "index": index, "seed": seed})
        f.create_dataset("points", data=points.astype(np.float32))
        f.create_dataset("static", data=static)
        f.create_dataset("q", data=q)
        g = f.create_group("geodesic")
        g.create_dataset("anchors", data=np.stack([x.anchors for x in geodesics]).astype(np.int32))
        g.create_dataset("assignment", data=np.stack([x.assignment for x in geodesics]).astype(np.int32))
        g.create_dataset("distances", data=np.stack([x.distances for x in geodesics]).astype(np.float16))
        f.create_dataset("vertices", data=vertices.astype(np.float32))
        f.create_dataset("rest_vertices", data=rest)


def _readable(path: Path) -> bool:
    """Whether ``path`` is a whole sequence file (a killed run leaves none half-written, but a
    damaged disk or a foreign file may)."""
    try:
        _read_sequence(path)
    except CorruptFile:
        return False
    return True


# a sequence file's arrays: their dimensions (F frames, N points a cloud, M anchors, V mesh vertices,
# n robot coordinates) and the type they are read as
ARRAYS = {"points": ("FN3", np.float64), "static": ("F", bool), "q": ("Fn", np.float64),
          "geodesic/anchors": ("FM", np.int64), "geodesic/assignment": ("FN", np.int64),
          "geodesic/distances": ("FMM", np.float32), "vertices": ("FV3", np.float64),
          "rest_vertices": ("V3", np.float64)}


def _read_sequence(path: Path) -> KeypointSequence:
    if not path.is_file():
        raise CorruptFile(f"{path}: no such sequence file")
    try:
        with h5py.File(path, "r") as f:
            if attr_text(f.attrs.get("format")) != FORMAT or f.attrs.get("format_version") != FORMAT_VERSION:
                raise CorruptFile(f"{path}: not a sequence of a shapeservo keypoint dataset "
                                  f"(format {f.attrs.get('format')!r} version {f.attrs.get('format_version')!r})")
            index, seed = int(f.attrs["index"]), int(f.attrs["seed"])
            a = {name: np.asarray(f[name][()]).astype(dtype) for name, (_, dtype) in ARRAYS.items()}
        _check_shapes(path, a)
        if not np.isfinite(a["points"]).all():
            raise CorruptFile(f"{path}: non-finite points")
        return KeypointSequence(
            index=index, seed=seed, points=a["points"], static=a["static"], q=a["q"],
            geodesics=tuple(AnchorGeodesics(anchors=x, assignment=y, distances=d) for x, y, d in zip(
                a["geodesic/anchors"], a["geodesic/assignment"], a["geodesic/distances"])),
            vertices=a["vertices"], rest_vertices=a["rest_vertices"])
    except CorruptFile:
        raise
    except (OSError, KeyError, TypeError, ValueError) as exc:  # BadInput is a ValueError
        raise CorruptFile(f"{path}: cannot read the sequence ({type(exc).__name__}: {exc})") from exc


def _check_shapes(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """CorruptFile naming the first of ``arrays`` whose shape does not fit its dimensions in
    ``ARRAYS`` as the arrays before it set them (or a sequence without frames or points)."""
    sizes: dict[str, int] = {}
    for name, (dims, _) in ARRAYS.items():
        shape = arrays[name].shape
        if not _fits(shape, dims, sizes):
            want = ", ".join(d if d.isdigit() or d not in sizes else f"{d}={sizes[d]}" for d in dims)
            raise CorruptFile(f"{path}: {name} of shape {shape}, expected ({want}) (F frames, N points a cloud, "
                              "M anchors, V mesh vertices, n robot coordinates)")
        if name == "points" and not (sizes["F"] and sizes["N"]):
            raise CorruptFile(f"{path}: points of shape {shape}: no frames or no points")


def _fits(shape: tuple[int, ...], dims: str, sizes: dict[str, int]) -> bool:
    """Whether ``shape`` has the dimensions ``dims`` (a digit: that size; a letter: its size in
    ``sizes``, which learns the letters it has not seen yet)."""
    if len(shape) != len(dims):
        return False
    for d, n in zip(dims, shape):
        if n != (int(d) if d.isdigit() else sizes.setdefault(d, n)):
            return False
    return True


def load(out: str | Path) -> KeypointDataset:
    """The dataset in folder ``out``; CorruptFile naming the file when the manifest or a sequence
    is missing, truncated, foreign or of another version."""
    out = Path(out)
    manifest = read_manifest(out, FORMAT, FORMAT_VERSION, WHAT)
    cfg = _manifest_config(out, manifest)
    _manifest_roi(out, manifest)
    sequences = tuple(_read_sequence(sequence_path(out, j)) for j in range(cfg.sequences))
    return KeypointDataset(path=out, manifest=manifest, sequences=sequences)


def _manifest_config(out: Path, manifest: dict[str, Any]) -> KeypointDatasetConfig:
    """The recording settings of ``out``'s manifest; CorruptFile naming what is missing or wrong
    when it has no task name or its ``config`` is no valid KeypointDatasetConfig."""
    path = out / MANIFEST
    task = manifest.get("task")
    if not isinstance(task, str) or not task:
        raise CorruptFile(f"{path}: no task name (\"task\": {task!r}); record the dataset again with "
                          "`shapeservo dataset keypoints`")
    try:
        return from_saved(KeypointDatasetConfig, manifest["config"], path="config")
    except (KeyError, ConfigError, ValueError) as exc:  # BadInput is a ValueError
        raise CorruptFile(f"{path}: no valid recording settings (\"config\": {manifest.get('config')!r}: {exc}); "
                          "record the dataset again with `shapeservo dataset keypoints`") from exc


def _manifest_roi(out: Path, manifest: dict[str, Any]) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
    """The region of interest of ``out``'s manifest, (lower (3,), upper (3,)) m or None when it has
    none; CorruptFile when it is no such box."""
    roi = manifest.get("roi")
    if roi is None:
        return None
    try:
        box = as_array("roi", roi, (2, 3), finite=True)
        if np.any(box[0] >= box[1]):
            raise BadInput(f"lower {box[0].tolist()} must lie below upper {box[1].tolist()} on every axis")
    except BadInput as exc:
        raise CorruptFile(f"{out / MANIFEST}: no valid region of interest (\"roi\": {roi!r}: {exc}); record the "
                          "dataset again with `shapeservo dataset keypoints`") from exc
    return tuple(map(float, box[0])), tuple(map(float, box[1]))
