"""Frame -> PointCloud in the world frame: masks, back-projection, Open3D filters, resampling."""

from __future__ import annotations

from typing import Protocol

from shapeservo.types import Frame, PointCloud


class Perception(Protocol):
    """Turns one RGB-D frame into the object's cloud; raises BadInput when it cannot."""

    def __call__(self, frame: Frame) -> PointCloud: ...
