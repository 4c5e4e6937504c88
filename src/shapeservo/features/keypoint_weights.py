"""The keypoint network's files (``shapeservo train keypoints``): what they hold and how they are
read back. Every file is a dict saved by ``torch.save`` and read with
``torch.load(weights_only=True)``: ``format``, ``format_version``, ``net`` (the KeypointNetConfig
as a dict), ``model`` (the state dict), ``normalisation`` (centre, scale), ``num_points`` (the
trained cloud size) and, for a detector, ``selected`` (the servo's keypoint ids); a checkpoint
adds the optimiser, epoch and history."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shapeservo.config import from_saved
from shapeservo.errors import ConfigError, CorruptFile
from shapeservo.features.keypoint_net import KeypointNet, KeypointNetConfig
from shapeservo.offline.files import read_torch_file

FORMAT = "shapeservo-keypoint-net"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Normalisation:
    """x_normalised = (x - centre) / scale; centre (3,) m, scale m."""

    centre: tuple[float, float, float]
    scale: float

    @classmethod
    def of(cls, clouds: Sequence[np.ndarray]) -> Normalisation:
        points = np.concatenate([np.asarray(c).reshape(-1, 3) for c in clouds])
        centre = points.mean(axis=0)
        return cls(tuple(float(v) for v in centre), float(np.linalg.norm(points - centre, axis=1).max()))

    def apply(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points) - np.asarray(self.centre)) / self.scale

    def undo(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points) * self.scale + np.asarray(self.centre)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint or detector file, checked to be ours; CorruptFile otherwise."""
    return read_torch_file(path, FORMAT, FORMAT_VERSION, "keypoint network")


def net_config(state: dict[str, Any], path: Path) -> KeypointNetConfig:
    try:
        return from_saved(KeypointNetConfig, state["net"], path="net")
    except (KeyError, TypeError, ConfigError, ValueError) as exc:  # BadInput is a ValueError
        raise CorruptFile(f"{path}: no valid network config ({type(exc).__name__}: {exc})") from exc


def build_net(state: dict[str, Any], path: Path) -> KeypointNet:
    """The network of a checkpoint or detector file, weights loaded; CorruptFile when they do not fit."""
    net = KeypointNet(net_config(state, path))
    try:
        net.load_state_dict(state["model"])
    except (KeyError, RuntimeError, TypeError) as exc:
        raise CorruptFile(f"{path}: weights do not fit the network ({type(exc).__name__}: {exc})") from exc
    return net


def normalisation_of(state: dict[str, Any], path: Path) -> Normalisation:
    try:
        centre, scale = state["normalisation"]["centre"], float(state["normalisation"]["scale"])
        norm = Normalisation(tuple(float(v) for v in centre), scale)
    except (KeyError, TypeError, ValueError) as exc:
        raise CorruptFile(f"{path}: no valid normalisation ({type(exc).__name__}: {exc})") from exc
    if len(norm.centre) != 3 or not np.isfinite(norm.centre).all() or not (np.isfinite(scale) and scale > 0):
        raise CorruptFile(f"{path}: bad normalisation {norm}")
    return norm


def num_points_of(state: dict[str, Any], path: Path) -> int:
    """The cloud size the network was trained on (a detector reads clouds of this size only)."""
    n = state.get("num_points")
    if not isinstance(n, int) or n < 1:
        raise CorruptFile(f"{path}: no valid cloud size (num_points {n!r})")
    return n
