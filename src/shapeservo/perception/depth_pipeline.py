"""The RGB-D preprocessing of 001 V-C: mask -> back-project -> outliers -> voxel grid -> N points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.cloud_ops import remove_statistical_outliers, voxel_downsample
from shapeservo.errors import BadInput
from shapeservo.perception.backproject import backproject
from shapeservo.perception.masks import depth_range_mask, hsv_depth_mask, segmentation_mask
from shapeservo.perception.resample import SAMPLINGS, resample
from shapeservo.types import Frame, ObjectInfo, PointCloud, check_number

MAX_POINTS = 100_000  # resampled points a cloud may have: beyond, a frame's arrays take GBs


@dataclass(frozen=True)
class DepthPerceptionConfig:
    """mask: "segmentation" (simulation: the object's label, from ``reset(info)``) or "hsv" (colour
    ranges); either way only depth within ``depth_range`` m counts as a return. Hue in degrees
    [0, 360] (the range wraps through 0 when lo > hi), saturation and value in [0, 1]. Statistical
    outlier filter over ``outlier_neighbours`` at ``outlier_std``; ``voxel`` m grid; then exactly
    ``num_points`` points, chosen by ``sampling`` ("random": duplicates moved by ``jitter`` m;
    "stride": deterministic, see ``resample``); fewer than ``min_points`` is a bad frame."""

    mask: str = "segmentation"
    hue_range: tuple[float, float] = (0.0, 40.0)
    min_saturation: float = 0.4
    min_value: float = 0.15
    depth_range: tuple[float, float] = (0.2, 3.0)
    outlier_neighbours: int = 20
    outlier_std: float = 3.0
    voxel: float = 0.004
    num_points: int = 2048
    jitter: float = 5e-4
    sampling: str = "random"
    min_points: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mask not in ("segmentation", "hsv"):
            raise BadInput(f"perception.mask must be 'segmentation' or 'hsv', got {self.mask!r}")
        for name, pair in (("hue_range", self.hue_range), ("depth_range", self.depth_range)):
            if not (isinstance(pair, tuple | list) and len(pair) == 2):
                raise BadInput(f"perception.{name} must be a pair (lo, hi), got {pair!r}")
        for i, hue in enumerate(self.hue_range):
            check_number(f"perception.hue_range[{i}]", hue, at_least=0, at_most=360)
        check_number("perception.min_saturation", self.min_saturation, at_least=0, at_most=1)
        check_number("perception.min_value", self.min_value, at_least=0, at_most=1)
        lo, hi = self.depth_range
        check_number("perception.depth_range[0]", lo, at_least=0)
        check_number("perception.depth_range[1]", hi, above=lo)
        check_number("perception.outlier_neighbours", self.outlier_neighbours, integer=True, at_least=1)
        check_number("perception.outlier_std", self.outlier_std, above=0)
        check_number("perception.voxel", self.voxel, above=0)
        check_number("perception.min_points", self.min_points, integer=True, at_least=1)
        check_number("perception.num_points", self.num_points, integer=True, at_least=self.min_points,
                     at_most=MAX_POINTS)
        check_number("perception.jitter", self.jitter, at_least=0)
        if self.sampling not in SAMPLINGS:
            raise BadInput(f"perception.sampling must be one of {SAMPLINGS}, got {self.sampling!r}")
        check_number("perception.seed", self.seed, integer=True, at_least=0)


class DepthPerception:
    """Perception protocol: one frame -> (num_points, 3) world cloud of the object.

    Until ``reset(info)`` the segmentation mask selects ``types.OBJECT_LABEL``."""

    config_class = DepthPerceptionConfig

    def __init__(self, cfg: DepthPerceptionConfig | None = None) -> None:
        self.cfg = cfg or DepthPerceptionConfig()
        self.reset(ObjectInfo())

    def reset(self, info: ObjectInfo) -> None:
        """Start an episode: the resampling draws restart from ``cfg.seed``; the segmentation mask
        selects ``info.label``."""
        self._rng = np.random.default_rng(self.cfg.seed)
        self._label = info.label

    def mask(self, frame: Frame) -> np.ndarray:
        """(H, W) bool: the object's pixels with a depth return within ``depth_range``."""
        c = self.cfg
        if c.mask == "segmentation":
            return segmentation_mask(frame, self._label) & depth_range_mask(frame.depth, c.depth_range)
        return hsv_depth_mask(frame, c.hue_range, c.min_saturation, c.min_value, c.depth_range)

    def __call__(self, frame: Frame) -> PointCloud:
        """The object's cloud; a frame with views (several cameras) fuses every view's points
        before filtering (002's two cameras), the cloud's viewpoint the first camera's."""
        c = self.cfg
        points = np.concatenate([backproject(v.depth, v.intrinsics, v.T_world_cam, self.mask(v))
                                 for v in frame.all_views])
        if len(points) < c.min_points:
            raise BadInput(f"perception: {len(points)} object points with valid depth, need {c.min_points}")
        points = remove_statistical_outliers(points, c.outlier_neighbours, c.outlier_std)
        points = voxel_downsample(points, c.voxel)
        if len(points) < c.min_points:
            raise BadInput(f"perception: {len(points)} points after filtering, need {c.min_points}")
        points = resample(points, c.num_points, self._rng, c.jitter, c.sampling)
        return PointCloud(points=points, frame="world", stamp=frame.stamp, viewpoint=frame.camera_position)
