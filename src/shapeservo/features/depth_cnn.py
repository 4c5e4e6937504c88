"""depth-cnn: 003's displacement estimate as a feature: the frame's ply depth, preprocessed and
averaged over the camera's last three frames (003 III-B), through the CNN ensemble (003 III-C):
s = d_est (3,), the human-robot displacement in m (tool axes).

The ensemble comes from ``weights`` (``--set feature.weights=PATH`` to an ``ensemble.pt`` that
``shapeservo train ply`` wrote); the preprocessing is the one its dataset was recorded with (in the
file's meta), so live images match the training images, and a frame of another camera than the
dataset's is refused. It reads only the Frame, never ground truth.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import astuple, dataclass, fields
from pathlib import Path

import numpy as np

from shapeservo.errors import BadInput, CorruptFile, NotFitted
from shapeservo.features.ply_cnn import PlyEnsemble, load_ensemble
from shapeservo.perception.ply_preprocess import PlyPreprocessConfig, PlyPreprocessor
from shapeservo.types import CameraIntrinsics, ObjectInfo, Percept


@dataclass(frozen=True)
class DepthCnnConfig:
    """weights: a trained ensemble file ("" until one is given)."""

    weights: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.weights, str):
            raise BadInput(f"depth-cnn.weights must be a file path, got {self.weights!r}")


def preprocessing_of(ensemble: PlyEnsemble, path: Path) -> PlyPreprocessConfig:
    """The preprocessing the ensemble's training images had (its meta holds the dataset's manifest)."""
    try:
        return PlyPreprocessConfig.from_dict(ensemble.meta["config"]["preprocess"])
    except (KeyError, TypeError, BadInput) as exc:
        raise CorruptFile(f"{path}: the ensemble names no preprocessing of its dataset ({exc})") from exc


def camera_of(ensemble: PlyEnsemble, path: Path) -> CameraIntrinsics | None:
    """The camera of the ensemble's dataset (its meta's intrinsics), None when it names none;
    CorruptFile naming ``path`` unless they map every CameraIntrinsics field to a finite number."""
    given = ensemble.meta.get("intrinsics")
    if given is None:
        return None
    names = [f.name for f in fields(CameraIntrinsics)]
    if not isinstance(given, Mapping) or set(given) != set(names):
        raise CorruptFile(f"{path}: the ensemble's camera intrinsics must map {names} to numbers, got {given!r}")
    try:  # CameraIntrinsics checks its fields (integer sizes, finite numbers)
        return CameraIntrinsics(**{name: given[name] for name in names})
    except BadInput as exc:
        raise CorruptFile(f"{path}: the ensemble's camera intrinsics are invalid ({exc})") from exc


class DepthCnnFeature:
    """Feature protocol: s = d_est (3,) m from ``percept.frame``. NotFitted without weights."""

    config_class = DepthCnnConfig
    dim = 3
    point_dim = 3
    unit = "m"
    learned = False  # trained offline; nothing to fit on an exploration

    def __init__(self, cfg: DepthCnnConfig | None = None) -> None:
        self.cfg = cfg or DepthCnnConfig()
        self._stages: tuple[PlyPreprocessor, PlyEnsemble] | None = None
        self._camera: CameraIntrinsics | None = None
        if self.cfg.weights:
            path = Path(self.cfg.weights)
            ensemble = load_ensemble(path)
            preprocess = PlyPreprocessor(preprocessing_of(ensemble, path))
            if preprocess.cfg.size != ensemble.size:
                raise CorruptFile(f"{path}: the nets read {ensemble.size}-pixel images, the preprocessing "
                                  f"gives {preprocess.cfg.size}")
            self._stages = (preprocess, ensemble)
            self._camera = camera_of(ensemble, path)

    def _fitted(self) -> tuple[PlyPreprocessor, PlyEnsemble]:
        if self._stages is None:
            raise NotFitted("depth-cnn has no ensemble: train one with `shapeservo train ply`, then "
                            "--set feature.weights=PATH/ensemble.pt")
        return self._stages

    def reset(self, info: ObjectInfo) -> None:
        """Nothing to forget: the average is over the frame's own history."""

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Nothing to fit online (003 trains offline)."""

    def image(self, percept: Percept) -> np.ndarray:
        """(S, S) float32 the averaged, preprocessed depth the nets read."""
        preprocess, _ = self._fitted()
        if not isinstance(percept, Percept) or percept.frame is None:
            raise BadInput("depth-cnn reads the frame of a Percept, got "
                           f"{'no frame' if isinstance(percept, Percept) else type(percept).__name__}")
        seen = percept.frame.intrinsics
        if self._camera is not None and not np.allclose(astuple(seen), astuple(self._camera)):
            raise BadInput(f"depth-cnn: the frame's camera {seen} is not the one its nets were trained on "
                           f"{self._camera}: the estimate would mean nothing")
        return preprocess(percept.frame)

    def __call__(self, percept: Percept) -> np.ndarray:
        """(3,) d_est (m)."""
        image = self.image(percept)
        return self._fitted()[1].predict(image[None])[0]
