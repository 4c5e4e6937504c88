"""003 III-A's dataset in simulation: depth images of the ply at every grid displacement of every
hand placement, labelled with the human-robot displacement d from the poses.

The grid (``PlyGrid``) is x in [-0.15, 0.15], y in [0.5, 0.85], z in [-0.15, 0.15] m in 0.05 m
steps: 7 x 8 x 7 = 392 displacements per placement. 003 IV-A says 455 (and 8190 samples); no grid
of 0.05 m steps over those ranges has 455 points (455 = 5 x 7 x 13), so the ranges, which 003
states explicitly, decide; 9 placements x 392 x 2 images = 7056 samples.

The work is cut into slices, one per (placement, grid x): the world is reset, the hands take the
placement, then the tool visits the slice's (z, y) points in a snake (continuous motion through
Safety, 5 cm moves settle in about 0.4 s), and at each point ``shots`` images are taken 1/30 s
apart (the camera's rate: they differ by its depth noise). A slice does not depend on what ran
before it (its own reset and its own seeded noise), so slices run in any order on any number of
worker processes and a rerun after a kill records only the missing ones.

Layout of ``DIR``: ``manifest.json`` (format, version, seed, the grid, the placements, the fraction,
the camera intrinsics, the preprocessing, the task overrides) and one HDF5 file per slice,
``p<placement>_x<i>.h5``: ``images`` (n, S, S) float32 preprocessed depth (m, 0 = masked out;
``perception/ply_preprocess.py``), ``displacement`` (n, 3) d (m, tool axes), ``position`` (n,) the
grid index, ``shot`` (n,), ``tool`` (n, 3) and ``hands`` (n, 2, 3) the poses (m, tool axes).
"""

from __future__ import annotations

import json
import multiprocessing
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

import shapeservo
from shapeservo.config import apply_overrides
from shapeservo.errors import BadInput, CorruptFile
from shapeservo.offline.files import atomic_path, attr_text, claim, read_manifest, write_manifest
from shapeservo.offline.ply_data import PlySamples
from shapeservo.perception.ply_preprocess import PlyPreprocessConfig, PlyPreprocessor
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.types import check_number

FORMAT = "shapeservo-ply-dataset"
FORMAT_VERSION = 1
WHAT = "ply dataset"
SHOT_INTERVAL_S = 1 / 30  # 003's Azure Kinect runs at 30 Hz


@dataclass(frozen=True)
class PlyGrid:
    """The displacements d of 003 III-A / IV-A: each axis from its lower to its upper bound (m) in
    ``step`` m steps, both bounds included."""

    x: tuple[float, float] = (-0.15, 0.15)
    y: tuple[float, float] = (0.5, 0.85)
    z: tuple[float, float] = (-0.15, 0.15)
    step: float = 0.05

    def __post_init__(self) -> None:
        check_number("grid.step", self.step, above=0)
        for axis in "xyz":
            lo, hi = getattr(self, axis)
            check_number(f"grid.{axis}[0]", lo)
            check_number(f"grid.{axis}[1]", hi, at_least=lo)

    def values(self, axis: str) -> np.ndarray:
        """(k,) the grid's values along ``axis`` ("x", "y" or "z")."""
        lo, hi = getattr(self, axis)
        count = int(np.floor((hi - lo) / self.step + 1e-9)) + 1
        return np.round(lo + self.step * np.arange(count), 9)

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
    (indices into ``PlyGrid.displacements``) in the order the tool visits them."""

    placement: int
    column: int
    positions: tuple[int, ...]


def slices(cfg: PlyDatasetConfig, placements: int, seed: int) -> list[Slice]:
    """Every slice of the dataset: per placement and grid x, the (z, y) points in a snake (y up,
    then down at the next z), the seeded ``fraction`` of them kept in that order."""
    nx, ny, nz = (len(cfg.grid.values(a)) for a in "xyz")
    out = []
    for p in range(placements):
        for i in range(nx):
            order = [(i * nz + k) * ny + (j if k % 2 == 0 else ny - 1 - j) for k in range(nz) for j in range(ny)]
            if cfg.fraction < 1:
                rng = np.random.default_rng([seed, p, i])
                keep = max(1, int(round(cfg.fraction * len(order))))
                chosen = set(rng.choice(len(order), size=keep, replace=False).tolist())
                order = [o for n, o in enumerate(order) if n in chosen]
            out.append(Slice(p, i, tuple(order)))
    return out


def slice_path(out: Path, s: Slice) -> Path:
    return out / f"p{s.placement}_x{s.column}.h5"


def record(out: str | Path, cfg: PlyDatasetConfig | None = None, seed: int = 0, overrides: tuple[str, ...] = (),
           workers: int = 1, progress: bool = True) -> PlySamples:
    """Record the dataset into folder ``out`` (the module's docstring); slices already there are
    kept. ``overrides``: ``key=value`` settings of ply-comanip-v0's config. BadInput when ``out``
    holds another dataset; CorruptFile when a slice file there is damaged or foreign."""
    from shapeservo.tasks.ply_comanip import PLACEMENTS

    cfg = cfg or PlyDatasetConfig()
    check_number("workers", workers, integer=True, at_least=1)
    out = Path(out)
    manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "seed": seed, "config": _plain(asdict(cfg)),
                "overrides": list(overrides), "placements": [list(p) for p in PLACEMENTS],
                "grid": cfg.grid.displacements().tolist(), "shapeservo_version": shapeservo.__version__}
    manifest = claim(out, manifest, ("seed", "config", "overrides"), WHAT)
    todo = [s for s in slices(cfg, len(PLACEMENTS), seed) if not _finished(slice_path(out, s))]
    total = sum(len(s.positions) for s in todo) * cfg.shots
    with tqdm(total=total, desc="ply dataset", unit="image", disable=not progress) as bar:
        for s, intrinsics in _run(todo, out, cfg, seed, overrides, workers):
            bar.update(len(s.positions) * cfg.shots)
            if "intrinsics" not in manifest:
                manifest["intrinsics"] = intrinsics  # known once a world was built
                write_manifest(out, manifest)
    return load(out)


def _plain(value: Any) -> Any:
    """``value`` with tuples as lists: what JSON gives back, so a manifest compares equal after a round trip."""
    return json.loads(json.dumps(value))


def _run(todo: list[Slice], out: Path, cfg: PlyDatasetConfig, seed: int, overrides: tuple[str, ...],
         workers: int) -> Iterator[tuple[Slice, dict[str, Any]]]:
    """Record the slices ``todo``, yielding each with the camera's intrinsics as it finishes."""
    if workers == 1 or len(todo) <= 1:
        recorder = SliceRecorder(cfg, seed, overrides)
        try:
            for s in todo:
                yield s, recorder.record(s, out)
        finally:
            recorder.close()
        return
    context = multiprocessing.get_context("spawn")  # no GL context or torch state crosses into a worker
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker,
                             initargs=(cfg, seed, overrides)) as pool:
        futures = {pool.submit(_record_in_worker, s, out): s for s in todo}
        for future in as_completed(futures):
            yield futures[future], future.result()


_WORKER: SliceRecorder | None = None


def _init_worker(cfg: PlyDatasetConfig, seed: int, overrides: tuple[str, ...]) -> None:
    global _WORKER
    _WORKER = SliceRecorder(cfg, seed, overrides)


def _record_in_worker(s: Slice, out: Path) -> dict[str, Any]:
    if _WORKER is None:
        raise RuntimeError("ply dataset worker used before its initializer ran")
    return _WORKER.record(s, out)


class SliceRecorder:
    """One ply-comanip-v0 world that records slices into their files."""

    def __init__(self, cfg: PlyDatasetConfig, seed: int, overrides: tuple[str, ...]) -> None:
        from shapeservo.tasks.ply_comanip import PlyComanipConfig, PlyComanipTask

        self.cfg, self.seed = cfg, seed
        task_cfg = apply_overrides(PlyComanipConfig(), list(overrides))
        self.task = PlyComanipTask(replace(task_cfg, start=tuple(cfg.grid.displacements()[0])), seed=seed)
        self.preprocess = PlyPreprocessor(cfg.preprocess)
        self.grid = cfg.grid.displacements()

    def record(self, s: Slice, out: Path) -> dict[str, Any]:
        """Record slice ``s`` into its file; returns the camera's intrinsics (a dict)."""
        task, cfg = self.task, self.cfg
        task.camera.camera.reseed([self.seed, s.placement, s.column])
        task.place(s.placement, self.grid[s.positions[0]])
        midpoint = task.hands.midpoint()
        rows: dict[str, list[Any]] = {k: [] for k in ("images", "displacement", "position", "shot", "tool", "hands")}
        with Safety(task.robot) as robot:
            for position in s.positions:
                move_to(robot, midpoint - self.grid[position], cfg.move_speed)
                hold(robot, cfg.settle_s)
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
        _write_slice(slice_path(out, s), s, self.seed, {k: np.asarray(v) for k, v in rows.items()})
        i = task.camera.intrinsics
        return {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}

    def close(self) -> None:
        self.task.close()


def _write_slice(path: Path, s: Slice, seed: int, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "placement": s.placement,
                        "column": s.column, "seed": seed})
        f.create_dataset("images", data=arrays["images"].astype(np.float32), compression="gzip", compression_opts=4,
                         chunks=(1, *arrays["images"].shape[1:]))
        for key in ("displacement", "position", "shot", "tool", "hands"):
            f.create_dataset(key, data=arrays[key])


def _finished(path: Path) -> bool:
    """Whether slice file ``path`` is there (whole: files are renamed into place when complete);
    CorruptFile when one is there but damaged or foreign, which a rerun must not overwrite blindly."""
    if not path.exists():
        return False
    _read_slice(path)
    return True


def _read_slice(path: Path) -> dict[str, np.ndarray]:
    try:
        with h5py.File(path, "r") as f:
            if attr_text(f.attrs.get("format")) != FORMAT or f.attrs.get("format_version") != FORMAT_VERSION:
                raise CorruptFile(f"{path}: not a slice of a shapeservo ply dataset (format "
                                  f"{f.attrs.get('format')!r} version {f.attrs.get('format_version')!r})")
            arrays = {k: f[k][()] for k in ("images", "displacement", "position", "shot")}
            arrays["placement"] = np.full(len(arrays["position"]), int(f.attrs["placement"]))
    except CorruptFile:
        raise
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise CorruptFile(f"{path}: cannot read the slice ({type(exc).__name__}: {exc})") from exc
    n = len(arrays["images"])
    if arrays["images"].ndim != 3 or any(len(arrays[k]) != n for k in arrays) or n == 0:
        raise CorruptFile(f"{path}: arrays of inconsistent shapes")
    return arrays


def load(out: str | Path) -> PlySamples:
    """The dataset in folder ``out``, ordered by (placement, position, shot); CorruptFile naming the
    file when the manifest or a slice is missing, truncated, foreign or of another version."""
    from shapeservo.tasks.ply_comanip import PLACEMENTS

    out = Path(out)
    manifest = read_manifest(out, FORMAT, FORMAT_VERSION, WHAT)
    try:
        cfg = dataset_config(manifest["config"])
        seed = int(manifest["seed"])
    except (KeyError, TypeError, ValueError, BadInput) as exc:
        raise CorruptFile(f"{out}: the manifest does not describe a ply dataset ({exc})") from exc
    parts = []
    for s in slices(cfg, len(PLACEMENTS), seed):
        path = slice_path(out, s)
        if not path.exists():
            raise CorruptFile(f"{path}: missing; rerun `shapeservo dataset ply --out {out}` to record it")
        parts.append(_read_slice(path))
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.lexsort((arrays["shot"], arrays["position"], arrays["placement"]))
    try:
        return PlySamples(images=arrays["images"][order].astype(np.float32),
                          displacement=arrays["displacement"][order], placement=arrays["placement"][order],
                          position=arrays["position"][order], shot=arrays["shot"][order], meta=manifest)
    except BadInput as exc:
        raise CorruptFile(f"{out}: {exc}") from exc


def dataset_config(plain: dict[str, Any]) -> PlyDatasetConfig:
    """The PlyDatasetConfig a manifest's ``config`` (plain JSON) describes."""
    plain = dict(plain)
    grid = PlyGrid(**{k: tuple(v) if isinstance(v, list) else v for k, v in plain.pop("grid").items()})
    preprocess = PlyPreprocessConfig.from_dict(plain.pop("preprocess"))
    return PlyDatasetConfig(grid=grid, preprocess=preprocess, **plain)
