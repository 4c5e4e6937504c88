"""The samples of 003's ply dataset in memory: preprocessed depth images and their labels.

``offline/ply_dataset.py`` records and loads them (``shapeservo dataset ply``); the CNN training
(``offline/ply_training.py``) reads only this type, so a synthetic set tests it as well.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import as_array


@dataclass(frozen=True)
class PlySamples:
    """N samples of 003 III-A.

    images: (N, S, S) float32, preprocessed depth (m; 0 where masked out), S = 128 by default.
    displacement: (N, 3) float64, the human-robot displacement d (m) in the tool frame, the label.
    placement: (N,) int, the hand placement (0..8). position: (N,) int, the grid position within a
    placement (0..391 on 003's grid, ``ply_dataset.PlyGrid``). shot: (N,) int, which image of that
    position. meta: the dataset's facts (grid, placements, camera intrinsics, preprocessing, seed).
    """

    images: np.ndarray
    displacement: np.ndarray
    placement: np.ndarray
    position: np.ndarray
    shot: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        images = np.asarray(self.images)
        if images.ndim != 3 or images.shape[1] != images.shape[2] or images.dtype != np.float32:
            raise BadInput(f"PlySamples.images must be (N, S, S) float32, got {images.shape} {images.dtype}")
        n = len(images)
        object.__setattr__(self, "displacement", as_array("PlySamples.displacement", self.displacement, (n, 3),
                                                          finite=True))
        for name in ("placement", "position", "shot"):
            object.__setattr__(self, name, as_array(f"PlySamples.{name}", getattr(self, name), (n,), dtype=np.int64))
        if not np.all(np.isfinite(images)):
            raise BadInput("PlySamples.images contains non-finite values")

    def __len__(self) -> int:
        return len(self.images)

    @property
    def size(self) -> int:
        """S, the images' side in pixels."""
        return int(self.images.shape[1])

    def subset(self, index: np.ndarray) -> PlySamples:
        """The samples at ``index`` (k,) (ints or a boolean mask), the same meta."""
        return PlySamples(self.images[index], self.displacement[index], self.placement[index],
                          self.position[index], self.shot[index], self.meta)

    def groups(self) -> np.ndarray:
        """(N,) one id per (placement, position): the images of one robot-human displacement share it,
        so a split by group never puts two images of one displacement on both sides."""
        return self.placement * (int(self.position.max(initial=0)) + 1) + self.position
