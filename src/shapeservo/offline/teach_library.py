"""The teach library on disk (002 III): every taught force with the frames of the shape before and
after it, as HDF5.

Layout: attributes ``format`` ("shapeservo-teach-library"), ``format_version``, ``task``,
``key`` (what the library was taught on: a digest of the object, hand, press, cameras and taught
forces, so a library of another dough is never used by mistake), ``config`` (JSON) and
``shapeservo_version``; one group ``record_<k>`` per taught press sequence of P forces with ``force_point`` (P, 3),
``force_direction`` (P, 3), ``force_magnitude`` (P,) N, and groups ``initial`` / ``final``,
each a frame: one group ``view_<j>`` per camera with ``depth`` (H, W), ``segmentation`` and
``rgb`` where the frame has them,
``T_world_cam`` (4, 4), attribute ``intrinsics`` (JSON) and ``stamp``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import h5py

import shapeservo
from shapeservo.errors import BadInput, CorruptFile
from shapeservo.offline.files import atomic_path, attr_text
from shapeservo.types import CameraIntrinsics, Force, Frame, TeachRecord

FORMAT = "shapeservo-teach-library"
FORMAT_VERSION = 2  # 2: a record holds a sequence of forces


def _write_frame(group: h5py.Group, frame: Frame) -> None:
    for j, view in enumerate(frame.all_views):
        g = group.create_group(f"view_{j}")
        g.create_dataset("depth", data=view.depth, compression="gzip")
        for name in ("segmentation", "rgb"):
            if getattr(view, name) is not None:
                g.create_dataset(name, data=getattr(view, name), compression="gzip")
        g.create_dataset("T_world_cam", data=view.T_world_cam)
        g.attrs.update({"intrinsics": json.dumps(asdict(view.intrinsics)), "stamp": view.stamp})


def _read_frame(group: h5py.Group) -> Frame:
    views = []
    for j in range(len(group)):
        g = group[f"view_{j}"]
        seg = g["segmentation"][()] if "segmentation" in g else None
        rgb = g["rgb"][()] if "rgb" in g else None
        intrinsics = CameraIntrinsics(**json.loads(attr_text(g.attrs["intrinsics"])))
        views.append(Frame(depth=g["depth"][()], intrinsics=intrinsics, T_world_cam=g["T_world_cam"][()],
                           stamp=float(g.attrs["stamp"]), segmentation=seg, rgb=rgb))
    if not views:
        raise CorruptFile(f"{group.name}: a frame without views")
    return replace(views[0], views=tuple(views[1:]))


def _config_text(config: dict[str, Any]) -> str:
    """``config`` as JSON; BadInput when it is not JSON-serialisable."""
    try:
        return json.dumps(config)
    except (TypeError, ValueError) as exc:  # an object JSON has no form for; a circular reference
        raise BadInput(f"teach library: the config must be JSON-serialisable ({type(exc).__name__}: {exc})") from exc


def save_library(path: str | Path, records: list[TeachRecord], task: str, key: str, config: dict[str, Any]) -> Path:
    """Write ``records`` to ``path`` atomically (its folder created); BadInput, nothing written,
    without records (``load_library`` would refuse the file) or with a config JSON cannot hold."""
    if not records:
        raise BadInput(f"teach library {path}: no records to save (a library without records cannot be loaded)")
    text = _config_text(config)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "task": task, "key": key,
                        "config": text, "shapeservo_version": shapeservo.__version__})
        for k, record in enumerate(records):
            g = f.create_group(f"record_{k}")
            g.create_dataset("force_point", data=[f.point for f in record.forces])
            g.create_dataset("force_direction", data=[f.direction for f in record.forces])
            g.create_dataset("force_magnitude", data=[f.magnitude for f in record.forces])
            _write_frame(g.create_group("initial"), record.initial)
            _write_frame(g.create_group("final"), record.final)
    return Path(path)


def load_library(path: str | Path, key: str | None = None) -> list[TeachRecord]:
    """The records at ``path``; CorruptFile when it is missing, not HDF5, truncated, not a teach
    library, of another format version, malformed, or (``key`` given) taught on something else."""
    path = Path(path)
    if not path.is_file():
        raise CorruptFile(f"{path}: no such teach library")
    try:
        with h5py.File(path, "r") as f:
            if attr_text(f.attrs.get("format")) != FORMAT:
                raise CorruptFile(f"{path}: not a shapeservo teach library (format {f.attrs.get('format')!r})")
            if f.attrs.get("format_version") != FORMAT_VERSION:
                raise CorruptFile(f"{path}: format version {f.attrs.get('format_version')}, "
                                  f"this shapeservo reads {FORMAT_VERSION}")
            if key is not None and attr_text(f.attrs.get("key")) != key:
                raise CorruptFile(f"{path}: taught on another object, hand or set of forces (key "
                                  f"{attr_text(f.attrs.get('key'))}, this task's is {key}); teach again "
                                  "(delete the file) or point teach.library elsewhere")
            records = []
            for k in range(len([name for name in f if name.startswith("record_")])):
                g = f[f"record_{k}"]
                columns = (g["force_point"][()], g["force_direction"][()], g["force_magnitude"][()])
                forces = tuple(Force(p, d, float(f)) for p, d, f in zip(*columns, strict=True))
                records.append(TeachRecord(forces, _read_frame(g["initial"]), _read_frame(g["final"])))
    except CorruptFile:
        raise
    except (OSError, KeyError, TypeError, ValueError) as exc:  # BadInput and JSON errors are ValueErrors
        raise CorruptFile(f"{path}: cannot read the teach library ({type(exc).__name__}: {exc})") from exc
    if not records:
        raise CorruptFile(f"{path}: a teach library without records")
    return records


def library_key(config: dict[str, Any]) -> str:
    """A digest of ``config`` (JSON-able): what a library was taught on (and the format it is
    written in, so a cached library of an older format is taught again, not misread)."""
    keyed = {**config, "format_version": FORMAT_VERSION}
    return hashlib.sha256(json.dumps(keyed, sort_keys=True, default=str).encode()).hexdigest()[:16]


def default_library_path(task: str, key: str) -> Path:
    """Where a task's library is cached when none is named: $SHAPESERVO_CACHE (default
    ~/.cache/shapeservo)/teach/<task>-<key>.h5."""
    root = Path(os.environ.get("SHAPESERVO_CACHE", Path.home() / ".cache" / "shapeservo"))
    return root / "teach" / f"{task}-{key}.h5"
