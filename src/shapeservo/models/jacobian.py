"""Least-squares Jacobians and their damped inversion, shared by the Jacobian models."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput, NotFitted, SingularJacobian
from shapeservo.types import as_array


def least_squares_jacobian(ds: np.ndarray, du: np.ndarray, ridge: float = 1e-9) -> np.ndarray:
    """J (m, n) minimising sum_i ||ds_i - J du_i||^2 + ridge ||J||^2. ds: (M, m), du: (M, n)."""
    if ds.ndim != 2 or du.ndim != 2 or len(ds) != len(du):
        raise BadInput(f"least squares: ds {ds.shape} and du {du.shape} must be (M, m) and (M, n)")
    n = du.shape[1]
    if len(du) < n:
        raise BadInput(f"least squares: {len(du)} samples cannot determine a Jacobian with {n} columns")
    gram = du.T @ du + ridge * np.eye(n)
    return np.linalg.solve(gram, du.T @ ds).T


def damped_solve(J: np.ndarray, ds_wanted: np.ndarray, damping: float) -> np.ndarray:
    """du = (J^T J + damping I)^-1 J^T ds_wanted, the damped pseudo-inverse J^+ ds_wanted. -> (n,)."""
    if not np.all(np.isfinite(J)):
        raise SingularJacobian("the Jacobian estimate has non-finite entries")
    n = J.shape[1]
    gram = J.T @ J + damping * np.eye(n)
    if np.linalg.cond(gram) > 1e12:
        raise SingularJacobian(f"J^T J + {damping} I is singular (condition {np.linalg.cond(gram):.2g})")
    return np.linalg.solve(gram, J.T @ ds_wanted)


class JacobianModel:
    """Holds an estimate J (m, n) and inverts it with damping; subclasses decide how J is learnt."""

    def __init__(self, damping: float) -> None:
        if not damping >= 0:
            raise BadInput(f"damping must be >= 0, got {damping}")
        self.damping = damping
        self.J: np.ndarray | None = None

    def jacobian(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        if self.J is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        return self.J

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        J = self.jacobian(s, q)
        ds_wanted = as_array("ds_wanted", ds_wanted, (J.shape[0],), finite=True)
        return damped_solve(J, ds_wanted, self.damping)

    @staticmethod
    def _samples(ds: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ds = as_array("ds", ds, (None, None), finite=True)
        du = as_array("du", du, (len(ds), None), finite=True)
        return ds, du
