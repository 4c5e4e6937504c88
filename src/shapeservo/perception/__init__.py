"""Frame -> PointCloud in the world frame: masks, back-projection, Open3D filters, resampling."""

from __future__ import annotations

from typing import Protocol

from shapeservo.types import Frame, ObjectInfo, PointCloud


class Perception(Protocol):
    """Turns one RGB-D frame into the object's cloud; raises BadInput when it cannot.

    ``reset(info)`` starts an episode: it re-seeds every random draw from the config's seed and
    takes the object's segmentation label from ``info``.
    """

    def reset(self, info: ObjectInfo) -> None: ...

    def __call__(self, frame: Frame) -> PointCloud: ...
