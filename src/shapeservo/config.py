"""Nested frozen-dataclass configs: dict round trips and ``key.sub=value`` overrides.

Each configurable class keeps its frozen config dataclass beside it (docs/architecture.md, Conventions);
this module only walks them, so ``--set object.stiffness_scale=0.5`` works on any of them.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from shapeservo.errors import ConfigError

C = TypeVar("C")


class _Loader(yaml.SafeLoader):
    """YAML with 1.2's floats: ``1e7`` and ``1E-3`` are numbers (YAML 1.1 needs ``1.0e+7``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\d[\d_]*\.?\d*|\.\d+)[eE][-+]?\d+$|^[-+]?(?:\d[\d_]*)?\.\d*(?:[eE][-+]?\d+)?$"
               r"|^[-+]?\.(?:inf|Inf|INF)$|^\.(?:nan|NaN|NAN)$"),
    list("-+0123456789."),
)


def load_yaml(text: str) -> Any:
    """``text`` parsed as YAML with 1.2-style floats (see _Loader)."""
    return yaml.load(text, Loader=_Loader)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (tuples become lists), for YAML and JSON."""
    if not dataclasses.is_dataclass(cfg):
        raise ConfigError(f"to_dict needs a dataclass instance, got {type(cfg).__name__}")

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    return plain(cfg)


def _coerce(path: str, value: Any, hint: Any, current: Any) -> Any:
    """Check ``value`` against the field's annotation, converting where it is lossless."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        hint = next(a for a in args if a is not type(None))
        origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping for {hint.__name__}, got {value!r}")
        return from_dict(hint, value, base=current, path=path)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        args = typing.get_args(hint)
        if args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)} ({value!r})")
            return tuple(_coerce(f"{path}[{i}]", v, a, None) for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        return tuple(_coerce(f"{path}[{i}]", v, item, None) for i, v in enumerate(value))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if hint in (bool, str) and not isinstance(value, hint):
        raise ConfigError(f"{path}: expected {hint.__name__}, got {value!r}")
    return value


def _check_known(cls: type, data: Mapping[str, Any], path: str) -> None:
    """ConfigError naming the keys of ``data`` that are no field of ``cls``."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{path or cls.__name__}: unknown field(s) {sorted(map(str, unknown))}; "
                          f"known: {sorted(names)}")


def from_dict(cls: type[C], data: Mapping[str, Any], base: C | None = None, path: str = "") -> C:
    """Build ``cls`` from ``data``, starting from ``base`` (or the defaults); unknown keys raise."""
    _check_known(cls, data, path)
    hints = typing.get_type_hints(cls)
    start = base if base is not None else cls()
    changes = {
        k: _coerce(f"{path}.{k}" if path else k, v, hints[k], getattr(start, k)) for k, v in data.items()
    }
    return dataclasses.replace(start, **changes)


def _missing_in(hint: Any, value: Any, where: str) -> list[str]:
    """The fields that ``value``, saved for a field annotated ``hint``, leaves out of the config
    dataclasses it holds (the field's own, an Optional one's, a tuple's items')."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if dataclasses.is_dataclass(hint):
        return _missing_fields(hint, value, where) if isinstance(value, Mapping) else []
    if typing.get_origin(hint) is tuple and isinstance(value, list | tuple):
        args = typing.get_args(hint)
        items = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        return [m for i, (h, v) in enumerate(zip(items, value)) for m in _missing_in(h, v, f"{where}[{i}]")]
    return []


def _missing_fields(cls: type, data: Mapping[str, Any], path: str) -> list[str]:
    """The fields of ``cls`` (and of the config dataclasses in its fields, Optional ones and
    tuples of them included) that ``data`` leaves out."""
    hints = typing.get_type_hints(cls)
    missing = []
    for f in dataclasses.fields(cls):
        where = f"{path}.{f.name}" if path else f.name
        missing += _missing_in(hints[f.name], data[f.name], where) if f.name in data else [where]
    return missing


def from_saved(cls: type[C], data: Mapping[str, Any], path: str = "") -> C:
    """Rebuild ``cls`` from what :func:`to_dict` wrote into a file (a dataset's manifest, a
    checkpoint): :func:`from_dict` with every field required, nested configs' too. A file that
    lacks one was written by another version, and a default in its place would silently describe
    another recording; ConfigError names the missing fields."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or cls.__name__}: expected a mapping of {cls.__name__}'s fields, got {data!r}")
    _check_known(cls, data, path)
    missing = _missing_fields(cls, data, path)
    if missing:
        raise ConfigError(f"{path or cls.__name__}: missing field(s) {missing}; a saved config holds all of them")
    return from_dict(cls, data, path=path)


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``["a.b=1", "c=[1, 2]"]`` -> ``{"a": {"b": 1}, "c": [1, 2]}`` (values parsed as YAML)."""
    tree: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r}: expected key=value")
        node = tree
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {part!r} is set both as a value and a section")
        try:
            node[parts[-1]] = load_yaml(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: the value is not valid YAML ({exc})") from exc
    return tree


PRESET_TASK = "task"  # a preset's top-level key naming the task it is for (a lab file's lab-v0)


def _preset_tree(path: str | Path) -> Mapping[str, Any]:
    try:
        tree = load_yaml(Path(path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:  # a binary file: not text at all
        raise ConfigError(f"preset {path}: cannot read it as YAML ({exc})") from exc
    if not isinstance(tree, Mapping):
        raise ConfigError(f"preset {path}: expected a mapping of config fields at the top level")
    return tree


def preset_task(path: str | Path) -> str | None:
    """The task a YAML preset names at its top (``task: lab-v0``), or None."""
    task = _preset_tree(path).get(PRESET_TASK)
    if task is not None and not isinstance(task, str):
        raise ConfigError(f"preset {path}: {PRESET_TASK} must be a task name, got {task!r}")
    return task


def preset_overrides(path: str | Path) -> list[str]:
    """A YAML preset (a nested mapping of config fields; ``task`` at its top names its task and is
    no field) as ``key.sub=value`` overrides."""
    tree = {k: v for k, v in _preset_tree(path).items() if k != PRESET_TASK}

    def flat(node: Mapping[str, Any], prefix: str) -> list[str]:
        items: list[str] = []
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, Mapping):
                items += flat(value, name + ".")
            else:
                text = yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()
                items.append(f"{name}={text}")
        return items

    return flat(tree, "")


def apply_overrides(cfg: C, items: Iterable[str]) -> C:
    """Return ``cfg`` with every ``key.sub=value`` override applied (types checked)."""
    return from_dict(type(cfg), parse_overrides(items), base=cfg)
