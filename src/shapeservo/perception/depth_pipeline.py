"""The RGB-D preprocessing of 001 V-C: mask -> back-project -> outliers -> voxel grid -> N points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.cloud_ops import remove_statistical_outliers, voxel_downsample
from shapeservo.errors import BadInput
from shapeservo.perception.backproject import backproject
from shapeservo.perception.masks import hsv_depth_mask, segmentation_mask
from shapeservo.perception.resample import resample
from shapeservo.types import Frame, PointCloud


@dataclass(frozen=True)
class DepthPerceptionConfig:
    """mask: "segmentation" (simulation, selects ``label``) or "hsv" (colour + depth ranges)."""

    mask: str = "segmentation"
    label: int = 1
    hue_range: tuple[float, float] = (0.0, 40.0)
    min_saturation: float = 0.4
    min_value: float = 0.15
    depth_range: tuple[float, float] = (0.2, 3.0)
    outlier_neighbours: int = 20
    outlier_std: float = 3.0
    voxel: float = 0.004
    num_points: int = 2048
    jitter: float = 5e-4
    min_points: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mask not in ("segmentation", "hsv"):
            raise BadInput(f"perception.mask must be 'segmentation' or 'hsv', got {self.mask!r}")
        if self.num_points < self.min_points:
            raise BadInput("perception.num_points must be at least perception.min_points")


class DepthPerception:
    """Perception protocol: one frame -> (num_points, 3) world cloud of the object."""

    config_class = DepthPerceptionConfig

    def __init__(self, cfg: DepthPerceptionConfig | None = None) -> None:
        self.cfg = cfg or DepthPerceptionConfig()
        self._rng = np.random.default_rng(self.cfg.seed)

    def mask(self, frame: Frame) -> np.ndarray:
        c = self.cfg
        if c.mask == "segmentation":
            return segmentation_mask(frame, c.label)
        return hsv_depth_mask(frame, c.hue_range, c.min_saturation, c.min_value, c.depth_range)

    def __call__(self, frame: Frame) -> PointCloud:
        c = self.cfg
        points = backproject(frame.depth, frame.intrinsics, frame.T_world_cam, self.mask(frame))
        if len(points) < c.min_points:
            raise BadInput(f"perception: {len(points)} object points with valid depth, need {c.min_points}")
        points = remove_statistical_outliers(points, c.outlier_neighbours, c.outlier_std)
        points = voxel_downsample(points, c.voxel)
        if len(points) < c.min_points:
            raise BadInput(f"perception: {len(points)} points after filtering, need {c.min_points}")
        points = resample(points, c.num_points, self._rng, c.jitter)
        return PointCloud(points=points, frame="world", stamp=frame.stamp)
