"""Least-squares Jacobians and their damped inversion, shared by the Jacobian models."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput, NotFitted, SingularJacobian
from shapeservo.types import ExplorationBatch, as_array


def least_squares_jacobian(ds: np.ndarray, du: np.ndarray, ridge: float = 1e-9,
                           min_samples: int | None = None) -> np.ndarray:
    """J (m, n) minimising sum_i ||ds_i - J du_i||^2 + ridge ||J||^2. ds: (M, m), du: (M, n).

    min_samples: the fewest samples M accepted; None: n, one per column (the ridge then only
    regularises); a caller whose ridge determines J (the linear inverse model) may ask for fewer.
    BadInput when the samples cannot determine a finite J (too few, too large, or dependent)."""
    if ds.ndim != 2 or du.ndim != 2 or len(ds) != len(du):
        raise BadInput(f"least squares: ds {ds.shape} and du {du.shape} must be (M, m) and (M, n)")
    n = du.shape[1]
    if len(du) < (n if min_samples is None else min_samples):
        raise BadInput(f"least squares: {len(du)} samples cannot determine a Jacobian with {n} columns")
    with np.errstate(over="ignore", invalid="ignore"):
        gram = du.T @ du + ridge * np.eye(n)
        rhs = du.T @ ds
    if not (np.all(np.isfinite(gram)) and np.all(np.isfinite(rhs))):
        raise BadInput(f"least squares: samples up to |du| = {np.abs(du).max():.3g}, |ds| = {np.abs(ds).max():.3g} "
                       "overflow the normal equations")
    try:
        J = np.linalg.solve(gram, rhs).T
    except np.linalg.LinAlgError as exc:
        raise BadInput(f"least squares: the motions du are linearly dependent ({exc})") from exc
    if not np.all(np.isfinite(J)):
        raise BadInput("least squares: the motions du are too nearly dependent for a finite Jacobian")
    return J


def damped_solve(J: np.ndarray, ds_wanted: np.ndarray, damping: float) -> np.ndarray:
    """du = (J^T J + damping I)^-1 J^T ds_wanted, the damped pseudo-inverse J^+ ds_wanted. -> (n,)."""
    if not np.all(np.isfinite(J)):
        raise SingularJacobian("the Jacobian estimate has non-finite entries")
    n = J.shape[1]
    with np.errstate(over="ignore", invalid="ignore"):
        gram = J.T @ J + damping * np.eye(n)
    if not np.all(np.isfinite(gram)):
        raise SingularJacobian(f"J^T J overflows: the Jacobian's entries reach {np.abs(J).max():.3g}")
    cond = np.linalg.cond(gram)
    if not cond <= 1e12:
        raise SingularJacobian(f"J^T J + {damping} I is singular (condition {cond:.2g})")
    with np.errstate(over="ignore", invalid="ignore"):
        du = np.linalg.solve(gram, J.T @ ds_wanted)
    if not np.all(np.isfinite(du)):
        raise BadInput(f"ds_wanted up to {np.abs(ds_wanted).max():.3g} asks for a motion that overflows")
    return du


class JacobianModel:
    """Holds an estimate J (m, n) and inverts it with damping; subclasses decide how J is learnt.

    J depends on neither s nor q, so ``jacobian`` and ``command`` ignore them."""

    def __init__(self, damping: float) -> None:
        if not damping >= 0:
            raise BadInput(f"damping must be >= 0, got {damping}")
        self.damping = damping
        self.J: np.ndarray | None = None

    def jacobian(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """J: (m, n)."""
        if self.J is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        return self.J

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        """du (n,) = J^+ ds_wanted (m,), damped."""
        J = self.jacobian(s, q)
        ds_wanted = as_array("ds_wanted", ds_wanted, (J.shape[0],), finite=True)
        return damped_solve(J, ds_wanted, self.damping)

    @staticmethod
    def _samples(batch: ExplorationBatch) -> tuple[np.ndarray, np.ndarray]:
        """The batch's differences ds (M, m) and du (M, n), finite (a difference of huge states can
        overflow) with m, n >= 1."""
        if not isinstance(batch, ExplorationBatch):
            raise BadInput(f"fit needs an ExplorationBatch, got {type(batch).__name__}")
        with np.errstate(over="ignore", invalid="ignore"):
            ds = as_array("ds", batch.ds, (None, None), finite=True)
            du = as_array("du", batch.du, (len(ds), None), finite=True)
        return ds, du

    def _motion(self, ds: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One observed motion: ds (m,) and du (n,) as finite float arrays of the fitted J's sizes."""
        if self.J is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        m, n = self.J.shape
        return as_array("ds", ds, (m,), finite=True), as_array("du", du, (n,), finite=True)
