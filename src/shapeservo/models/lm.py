"""Linear inverse model, the "LM" that paper 000 compares its DNN against (Table I; its references
[5], [9]): du = A ds, with A (n, m) the ridge least-squares fit to the last ``window`` (ds, du) pairs.

The fit is ``least_squares_jacobian`` with the roles of ds and du swapped. A feature velocity ds
usually spans only the n directions the robot can excite (m > n), so ds^T ds is rank deficient
and the ridge is what makes the fit determined, from any number of pairs: on the excited
directions A tends to J^+ of the plant ds = J du as the ridge goes to 0, and A maps every
direction no sample excited to zero.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.jacobian import JacobianModel, least_squares_jacobian
from shapeservo.types import ExplorationBatch, as_array, check_number


@dataclass(frozen=True)
class LinearInverseConfig:
    """The last ``window`` pairs; motions shorter than ``min_motion`` (in du's unit) are skipped
    by ``observe``. ``ridge`` is relative to the window's mean energy per feature component,
    trace(ds^T ds) / m, so the fit does not depend on the feature's unit."""

    window: int = 60
    min_motion: float = 1e-3
    ridge: float = 1e-6

    def __post_init__(self) -> None:
        check_number("lm.window", self.window, integer=True, at_least=2)
        check_number("lm.min_motion", self.min_motion, at_least=0)
        check_number("lm.ridge", self.ridge, above=0)


class LinearInverseModel:
    """DeformationModel du = A ds_wanted with A (n, m) re-fitted on a sliding window; s and q are ignored."""

    config_class = LinearInverseConfig

    def __init__(self, cfg: LinearInverseConfig | None = None) -> None:
        self.cfg = cfg or LinearInverseConfig()
        self.A: np.ndarray | None = None
        self._ds: deque[np.ndarray] = deque(maxlen=self.cfg.window)
        self._du: deque[np.ndarray] = deque(maxlen=self.cfg.window)

    def fit(self, batch: ExplorationBatch) -> None:
        """A from the last ``window`` of the batch's differences ds (M, m), du (M, n), M >= 1; the
        window starts with them. On BadInput the model stays as it was."""
        ds, du = JacobianModel._samples(batch)
        w = self.cfg.window
        self.A = self._solve(ds[-w:], du[-w:])
        self._ds = deque(ds[-w:], maxlen=w)
        self._du = deque(du[-w:], maxlen=w)

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """Add the pair ds (m,), du (n,) (skipped when |du| < ``min_motion``) and re-fit; on
        BadInput the window and A stay."""
        n, m = self._fitted().shape
        ds = as_array("ds", ds, (m,), finite=True)
        du = as_array("du", du, (n,), finite=True)
        with np.errstate(over="ignore"):  # an overflowing |du| is refused by the fit
            if float(du @ du) < self.cfg.min_motion**2:
                return
        w = self.cfg.window
        self.A = self._solve(np.array([*self._ds, ds][-w:]), np.array([*self._du, du][-w:]))
        self._ds.append(ds)
        self._du.append(du)

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        """du (n,) = A ds_wanted (m,), float64; BadInput when it overflows."""
        A = self._fitted()
        x = as_array("ds_wanted", ds_wanted, (A.shape[1],), finite=True)
        with np.errstate(over="ignore", invalid="ignore"):
            du = A @ x
        if not np.all(np.isfinite(du)):
            raise BadInput(f"lm: ds_wanted up to {np.abs(x).max():.3g} gives a non-finite motion")
        return du

    def _solve(self, ds: np.ndarray, du: np.ndarray) -> np.ndarray:
        """A (n, m) minimising sum_i ||du_i - A ds_i||^2 + ridge trace(ds^T ds) / m ||A||^2, ds (k, m), du (k, n)."""
        with np.errstate(over="ignore"):  # an overflowing energy makes the normal equations refuse the samples
            energy = float(np.sum(ds**2)) / ds.shape[1]
        try:
            return least_squares_jacobian(du, ds, self.cfg.ridge * energy, min_samples=1)
        except BadInput as exc:
            raise BadInput(f"lm: cannot fit du = A ds to {len(ds)} pairs (roles swapped, so its du is our ds: "
                           f"{exc})") from exc

    def _fitted(self) -> np.ndarray:
        if self.A is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        return self.A
