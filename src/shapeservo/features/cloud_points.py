"""The cloud itself as the shape state (002: the teach-and-transfer method registers clouds)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shapeservo.cloud_ops import farthest_point_subset
from shapeservo.errors import BadInput
from shapeservo.types import ObjectInfo, Percept, check_number


@dataclass(frozen=True)
class CloudPointsConfig:
    """points: how many cloud points s stacks, chosen by farthest-point sampling (Open3D's)."""

    points: int = 1024

    def __post_init__(self) -> None:
        check_number("cloud.points", self.points, integer=True, at_least=4)


class CloudPointsFeature:
    """s: (3 points,) a farthest-point subset of the (tracked) cloud, world frame, m, stacked.

    The points are a set, not correspondences (``ordered`` False): the loop measures the error of
    s against the goal's as their Chamfer distance and does not check per-point jumps. BadInput
    for a cloud of fewer distinct points."""

    learned = False
    config_class = CloudPointsConfig
    point_dim = 3
    unit = "m"
    ordered = False

    def __init__(self, cfg: CloudPointsConfig | None = None) -> None:
        self.cfg = cfg or CloudPointsConfig()
        self.dim = 3 * self.cfg.points

    def reset(self, info: ObjectInfo) -> None:
        """Nothing to forget."""

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Nothing to learn."""

    def __call__(self, percept: Percept) -> np.ndarray:
        if percept.cloud is None or len(percept.cloud) < self.cfg.points:
            n = 0 if percept.cloud is None else len(percept.cloud)
            raise BadInput(f"cloud: {n} points, the feature stacks {self.cfg.points}")
        return farthest_point_subset(percept.cloud.points, self.cfg.points).ravel()
