"""File helpers the on-disk formats share."""

from __future__ import annotations

import json
import os
import pickle
import tempfile
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from shapeservo.errors import BadInput, CorruptFile

MANIFEST = "manifest.json"  # the file that describes a dataset folder


def output_folder(folder: str | Path, what: str) -> Path:
    """``folder`` created (with its parents) and checked writable before any work goes into it;
    BadInput naming ``what`` it is for when it cannot be (a file in its way, no permission)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise BadInput(f"{what}: cannot write into {folder} ({exc.strerror or exc})") from exc
    return folder


def output_file(path: str | Path, what: str) -> Path:
    """``path`` checked to be writable as a file before any work goes into it: not a folder, its
    folder created and writable (:func:`output_folder`); BadInput naming ``what`` otherwise."""
    path = Path(path)
    if path.is_dir():
        raise BadInput(f"{what}: {path} is a folder; a file cannot replace it")
    output_folder(path.parent, what)
    return path


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` (its folder created) to write to; it replaces ``path`` when
    the block ends without an error and is removed otherwise, so a reader never sees half a file.
    The file gets the permissions a plain ``open`` gives (0666 less the umask; mkstemp's are 0600)."""
    path = output_file(path, f"writing {Path(path).name}")
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> Path:
    """``text`` written to ``path`` through :func:`atomic_path`: a reader never sees half of it."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def attr_text(value: Any) -> str | None:
    """An HDF5 string attribute as str (h5py gives bytes for fixed-length strings), else None."""
    if isinstance(value, bytes | np.bytes_):
        return value.decode("utf-8", errors="replace")
    return value if isinstance(value, str) else None


def write_torch_file(path: Path, fmt: str, version: int, state: dict[str, Any]) -> None:
    """``state`` saved by ``torch.save`` at ``path`` atomically, tagged with ``fmt`` and ``version``."""
    import torch

    with atomic_path(path) as tmp:
        torch.save({"format": fmt, "format_version": version, **state}, tmp)


def read_torch_file(path: Path, fmt: str, version: int, what: str) -> dict[str, Any]:
    """A file of ``write_torch_file`` read with ``torch.load(weights_only=True)`` and checked to be
    ``fmt`` at ``version``; CorruptFile naming ``path`` and ``what`` it should be otherwise."""
    import torch

    if not path.is_file():
        raise CorruptFile(f"{path}: no such file")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as exc:  # torch's safe loader: another kind of file, or arbitrary objects
        raise CorruptFile(f"{path}: not a shapeservo {what}: torch's weights-only loader cannot read it (another "
                          "kind of file, or Python objects beyond tensors and plain data, which are never "
                          "unpickled here)") from exc
    except Exception as exc:  # torch raises many types (zip, runtime, EOF) for a damaged file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise CorruptFile(f"{path}: cannot read it as a torch checkpoint ({type(exc).__name__}: {first})") from exc
    if not isinstance(state, dict) or state.get("format") != fmt:
        raise CorruptFile(f"{path}: not a shapeservo {what} (format "
                          f"{state.get('format') if isinstance(state, dict) else type(state).__name__!r})")
    if state.get("format_version") != version:
        raise CorruptFile(f"{path}: format version {state.get('format_version')}, this shapeservo reads {version}")
    return state


def write_manifest(out: Path, manifest: dict[str, Any]) -> None:
    """``out``/manifest.json, written atomically."""
    with atomic_path(out / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=2))


def read_manifest(out: Path, fmt: str, version: int, what: str) -> dict[str, Any]:
    """The manifest of dataset folder ``out``; CorruptFile when it is unreadable, not of format
    ``fmt`` (a ``what``, for the message) or of another version."""
    path = out / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CorruptFile(f"{path}: cannot read the {what}'s manifest ({type(exc).__name__}: {exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != fmt:
        raise CorruptFile(f"{path}: not a shapeservo {what} (format {manifest.get('format')!r}, "
                          f"expected {fmt!r})" if isinstance(manifest, dict) else f"{path}: not a manifest")
    if manifest.get("format_version") != version:
        raise CorruptFile(f"{path}: format version {manifest.get('format_version')}, this shapeservo reads {version}")
    return manifest


def claim(out: Path, manifest: dict[str, Any], same: Sequence[str], what: str) -> dict[str, Any]:
    """Write ``manifest`` into folder ``out`` (a new dataset), or check that the one there describes
    the same dataset (equal values of the keys ``same``) and return it: a resumed recording goes on
    into it. BadInput when it describes another one."""
    if not (out / MANIFEST).exists():
        write_manifest(out, manifest)
        return manifest
    old = read_manifest(out, manifest["format"], manifest["format_version"], what)
    if any(old.get(k) != manifest[k] for k in same):
        raise BadInput(f"{out} holds another {what} ({', '.join(f'{k}={old.get(k)!r}' for k in same)}); "
                       "record into a new folder")
    return old
