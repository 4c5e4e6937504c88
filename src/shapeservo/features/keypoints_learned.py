"""keypoints-learned: 001's self-supervised keypoint detector as a servo feature (001 IV-A, IV-B).

The trained network (``shapeservo train keypoints``, :mod:`shapeservo.offline.keypoint_training`)
finds K keypoints on the cloud, each a softmax-weighted mean of the cloud's points (eq. 1); the
feature stacks a of them, S in R^{3a}, in the world frame (m). Which a: the ones chosen at
training inside the task's region of interest (001 footnote 3), or ``keypoint_ids``. The weights
come from ``weights`` (``--set feature.weights=PATH`` to a ``keypoints.pt``). No ground truth is
read: it runs unchanged on a real camera's cloud of the trained size.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from shapeservo.errors import BadInput, ConfigError, CorruptFile, NotFitted
from shapeservo.features.keypoint_net import KeypointNet, prepare
from shapeservo.features.keypoint_weights import build_net, load_checkpoint, net_config, normalisation_of, num_points_of
from shapeservo.types import ObjectInfo, Percept, as_array, check_number


@dataclass(frozen=True)
class LearnedKeypointsConfig:
    """weights: a trained detector file ("" until one is given); count: a, the keypoints in s;
    keypoint_ids: which of the K (None: the ones chosen at training)."""

    weights: str = ""
    count: int = 4
    keypoint_ids: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.weights, str):
            raise BadInput(f"keypoints-learned.weights must be a file path, got {self.weights!r}")
        check_number("keypoints-learned.count", self.count, integer=True, at_least=1)
        if self.keypoint_ids is not None:
            if len(self.keypoint_ids) != self.count:
                raise BadInput(f"keypoints-learned.keypoint_ids: {self.keypoint_ids!r} must name count = "
                               f"{self.count} keypoints")
            for i, k in enumerate(self.keypoint_ids):
                check_number(f"keypoints-learned.keypoint_ids[{i}]", k, integer=True, at_least=0)


class _Encoder(torch.nn.Module):
    """The encoder's keypoints with the levels' index tensors as plain arguments (what tracing takes)."""

    def __init__(self, net: KeypointNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, points: torch.Tensor, *indices: torch.Tensor) -> torch.Tensor:
        return self.net.encode(points, list(zip(indices[::2], indices[1::2])))[1]


def traced_encoder(net: KeypointNet, points: np.ndarray) -> Callable[..., torch.Tensor]:
    """``net``'s encoder (eval mode) traced, frozen and optimised by TorchScript for clouds of the
    shape of ``points`` (N, 3), normalised: ``f(points (1, N, 3), *indices) -> keypoints (1, K, 3)``,
    the indices ``prepare`` gives, flattened. It folds BatchNorm into the layers before it and cuts
    torch's per-op overhead: 11.6 -> 8.9 ms per 2048-point cloud here, the same keypoints to 1e-7.
    Shapes are fixed by the trace (one cloud size, one config): the Detector checks its input first."""
    example = (torch.as_tensor(points, dtype=torch.float32)[None],
               *[t for level in prepare(points, net.cfg) for t in level])
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape-derived constants: fixed by design
        # TorchScript is deprecated for torch.compile, which needs a C++ compiler at run time and
        # compiles for tens of seconds; TorchScript still runs, and needs neither
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(_Encoder(net).eval(), example, check_trace=False)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))


def trained_task(state: dict[str, Any], path: Path) -> str | None:
    """The task a detector (``task``) or checkpoint (``settings.dataset.task``) was trained on, None
    when it names none; CorruptFile when it names one that is no text."""
    settings = state.get("settings")
    dataset = settings.get("dataset") if isinstance(settings, dict) else None
    task = state.get("task", dataset.get("task") if isinstance(dataset, dict) else None)
    if task is not None and not (isinstance(task, str) and task):
        raise CorruptFile(f"{path}: no valid task name (task {task!r})")
    return task


class Detector:
    """A trained detector file (``keypoints.pt``, or a training's ``checkpoint.pt``):
    ``keypoints(points (N, 3)) -> (K, 3)`` and ``__call__(points) -> (keypoints (K, 3),
    reconstruction (R, 3))``, world frame (m);
    ``selected``: the ids chosen at training for the servo; ``task``: the task it was trained on
    (None when the file does not say); ``path``: its file. CorruptFile for a damaged or foreign file, BadInput for a
    cloud of another size than the network's or with non-finite points."""

    def __init__(self, path: Path) -> None:
        state = load_checkpoint(path)
        self.path = Path(path)
        self.cfg = net_config(state, path)
        self.net = build_net(state, path).eval()
        self.norm = normalisation_of(state, path)
        self.num_points = num_points_of(state, path)
        self.selected = tuple(int(k) for k in state.get("selected") or ())
        self.task = trained_task(state, path)
        self._encoder: Callable[..., torch.Tensor] | None = None

    def _input(self, points: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
        x = self.norm.apply(as_array("keypoint detector cloud", points, (self.num_points, 3), finite=True))
        return x, torch.as_tensor(x, dtype=torch.float32)[None]

    @torch.no_grad()
    def keypoints(self, points: np.ndarray) -> np.ndarray:
        """(K, 3) the keypoints on ``points`` (N, 3) by the encoder alone (what the servo needs),
        traced on the first call (``traced_encoder``)."""
        x, tensor = self._input(points)
        if self._encoder is None:
            self._encoder = traced_encoder(self.net, x)
        found = self._encoder(tensor, *[t for level in prepare(x, self.cfg) for t in level])
        return self.norm.undo(found[0].numpy().astype(np.float64))

    @torch.no_grad()
    def __call__(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, tensor = self._input(points)
        out = self.net(tensor, prepare(x, self.cfg))
        return (self.norm.undo(out.keypoints[0].numpy().astype(np.float64)),
                self.norm.undo(out.reconstruction[0].numpy().astype(np.float64)))


class LearnedKeypointsFeature:
    """s (3a,): the detector's chosen keypoints on the cloud (N, 3), world frame; BadInput for a
    cloud of another size than the network was trained on or with non-finite points; NotFitted
    while no weights are given."""

    learned = False
    config_class = LearnedKeypointsConfig
    point_dim = 3
    unit = "m"

    def __init__(self, cfg: LearnedKeypointsConfig | None = None) -> None:
        self.cfg = cfg or LearnedKeypointsConfig()
        self.dim = 3 * self.cfg.count
        self._detector: Detector | None = None
        if self.cfg.weights:
            self._detector = detector = Detector(Path(self.cfg.weights))
            ids = self.cfg.keypoint_ids if self.cfg.keypoint_ids is not None else detector.selected
            if len(ids) != self.cfg.count:
                raise BadInput(f"keypoints-learned: {self.cfg.weights} chose {len(ids)} keypoints, count is "
                               f"{self.cfg.count}; set feature.keypoint_ids")
            if max(ids) >= detector.cfg.num_keypoints:
                raise BadInput(f"keypoints-learned: keypoint id {max(ids)} of a network of "
                               f"{detector.cfg.num_keypoints} keypoints")
            self._ids = np.asarray(ids, dtype=int)

    def reset(self, info: ObjectInfo) -> None:
        """Nothing carries over between clouds: each is detected on its own. ConfigError when the
        detector was trained on another task than ``info.task`` (where both are known): its
        keypoints would be points of another object's shape, garbage with no error."""
        detector = self._detector
        if detector is not None and None not in (detector.task, info.task) and detector.task != info.task:
            raise ConfigError(f"keypoints-learned: {detector.path} is a detector trained on {detector.task}, and this "
                           f"is {info.task}; train one on {info.task} (shapeservo dataset keypoints, train keypoints)")

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Nothing to learn online (the network is trained offline)."""

    def __call__(self, percept: Percept) -> np.ndarray:
        if self._detector is None:
            raise NotFitted("keypoints-learned: no weights; train a detector (shapeservo train keypoints) "
                            "and pass it with --set feature.weights=PATH")
        return self._detector.keypoints(percept.cloud.points)[self._ids].ravel()
