"""ORACLE feature: k rope points from the simulator's vertices, to separate control from perception."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.features.curves import resample_by_arc_length
from shapeservo.types import ObjectInfo, Percept, check_number


@dataclass(frozen=True)
class OracleVerticesConfig:
    """k output points."""

    k: int = 8

    def __post_init__(self) -> None:
        check_number("oracle-vertices.k", self.k, integer=True, at_least=2)


class OracleVerticesFeature:
    """s: (3k,) the k points equally spaced in arc length along the ground-truth vertex chain.

    Reads Percept.gt_vertices, so it exists only in simulation; named oracle on purpose.
    """

    learned = False
    config_class = OracleVerticesConfig
    point_dim = 3
    unit = "m"

    def __init__(self, cfg: OracleVerticesConfig | None = None) -> None:
        self.cfg = cfg or OracleVerticesConfig()
        self.dim = 3 * self.cfg.k

    def reset(self, info: ObjectInfo) -> None:
        """Nothing to forget: every frame is read afresh from the simulator."""

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Nothing to learn."""

    def __call__(self, percept: Percept) -> np.ndarray:
        if percept.gt_vertices is None:
            raise BadInput("oracle-vertices needs ground-truth vertices (simulation only)")
        return resample_by_arc_length(np.asarray(percept.gt_vertices), self.cfg.k).ravel()
