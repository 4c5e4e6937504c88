"""ORACLE feature: 003's human-robot displacement d (3,) straight from the simulator's poses, to
separate the twist controller from the depth-CNN estimate."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import ObjectInfo, Percept, as_array


@dataclass(frozen=True)
class OracleDisplacementConfig:
    """No settings."""


class OracleDisplacementFeature:
    """s: (3,) d (m) from ``Percept.gt_vertices``, which ply-comanip-v0 fills with d itself (1, 3).

    Simulation only; named oracle on purpose."""

    learned = False
    config_class = OracleDisplacementConfig
    dim = 3
    point_dim = 3
    unit = "m"

    def __init__(self, cfg: OracleDisplacementConfig | None = None) -> None:
        self.cfg = cfg or OracleDisplacementConfig()

    def reset(self, info: ObjectInfo) -> None:
        """Nothing to forget."""

    def fit(self, percepts: Sequence[Percept]) -> None:
        """Nothing to learn."""

    def __call__(self, percept: Percept) -> np.ndarray:
        if percept.gt_vertices is None:
            raise BadInput("oracle-displacement needs the simulator's displacement (simulation only)")
        truth = np.asarray(percept.gt_vertices)
        if truth.shape != (1, 3):
            raise BadInput(f"oracle-displacement reads a task whose ground truth is the displacement (1, 3), "
                           f"got {truth.shape} (ply-comanip-v0 has it)")
        return np.array(as_array("displacement", truth[0], (3,), finite=True))
