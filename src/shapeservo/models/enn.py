"""Online neural Jacobian estimator: the "ENN" baseline paper 001 compares against (its [24]).

001 names the baseline without detail; this is the construction used here. A small MLP maps the
state delta = [s; q] (m + n,) to the m * n entries of a Jacobian J(delta) (m, n), tanh hidden
layers, (32, 32) by default. It is trained by Adam on (ds, du) pairs to minimise
||ds - J(delta) du||^2, each pair attributed to its motion's midpoint state. ``fit`` trains it
``fit_epochs`` epochs on the exploration's consecutive pairs; online, as ``dnn``: every observed
pair joins a bounded replay buffer and ``steps_per_observe`` steps run on a minibatch of the newest
pair plus replayed ones. The last layer starts with zero weights and its bias at the exploration's
least-squares Jacobian, so J(delta) starts at the linear fit and learns the state dependence.

Scales: the input is standardised per component by the fit batch's states (a component with no
spread gets scale 1); inside the network ds is divided by the fit pairs' root mean square (one
scalar) and du by its per-axis root mean square, so the network's J is dimensionless and
J = ds_scale * J_net / du_scale (per column). Float32 inside, float64 at the boundary. torch is
imported by this module only, which the registry loads when the model is built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.jacobian import damped_solve, least_squares_jacobian
from shapeservo.models.torch_online import OnlineNet, on_one_thread, seeded
from shapeservo.types import ExplorationBatch, as_array, check_number


@dataclass(frozen=True)
class EnnConfig:
    """layers: hidden sizes (tanh). lr: Adam's learning rate. fit_epochs: passes over the
    exploration pairs; batch_size: pairs per gradient step. buffer: replay pairs kept;
    steps_per_observe: gradient steps per accepted observe. ridge: of the initial least-squares
    Jacobian, relative to the motions' mean energy per axis. Motions shorter than ``min_motion``
    are skipped; ``damping`` of the inversion. seed: the initial weights and the minibatch draws."""

    layers: tuple[int, ...] = (32, 32)
    lr: float = 1e-3
    fit_epochs: int = 100
    batch_size: int = 16
    buffer: int = 500
    steps_per_observe: int = 2
    ridge: float = 1e-6
    min_motion: float = 1e-3
    damping: float = 1e-2
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.layers, tuple) or not self.layers:
            raise BadInput(f"enn.layers must be a non-empty tuple of hidden sizes, got {self.layers!r}")
        for i, width in enumerate(self.layers):
            check_number(f"enn.layers[{i}]", width, integer=True, at_least=1, at_most=4096)
        check_number("enn.lr", self.lr, above=0, at_most=1)
        check_number("enn.fit_epochs", self.fit_epochs, integer=True, at_least=0, at_most=100_000)
        check_number("enn.batch_size", self.batch_size, integer=True, at_least=1)
        check_number("enn.buffer", self.buffer, integer=True, at_least=1)
        check_number("enn.steps_per_observe", self.steps_per_observe, integer=True, at_least=0)
        check_number("enn.ridge", self.ridge, at_least=0)
        check_number("enn.min_motion", self.min_motion, at_least=0)
        check_number("enn.damping", self.damping, at_least=0)
        check_number("enn.seed", self.seed, integer=True, at_least=0, at_most=2**63 - 1)


class _Network(OnlineNet):
    """The network, its optimiser, the scales of one fit and the replay buffer; replaced whole by
    every fit."""

    def __init__(self, cfg: EnnConfig, mean: np.ndarray, scale: np.ndarray, ds_scale: float,
                 du_scale: np.ndarray, J0: np.ndarray) -> None:
        m, n = J0.shape
        sizes = (m + n, *cfg.layers)
        modules: list[torch.nn.Module] = []
        with seeded(cfg.seed):
            for a, b in zip(sizes[:-1], sizes[1:]):
                modules += [torch.nn.Linear(a, b), torch.nn.Tanh()]
            last = torch.nn.Linear(sizes[-1], m * n)
        with torch.no_grad():
            last.weight.zero_()
            last.bias.copy_(torch.from_numpy((J0 * du_scale / ds_scale).astype(np.float32).ravel()))
        self.net = torch.nn.Sequential(*modules, last)
        self.params = list(self.net.parameters())
        self.optim = torch.optim.Adam(self.params, lr=cfg.lr)
        self.m, self.n = m, n
        self.mean, self.scale = mean, scale
        self.ds_scale, self.du_scale = ds_scale, du_scale
        self.z = torch.zeros(cfg.buffer, m + n)  # the replay buffer, scaled, a ring from ``head``
        self.du = torch.zeros(cfg.buffer, n)
        self.ds = torch.zeros(cfg.buffer, m)
        self.count = 0
        self.head = 0

    def inputs(self, delta: np.ndarray) -> torch.Tensor:
        """States delta (k, m + n) float64 -> the network's standardised float32 input."""
        with np.errstate(over="ignore", invalid="ignore"):
            z = ((delta - self.mean) / self.scale).astype(np.float32)
        if not np.all(np.isfinite(z)):
            raise BadInput(f"enn: a state up to {np.abs(delta).max():.3g} overflows the network's float32 input")
        return torch.from_numpy(z)

    def pairs(self, delta: np.ndarray, ds: np.ndarray, du: np.ndarray) -> tuple[torch.Tensor, ...]:
        """Midpoint states delta (k, m + n), ds (k, m), du (k, n) -> scaled float32 (z, ds, du)."""
        with np.errstate(over="ignore", invalid="ignore"):
            x = (ds / self.ds_scale).astype(np.float32)
            y = (du / self.du_scale).astype(np.float32)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise BadInput(f"enn: |ds| up to {np.abs(ds).max():.3g} or |du| up to {np.abs(du).max():.3g} "
                           "overflows the network's float32 range")
        return self.inputs(delta), torch.from_numpy(x), torch.from_numpy(y)

    def jacobian(self, z: torch.Tensor) -> torch.Tensor:
        """The dimensionless Jacobians (k, m, n) at standardised states z (k, m + n)."""
        return self.net(z).view(-1, self.m, self.n)

    def push(self, z: torch.Tensor, ds: torch.Tensor, du: torch.Tensor) -> None:
        """Append scaled pairs, dropping the oldest beyond the buffer's size."""
        size = len(self.z)
        for zi, xi, yi in zip(z[-size:], ds[-size:], du[-size:]):
            self.z[self.head], self.ds[self.head], self.du[self.head] = zi, xi, yi
            self.head = (self.head + 1) % size
            self.count = min(self.count + 1, size)

    def step(self, z: torch.Tensor, ds: torch.Tensor, du: torch.Tensor) -> float:
        """One Adam step on the mean of ||ds - J(z) du||^2 over scaled pairs z (k, m + n),
        ds (k, m), du (k, n); returns the loss before the step."""
        self.optim.zero_grad(set_to_none=True)
        pred = torch.bmm(self.jacobian(z), du[:, :, None])[:, :, 0]
        loss = torch.nn.functional.mse_loss(pred, ds)
        loss.backward()
        self.optim.step()
        return float(loss.detach())


class EnnJacobian:
    """JacobianDeformationModel with J(s, q) (m, n) an online-trained network of the state."""

    config_class = EnnConfig

    def __init__(self, cfg: EnnConfig | None = None) -> None:
        self.cfg = cfg or EnnConfig()
        self._rng = np.random.default_rng(self.cfg.seed)
        self._nn: _Network | None = None

    @on_one_thread
    def fit(self, batch: ExplorationBatch) -> None:
        """A fresh network (weights from ``seed``, output at the least-squares Jacobian of the
        batch's ds (M, m), du (M, n)) trained ``fit_epochs`` epochs on the pairs at their midpoint
        states; the pairs fill the replay buffer. On error (BadInput) the model stays as it was."""
        if not isinstance(batch, ExplorationBatch):
            raise BadInput(f"fit needs an ExplorationBatch, got {type(batch).__name__}")
        delta = np.hstack([batch.s, batch.q])
        with np.errstate(over="ignore", invalid="ignore"):  # huge states: refused as non-finite below
            ds = as_array("ds", batch.ds, (None, None), finite=True)
            du = as_array("du", batch.du, (len(ds), None), finite=True)
            mid = as_array("midpoints", (delta[:-1] + delta[1:]) / 2, delta[1:].shape, finite=True)
            mean = delta.mean(axis=0)
            scale = delta.std(axis=0)
            scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(delta).max(axis=0)), scale, 1.0)
            ds_scale = float(np.sqrt(np.mean(ds**2)))
            du_scale = np.sqrt(np.mean(du**2, axis=0))
        if not all(np.all(np.isfinite(v)) for v in (mean, scale, ds_scale, du_scale)):
            raise BadInput(f"enn: states up to {np.abs(delta).max():.3g} overflow their scales")
        tiny = np.finfo(np.float32).tiny
        ds_scale = ds_scale if ds_scale > tiny else 1.0
        floor = float(du_scale.max()) if du_scale.max() > tiny else 1.0  # an axis never moved: the others' scale
        du_scale = np.where(du_scale > tiny, du_scale, floor)
        J0 = least_squares_jacobian(ds, du, self.cfg.ridge * float(np.sum(du**2)) / du.shape[1])
        rng = np.random.default_rng(self.cfg.seed)
        net = _Network(self.cfg, mean, scale, ds_scale, du_scale, J0)
        z, x, y = net.pairs(mid, ds, du)
        b = self.cfg.batch_size
        for _ in range(self.cfg.fit_epochs):
            order = torch.from_numpy(rng.permutation(len(z)))
            for start in range(0, len(z), b):
                idx = order[start:start + b]
                net.step(z[idx], x[idx], y[idx])
        if not net.finite():
            raise BadInput("enn: training on the exploration samples diverged (non-finite weights)")
        net.push(z, x, y)
        self._nn, self._rng = net, rng

    @on_one_thread
    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """Add the pair ds (m,), du (n,) of the motion that ended at state s (m,), q (n,), at its
        midpoint [s - ds/2; q - du/2], to the replay buffer and take ``steps_per_observe`` steps on
        it plus up to ``batch_size - 1`` replayed pairs. Motions shorter than ``min_motion`` are
        skipped. An update that turns a weight or the loss non-finite is undone (weights, optimiser
        state, buffer) and raises BadInput."""
        net = self._fitted()
        delta = self._delta(net, s, q)
        ds = as_array("ds", ds, (net.m,), finite=True)
        du = as_array("du", du, (net.n,), finite=True)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused by ``pairs``
            if float(du @ du) < self.cfg.min_motion**2:
                return
            mid = delta - np.concatenate([ds, du]) / 2
        z, x, y = net.pairs(mid[None], ds[None], du[None])
        saved = net.snapshot()
        head, count = net.head, net.count
        overwritten = net.z[head].clone(), net.ds[head].clone(), net.du[head].clone()
        net.push(z, x, y)
        size = len(net.z)
        newest = (net.head - 1) % size
        ok = True
        for _ in range(self.cfg.steps_per_observe):
            back = self._rng.choice(net.count - 1, size=min(self.cfg.batch_size - 1, net.count - 1), replace=False)
            idx = torch.from_numpy(np.concatenate([[newest], (newest - 1 - back) % size]))
            ok = bool(np.isfinite(net.step(net.z[idx], net.ds[idx], net.du[idx])))
            if not ok:
                break
        if not (ok and net.finite()):
            net.restore(saved)
            net.head, net.count = head, count
            net.z[head], net.ds[head], net.du[head] = overwritten
            raise BadInput(f"enn: the update from |ds| up to {np.abs(ds).max():.3g}, |du| up to "
                           f"{np.abs(du).max():.3g} diverged; the weights are restored")

    @on_one_thread
    def jacobian(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """J (m, n) float64 at state s (m,), q (n,)."""
        net = self._fitted()
        delta = self._delta(net, s, q)
        with torch.no_grad():
            Jn = net.jacobian(net.inputs(delta[None]))[0].numpy().astype(np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            J = net.ds_scale * Jn / net.du_scale
        if not np.all(np.isfinite(J)):
            raise BadInput(f"enn: the network's Jacobian at the state up to {np.abs(delta).max():.3g} is not finite")
        return J

    @on_one_thread
    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        """du (n,) = J(s, q)^+ ds_wanted (m,), damped."""
        J = self.jacobian(s, q)
        ds_wanted = as_array("ds_wanted", ds_wanted, (J.shape[0],), finite=True)
        return damped_solve(J, ds_wanted, self.cfg.damping)

    def _fitted(self) -> _Network:
        if self._nn is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        return self._nn

    @staticmethod
    def _delta(net: _Network, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The state [s; q] (m + n,) as a finite float64 array of the fitted sizes."""
        s = as_array("s", s, (net.m,), finite=True)
        q = as_array("q", q, (net.n,), finite=True)
        return np.concatenate([s, q])
