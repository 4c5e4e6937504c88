"""No deformation model, for methods that need none (003 III-D's twist servo maps its feature
error straight to a tool twist)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.errors import StagesMismatch
from shapeservo.models.jacobian import JacobianModel
from shapeservo.types import ExplorationBatch, as_array


@dataclass(frozen=True)
class NoModelConfig:
    """Nothing to configure."""


class NoModel:
    """DeformationModel that learns nothing and has no command; fit and observe only check their input."""

    config_class = NoModelConfig
    fits_exploration = False  # nothing to fit: observe answers before any fit (a run may explore nothing)
    commands = False  # no command: only a controller with uses_command = False (twist-servo) runs with it

    def __init__(self, cfg: NoModelConfig | None = None) -> None:
        self.cfg = cfg or NoModelConfig()

    def fit(self, batch: ExplorationBatch) -> None:
        """Nothing learnt; BadInput unless the batch's differences ds (M, m), du (M, n) are finite."""
        JacobianModel._samples(batch)

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """Nothing learnt; BadInput unless s, ds are (m,) and q, du (n,), all finite."""
        s = as_array("s", s, (None,), finite=True)
        q = as_array("q", q, (None,), finite=True)
        as_array("ds", ds, s.shape, finite=True)
        as_array("du", du, q.shape, finite=True)

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        raise StagesMismatch("model 'none' has no deformation model to command with: pair it with a controller "
                             "that needs none, such as twist-servo")
