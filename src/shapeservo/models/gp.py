"""Online Gaussian-process inverse model: du = GP(ds) on a sliding window of recent samples, the
Gaussian-process baseline (000's reference [8]) that paper 000 compares its online DNN against.

scikit-learn (the ``shapeservo[learn]`` extra) is imported only when the model fits.
"""

from __future__ import annotations

import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.distance import pdist

from shapeservo.errors import BadInput, NotFitted
from shapeservo.extras import require
from shapeservo.types import ExplorationBatch, as_array, check_number


@dataclass(frozen=True)
class GpConfig:
    """The last ``window`` (ds, du) pairs; motions shorter than ``min_motion`` m are skipped.

    Kernel ConstantKernel(``constant``) * RBF(``length_scale`` d) + WhiteKernel(``noise_level``):
    the inputs ds are standardised per component over the window and d is the median distance
    between two distinct ones, the outputs du by ``normalize_y`` (so ``noise_level`` is a fraction
    of their variance). These are the optimizer's initial values; it runs ``n_restarts_optimizer``
    extra restarts from random starts drawn with ``seed``. ``length_scale`` is in units of the
    data's own spacing because the start decides the optimum: at one standard deviation every
    kernel value between m-D samples is about exp(-m), the optimizer finds no gradient and the mean
    is the prior's everywhere; at 3 d it found a short length with the noise explaining all (the
    tests' noisy plant); from 0.2-2 d it found the plant's inverse. ``observe`` re-fits every
    ``refit_every`` accepted samples; every ``optimize_every``-th refit re-optimises the
    hyperparameters, the others reuse the fitted kernel (no optimizer) for speed. ``fit`` always
    optimises.
    """

    window: int = 100
    min_motion: float = 1e-3
    length_scale: float = 1.0
    constant: float = 1.0
    noise_level: float = 1e-2
    n_restarts_optimizer: int = 0
    refit_every: int = 5
    optimize_every: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        check_number("gp.window", self.window, integer=True, at_least=2)
        check_number("gp.min_motion", self.min_motion, at_least=0)
        check_number("gp.length_scale", self.length_scale, above=0)
        check_number("gp.constant", self.constant, above=0)
        check_number("gp.noise_level", self.noise_level, above=0)
        check_number("gp.n_restarts_optimizer", self.n_restarts_optimizer, integer=True, at_least=0)
        check_number("gp.refit_every", self.refit_every, integer=True, at_least=1)
        check_number("gp.optimize_every", self.optimize_every, integer=True, at_least=1)
        check_number("gp.seed", self.seed, integer=True, at_least=0)


def _sklearn_gp() -> tuple[Any, Any, Any, Any, Any]:
    require("the gp model", "sklearn")
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    return GaussianProcessRegressor, ConstantKernel, RBF, WhiteKernel, ConvergenceWarning


class GaussianProcessInverse:
    """DeformationModel whose command is the GP posterior mean of du (n,) given ds_wanted (m,).

    Attributes: ``n_fits`` GP fits so far (``fit`` included), ``n_optimized`` of them with the
    hyperparameters optimised; ``last_fit_s`` the wall time of the last fit, ``last_observe_s`` and
    ``last_command_s`` of the last ``observe`` (its refit included) and ``command``, so
    ``last_observe_s + last_command_s`` is the model's per-iteration time.
    """

    config_class = GpConfig

    def __init__(self, cfg: GpConfig | None = None) -> None:
        self.cfg = cfg or GpConfig()
        w = self.cfg.window
        self._ds: deque[np.ndarray] = deque(maxlen=w)
        self._du: deque[np.ndarray] = deque(maxlen=w)
        self._gp: Any = None
        self._x_mean: np.ndarray | None = None
        self._x_scale: np.ndarray | None = None
        self._dims: tuple[int, int] | None = None
        self._since_refit = 0
        self._refits = 0
        self.n_fits = 0
        self.n_optimized = 0
        self.last_fit_s = float("nan")
        self.last_observe_s = float("nan")
        self.last_command_s = float("nan")

    @property
    def window_size(self) -> int:
        """How many (ds, du) pairs the window holds now."""
        return len(self._ds)

    def window(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the window: ds (k, m), du (k, n), oldest first."""
        m, n = self._dims or (0, 0)
        return np.array(self._ds).reshape(-1, m), np.array(self._du).reshape(-1, n)

    def fit(self, batch: ExplorationBatch) -> None:
        """Fill the window with the last ``window`` of the batch's pairs ds (M, m), du (M, n) and
        fit with the hyperparameters optimised; on error the model stays as it was."""
        if not isinstance(batch, ExplorationBatch):
            raise BadInput(f"fit needs an ExplorationBatch, got {type(batch).__name__}")
        with np.errstate(over="ignore", invalid="ignore"):  # a difference of huge states can overflow
            ds = as_array("ds", batch.ds, (None, None), finite=True)
            du = as_array("du", batch.du, (len(ds), None), finite=True)
        w = self.cfg.window
        ds, du = ds[-w:], du[-w:]
        self._refit(ds, du, optimize=True)
        self._ds = deque(ds, maxlen=w)
        self._du = deque(du, maxlen=w)
        self._dims = (ds.shape[1], du.shape[1])
        self._since_refit = 0
        self._refits = 0

    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """Add the pair ds (m,), du (n,) (skipped when |du| < ``min_motion``); re-fit every
        ``refit_every`` accepted pairs. On BadInput the window and the GP stay."""
        t0 = time.perf_counter()
        ds, du = self._pair(ds, du)
        if float(du @ du) >= self.cfg.min_motion**2:
            if self._since_refit + 1 >= self.cfg.refit_every:
                w = self.cfg.window
                optimize = (self._refits + 1) % self.cfg.optimize_every == 0
                self._refit(np.array([*self._ds, ds][-w:]), np.array([*self._du, du][-w:]), optimize=optimize)
                self._since_refit = 0
                self._refits += 1
            else:
                self._since_refit += 1
            self._ds.append(ds)
            self._du.append(du)
        self.last_observe_s = time.perf_counter() - t0

    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        """The GP mean du (n,) float64 for the wanted feature change ds_wanted (m,)."""
        t0 = time.perf_counter()
        if self._gp is None or self._dims is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        x = as_array("ds_wanted", ds_wanted, (self._dims[0],), finite=True)
        with np.errstate(over="ignore", invalid="ignore"):
            z = (x - self._x_mean) / self._x_scale
        if not np.all(np.isfinite(z)):  # scikit-learn would raise a bare ValueError on it
            raise BadInput(f"gp: ds_wanted up to {np.abs(x).max():.3g} overflows the standardised input")
        du = np.asarray(self._gp.predict(z[None, :]), dtype=np.float64).reshape(self._dims[1])
        if not np.all(np.isfinite(du)):
            raise BadInput(f"gp: the prediction for ds_wanted up to {np.abs(x).max():.3g} is not finite")
        self.last_command_s = time.perf_counter() - t0
        return du

    def _pair(self, ds: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._dims is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        m, n = self._dims
        return as_array("ds", ds, (m,), finite=True), as_array("du", du, (n,), finite=True)

    def _refit(self, ds: np.ndarray, du: np.ndarray, optimize: bool) -> None:
        """Fit a new GP on ds (k, m) -> du (k, n); it replaces the old one only when it succeeds."""
        if len(ds) < 2:
            raise BadInput(f"gp: needs at least 2 samples to fit, got {len(ds)}")
        t0 = time.perf_counter()
        Regressor, ConstantKernel, RBF, WhiteKernel, ConvergenceWarning = _sklearn_gp()
        with np.errstate(all="ignore"):  # samples so large that their statistics overflow are refused below
            x_mean = ds.mean(axis=0)
            x_scale = ds.std(axis=0)
            x_scale = np.where(x_scale > 1e-12 * max(1.0, float(np.abs(ds).max())), x_scale, 1.0)
            z = (ds - x_mean) / x_scale
        if not (np.all(np.isfinite(x_scale)) and np.all(np.isfinite(z))):
            raise BadInput(f"gp: {len(ds)} samples too large to standardise (up to {np.abs(ds).max():.3g})")
        if optimize or self._gp is None:
            distances = pdist(z)
            distances = distances[distances > 0]  # coinciding samples say nothing of the spacing
            spacing = float(np.median(distances)) if len(distances) else 1.0
            kernel = (ConstantKernel(self.cfg.constant) * RBF(self.cfg.length_scale * spacing)
                      + WhiteKernel(self.cfg.noise_level))
            optimizer: str | None = "fmin_l_bfgs_b"
        else:
            kernel, optimizer = self._gp.kernel_, None
        gp = Regressor(kernel=kernel, optimizer=optimizer, normalize_y=True,
                       n_restarts_optimizer=self.cfg.n_restarts_optimizer if optimizer else 0,
                       random_state=self.cfg.seed)
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                # a hyperparameter at its bound is a fit worth using, not a failure
                warnings.simplefilter("ignore", ConvergenceWarning)
                gp.fit(z, du)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise BadInput(f"gp: cannot fit {len(ds)} samples ({exc})") from exc
        self._gp, self._x_mean, self._x_scale = gp, x_mean, x_scale
        self.n_fits += 1
        self.n_optimized += bool(optimizer)
        self.last_fit_s = time.perf_counter() - t0
