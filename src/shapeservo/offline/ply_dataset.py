"""003 III-A's dataset in simulation: depth images of the ply at every grid displacement of every
hand placement, labelled with the human-robot displacement d from the poses.

The grid (``PlyGrid``) is x in [-0.15, 0.15], y in [0.5, 0.85], z in [-0.15, 0.15] m in 0.05 m
steps: 7 x 8 x 7 = 392 displacements per placement. 003 IV-A says 455 (and 8190 samples); no grid
of 0.05 m steps over those ranges has 455 points (455 = 5 x 7 x 13), so the ranges, which 003
states explicitly, decide; 9 placements x 392 x 2 images = 7056 samples.

The work is cut into slices, one per (placement, grid x): the world is reset, the hands take the
placement at the slice's first grid point, then the tool visits the slice's (z, y) points in a
snake (continuous motion through Safety, 5 cm moves settle in about 0.4 s), and at each point
``shots`` images are taken 1/30 s apart (the camera's rate: they differ by its depth noise, seeded
per grid point). Nothing depends on what ran before (each slice has its own reset), so slices run in
any order on any number of worker processes. After every grid point the slice's images so far are
written whole to a partial file (``.p<placement>_x<i>.partial.h5``); a rerun after a kill records
only the missing slices and, within a cut slice, only its missing points: no finished image is
recomputed or lost.

Layout of ``DIR``: ``manifest.json`` (format, version, seed, the grid, the placements, the fraction,
the camera intrinsics, the preprocessing, the task overrides) and one HDF5 file per slice,
``p<placement>_x<i>.h5``: ``images`` (n, S, S) float32 preprocessed depth (m, 0 = masked out;
``perception/ply_preprocess.py``), ``displacement`` (n, 3) d (m, tool axes), ``position`` (n,) the
grid index, ``shot`` (n,), ``tool`` (n, 3) and ``hands`` (n, 2, 3) the poses (m, tool axes); its
attributes: format, version, placement, grid x index, seed, and as JSON the grid, the camera
intrinsics and the preprocessing.
"""

from __future__ import annotations

import json
import math
import multiprocessing
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np
from tqdm import tqdm

import shapeservo
from shapeservo.config import apply_overrides, from_saved, to_dict
from shapeservo.errors import BadInput, ConfigError, CorruptFile, ShapeServoError
from shapeservo.offline.files import atomic_path, attr_text, claim, read_manifest, write_manifest
from shapeservo.offline.ply_data import PlySamples
from shapeservo.perception.ply_preprocess import PlyPreprocessConfig, PlyPreprocessor
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.types import as_array, check_number, check_numbers

if TYPE_CHECKING:
    from shapeservo.tasks.ply_comanip import PlyComanipConfig

FORMAT = "shapeservo-ply-dataset"
FORMAT_VERSION = 1
WHAT = "ply dataset"
SHOT_INTERVAL_S = 1 / 30  # 003's Azure Kinect runs at 30 Hz
# The most displacements a grid may have: 003's has 392; a million, at 2 shots of 128 x 128 float32
# per point and placement, is already some 1.2 TB of images, so a larger grid is a mistyped step.
MAX_GRID_POINTS = 1_000_000


@dataclass(frozen=True)
class PlyGrid:
    """The displacements d of 003 III-A / IV-A: each axis from its lower to its upper bound (m) in
    ``step`` m steps, both bounds included; at most ``MAX_GRID_POINTS`` displacements (BadInput)."""

    x: tuple[float, float] = (-0.15, 0.15)
    y: tuple[float, float] = (0.5, 0.85)
    z: tuple[float, float] = (-0.15, 0.15)
    step: float = 0.05

    def __post_init__(self) -> None:
        check_number("grid.step", self.step, above=0)
        for axis in "xyz":
            lo, hi = check_numbers(f"grid.{axis}", getattr(self, axis), 2)
            check_number(f"grid.{axis}[1]", hi, at_least=lo)
            object.__setattr__(self, axis, (lo, hi))
        points = math.prod(self._count(axis) for axis in "xyz")  # inf on overflow
        if not points <= MAX_GRID_POINTS:
            raise BadInput(f"grid: step {self.step} m over x {self.x}, y {self.y}, z {self.z} makes {points:.3g} "
                           f"displacements, more than the {MAX_GRID_POINTS} allowed; use a larger step")

    def _count(self, axis: str) -> float:
        """The number of the grid's values along ``axis``, a float (inf where it overflows)."""
        lo, hi = getattr(self, axis)
        return float(np.floor((hi - lo) / self.step + 1e-9)) + 1.0

    def values(self, axis: str) -> np.ndarray:
        """(k,) the grid's values along ``axis`` ("x", "y" or "z")."""
        return np.round(getattr(self, axis)[0] + self.step * np.arange(int(self._count(axis))), 9)

    def displacements(self) -> np.ndarray:
        """(P, 3) every grid displacement; position index p = (i_x * n_z + i_z) * n_y + i_y."""
        x, y, z = (self.values(a) for a in "xyz")
        gx, gz, gy = np.meshgrid(x, z, y, indexing="ij")
        return np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)


@dataclass(frozen=True)
class PlyDatasetConfig:
    """grid: the displacements. shots: images per displacement (003: 2). move_speed: the tool's
    speed between grid points (m/s), settle_s: the wait before the first shot (s). fraction: the
    share of each slice's grid points recorded (seeded; 1 records all). preprocess: 003 III-B."""

    grid: PlyGrid = field(default_factory=PlyGrid)
    shots: int = 2
    move_speed: float = 0.1
    settle_s: float = 0.5
    fraction: float = 1.0
    preprocess: PlyPreprocessConfig = field(default_factory=PlyPreprocessConfig)

    def __post_init__(self) -> None:
        check_number("shots", self.shots, integer=True, at_least=1)
        check_number("move_speed", self.move_speed, above=0)
        check_number("settle_s", self.settle_s, at_least=0)
        check_number("fraction", self.fraction, above=0, at_most=1)


@dataclass(frozen=True)
class Slice:
    """One unit of work: placement ``placement``, grid x index ``column``, the grid positions
    (indices into ``PlyGrid.displacements``) in the order the tool visits them, and ``origin``: the
    grid position the hands take the placement at (the slice's first before any fraction is kept,
    so every tool target of the slice lies within the grid's span of it)."""

    placement: int
    column: int
    positions: tuple[int, ...]
    origin: int


def slices(cfg: PlyDatasetConfig, placements: int, seed: int) -> list[Slice]:
    """Every slice of the dataset: per placement and grid x, the (z, y) points in a snake (y up,
    then down at the next z), the seeded ``fraction`` of them kept in that order."""
    nx, ny, nz = (len(cfg.grid.values(a)) for a in "xyz")
    out = []
    for p in range(placements):
        for i in range(nx):
            order = [(i * nz + k) * ny + (j if k % 2 == 0 else ny - 1 - j) for k in range(nz) for j in range(ny)]
            origin = order[0]
            if cfg.fraction < 1:
                rng = np.random.default_rng([seed, p, i])
                keep = max(1, int(round(cfg.fraction * len(order))))
                chosen = set(rng.choice(len(order), size=keep, replace=False).tolist())
                order = [o for n, o in enumerate(order) if n in chosen]
            out.append(Slice(p, i, tuple(order), origin))
    return out


def slice_path(out: Path, s: Slice) -> Path:
    return out / f"p{s.placement}_x{s.column}.h5"


def partial_path(out: Path, s: Slice) -> Path:
    """Where a slice being recorded keeps the grid points it has finished."""
    return out / f".p{s.placement}_x{s.column}.partial.h5"


def record(out: str | Path, cfg: PlyDatasetConfig | None = None, seed: int = 0, overrides: tuple[str, ...] = (),
           workers: int = 1, progress: bool = True) -> PlySamples:
    """Record the dataset into folder ``out`` (the module's docstring); slices already there are
    kept. ``overrides``: ``key=value`` settings of ply-comanip-v0's config. BadInput when ``out``
    holds another dataset or ``seed`` is negative, ConfigError when an override does not fit (both
    before anything is written); CorruptFile when a slice file there is damaged or foreign."""
    from shapeservo.tasks.ply_comanip import PLACEMENTS

    cfg = cfg or PlyDatasetConfig()
    check_number("workers", workers, integer=True, at_least=1)
    check_number("seed", seed, integer=True, at_least=0)
    task_config(cfg, overrides)
    out = Path(out)
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "seed": seed, "config": to_dict(cfg),
                "overrides": list(overrides), "placements": [list(p) for p in PLACEMENTS],
                "grid": cfg.grid.displacements().tolist(), "shapeservo_version": shapeservo.__version__}
    manifest = claim(out, manifest, ("seed", "config", "overrides"), WHAT)
    work = slices(cfg, len(PLACEMENTS), seed)
    todo = [s for s in work if not _finished(slice_path(out, s), s, seed, cfg.preprocess.size)]
    total = sum(len(s.positions) for s in todo) * cfg.shots
    with tqdm(total=total, desc="ply dataset", unit="image", disable=not progress) as bar:
        for s in _run(todo, out, cfg, seed, overrides, workers):
            bar.update(len(s.positions) * cfg.shots)
    if "intrinsics" not in manifest:  # known once a world was built: every slice file has them
        with h5py.File(slice_path(out, work[0]), "r") as f:
            manifest["intrinsics"] = json.loads(attr_text(f.attrs["intrinsics"]) or "{}")
        write_manifest(out, manifest)
    return load(out)


def _run(todo: list[Slice], out: Path, cfg: PlyDatasetConfig, seed: int, overrides: tuple[str, ...],
         workers: int) -> Iterator[Slice]:
    """Record the slices ``todo``, yielding each as it finishes."""
    if workers == 1 or len(todo) <= 1:
        recorder = SliceRecorder(cfg, seed, overrides)
        try:
            for s in todo:
                recorder.record(s, out)
                yield s
        finally:
            recorder.close()
        return
    context = multiprocessing.get_context("spawn")  # no GL context or torch state crosses into a worker
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker,
                             initargs=(cfg, seed, overrides)) as pool:
        futures = {pool.submit(_record_in_worker, s, out): s for s in todo}
        try:
            for future in as_completed(futures):
                future.result()
                yield futures[future]
        except BrokenProcessPool as exc:
            raise ShapeServoError(f"a ply dataset worker died ({exc}); rerun to go on where it stopped, with "
                                  "--workers 1 to see the worker's own error") from exc


_WORKER: SliceRecorder | None = None


def _init_worker(cfg: PlyDatasetConfig, seed: int, overrides: tuple[str, ...]) -> None:
    global _WORKER
    _WORKER = SliceRecorder(cfg, seed, overrides)


def _record_in_worker(s: Slice, out: Path) -> None:
    if _WORKER is None:
        raise RuntimeError("ply dataset worker used before its initializer ran")
    _WORKER.record(s, out)


def task_config(cfg: PlyDatasetConfig, overrides: tuple[str, ...]) -> PlyComanipConfig:
    """ply-comanip-v0's config the dataset is recorded with: ``overrides`` applied, the tool
    starting at the grid's first displacement; ConfigError when an override does not fit."""
    from shapeservo.tasks.ply_comanip import PlyComanipConfig

    task_cfg = apply_overrides(PlyComanipConfig(), list(overrides))
    return replace(task_cfg, start=tuple(cfg.grid.displacements()[0]))


class SliceRecorder:
    """One ply-comanip-v0 world that records slices into their files."""

    def __init__(self, cfg: PlyDatasetConfig, seed: int, overrides: tuple[str, ...]) -> None:
        from shapeservo.tasks.ply_comanip import PlyComanipTask

        self.cfg, self.seed = cfg, seed
        self.task = PlyComanipTask(task_config(cfg, overrides), seed=seed)
        self.preprocess = PlyPreprocessor(cfg.preprocess)
        self.grid = cfg.grid.displacements()

    def record(self, s: Slice, out: Path) -> None:
        """Record slice ``s`` into its file, going on from its partial file when a run was cut."""
        task, cfg = self.task, self.cfg
        i = task.camera.intrinsics
        facts = {"grid": to_dict(cfg.grid), "preprocess": cfg.preprocess.to_dict(),
                 "intrinsics": {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}}
        partial = partial_path(out, s)
        rows: dict[str, list[Any]] = {k: [] for k in ("images", "displacement", "position", "shot", "tool", "hands")}
        if partial.exists():  # a cut run's finished points
            done = _read_slice(partial, s, self.seed, cfg.preprocess.size, whole=False)
            for key in rows:
                rows[key] = list(done[key])
        finished = set(int(p) for p in rows["position"])
        task.place(s.placement, self.grid[s.origin])
        midpoint = task.hands.midpoint()
        with Safety(task.robot) as robot:
            for position in s.positions:
                if position in finished:
                    continue
                move_to(robot, midpoint - self.grid[position], cfg.move_speed)
                hold(robot, cfg.settle_s)
                task.camera.camera.reseed([self.seed, s.placement, position])
                for shot in range(cfg.shots):
                    if shot:
                        task.settle(SHOT_INTERVAL_S)
                    try:
                        image = self.preprocess.single(task.camera.capture())
                    except BadInput as exc:
                        raise BadInput(f"ply dataset: placement {s.placement}, position {position}: {exc}") from exc
                    for key, value in (("images", image), ("displacement", task.displacement()),
                                       ("position", position), ("shot", shot), ("tool", robot.state().q),
                                       ("hands", task.hands.positions())):
                        rows[key].append(value)
                _write_slice(partial, s, self.seed, rows, facts, compress=False)
        _write_slice(slice_path(out, s), s, self.seed, rows, facts, compress=True)
        partial.unlink(missing_ok=True)

    def close(self) -> None:
        self.task.close()


ROWS = ("images", "displacement", "position", "shot", "tool", "hands")


def _write_slice(path: Path, s: Slice, seed: int, rows: dict[str, list[Any]], facts: dict[str, Any],
                 compress: bool) -> None:
    """The rows (one per image) of slice ``s`` into ``path``, whole; gzip when ``compress``."""
    images = np.asarray(rows["images"], dtype=np.float32)
    packing = {"compression": "gzip", "compression_opts": 4, "chunks": (1, *images.shape[1:])} if compress else {}
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "placement": s.placement,
                        "column": s.column, "seed": seed, **{k: json.dumps(v) for k, v in facts.items()}})
        f.create_dataset("images", data=images, **packing)
        for key in ROWS[1:]:
            f.create_dataset(key, data=np.asarray(rows[key]))


def _finished(path: Path, s: Slice, seed: int, size: int) -> bool:
    """Whether slice ``s``'s file ``path`` is there (whole: files are renamed into place when
    complete); CorruptFile when one is there but damaged or foreign, which a rerun must not
    overwrite blindly."""
    if not path.exists():
        return False
    _read_slice(path, s, seed, size)
    return True


def _checked_rows(path: Path, arrays: dict[str, Any], size: int) -> dict[str, np.ndarray]:
    """A slice's rows as read-only arrays: images (n, size, size) float32 m, displacement and tool
    (n, 3) m, hands (n, 2, 3) m, all finite; position, shot (n,) integers. CorruptFile naming
    ``path`` and the mismatch otherwise."""
    dtypes = {"images": np.float32, "position": np.int64, "shot": np.int64}  # the rest float64
    for key in ("position", "shot"):
        if (dtype := np.asarray(arrays[key]).dtype).kind not in "iu":
            raise CorruptFile(f"{path}: {key} must hold integers, got {dtype}")
    n = np.size(arrays["position"])
    shapes = {"images": (n, size, size), "displacement": (n, 3), "position": (n,), "shot": (n,), "tool": (n, 3),
              "hands": (n, 2, 3)}
    try:
        return {k: as_array(k, arrays[k], shape, dtypes.get(k, np.float64), finite=True, copy=False)
                for k, shape in shapes.items()}
    except BadInput as exc:
        raise CorruptFile(f"{path}: {exc}; a slice of {n} images of the dataset's {size} x {size} pixels "
                          "(preprocess.size) expected") from exc


def _read_slice(path: Path, s: Slice, seed: int, size: int, whole: bool = True) -> dict[str, np.ndarray]:
    """The arrays of slice ``s``'s file (or, not ``whole``, its partial file: a prefix of its
    points) of ``size``-pixel images; CorruptFile when it is unreadable, not ours, of another slice
    or seed, of arrays of other shapes or types (``_checked_rows``), or incomplete."""
    try:
        with h5py.File(path, "r") as f:
            if attr_text(f.attrs.get("format")) != FORMAT or f.attrs.get("format_version") != FORMAT_VERSION:
                raise CorruptFile(f"{path}: not a slice of a shapeservo ply dataset (format "
                                  f"{f.attrs.get('format')!r} version {f.attrs.get('format_version')!r})")
            owner = (int(f.attrs["placement"]), int(f.attrs["column"]), int(f.attrs["seed"]))
            arrays = {k: f[k][()] for k in ROWS}
    except CorruptFile:
        raise
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise CorruptFile(f"{path}: cannot read the slice ({type(exc).__name__}: {exc})") from exc
    if owner != (s.placement, s.column, seed):
        raise CorruptFile(f"{path}: holds placement {owner[0]}, grid x {owner[1]}, seed {owner[2]}; this dataset "
                          f"expects placement {s.placement}, grid x {s.column}, seed {seed}")
    arrays = _checked_rows(path, arrays, size)
    n = len(arrays["position"])
    if whole and n == 0:
        raise CorruptFile(f"{path}: holds no images")
    visited = list(dict.fromkeys(int(p) for p in arrays["position"]))  # in the order the tool came
    expected = list(s.positions) if whole else list(s.positions[: len(visited)])
    if visited != expected:
        raise CorruptFile(f"{path}: its grid points {visited[:5]}... are not the slice's {expected[:5]}...")
    arrays["placement"] = np.full(n, s.placement)
    return arrays


def load(out: str | Path) -> PlySamples:
    """The dataset in folder ``out``, ordered by (placement, position, shot); CorruptFile naming the
    file when the manifest or a slice is missing, truncated, foreign or of another version."""
    from shapeservo.tasks.ply_comanip import PLACEMENTS

    out = Path(out)
    manifest = read_manifest(out, FORMAT, FORMAT_VERSION, WHAT)
    try:
        cfg = from_saved(PlyDatasetConfig, manifest["config"], path="config")
        seed = int(manifest["seed"])
    except (KeyError, TypeError, ValueError, ConfigError) as exc:  # BadInput is a ValueError
        raise CorruptFile(f"{out}: the manifest does not describe a ply dataset ({exc})") from exc
    parts = []
    for s in slices(cfg, len(PLACEMENTS), seed):
        path = slice_path(out, s)
        if not path.exists():
            raise CorruptFile(f"{path}: missing; rerun `shapeservo dataset ply --out {out}` to record it")
        parts.append(_read_slice(path, s, seed, cfg.preprocess.size))
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in ("images", "displacement", "position", "shot",
                                                                     "placement")}
    order = np.lexsort((arrays["shot"], arrays["position"], arrays["placement"]))
    try:
        return PlySamples(images=arrays["images"][order].astype(np.float32),
                          displacement=arrays["displacement"][order], placement=arrays["placement"][order],
                          position=arrays["position"][order], shot=arrays["shot"][order], meta=manifest)
    except BadInput as exc:
        raise CorruptFile(f"{out}: {exc}") from exc
