"""Online-learned inverse model (paper 000 V): a small fully connected network du = H(ds).

The network maps a feature velocity ds (m,) to the robot velocity du (n,) that produced it,
m-16-8-8-n by default (000 V-A: 30-16-8-8-6, linear activations, MSE loss, RMSProp). Online
learning as 000 V-B: the exploration's pairs train it first (000 VII-B), then every control tick's
(ds, du) pair joins a bounded replay buffer and a few gradient steps run on a minibatch of the
newest pair plus replayed ones. The command is the network's answer to the wanted feature
velocity, du = H(ds_wanted).

Inputs and outputs are scaled by the fit data's root mean square (ds by one scalar over all its
components, so components that carry only feature noise are not amplified; du per axis), without
centring, so ds = 0 maps near du = 0. Float32 inside the network, float64 at the boundary. torch
is imported by this module only, which the registry loads when the model is built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shapeservo.errors import BadInput, NotFitted
from shapeservo.models.torch_online import on_one_thread, seeded
from shapeservo.types import ExplorationBatch, as_array, check_number

ACTIVATIONS = ("linear", "relu")


@dataclass(frozen=True)
class DnnConfig:
    """layers: hidden sizes (000 V-A: 16, 8, 8; (16,) for 000 Fig. 12's 3-layer net).
    activation: "linear" (000's choice) or "relu". lr: RMSProp's learning rate. fit_epochs: passes
    over the exploration pairs; batch_size: pairs per gradient step. buffer: replay pairs kept;
    steps_per_observe: gradient steps per accepted observe. Motions shorter than ``min_motion`` m
    are skipped. seed: the initial weights and the minibatch draws."""

    layers: tuple[int, ...] = (16, 8, 8)
    activation: str = "linear"
    lr: float = 1e-3
    fit_epochs: int = 200
    batch_size: int = 16
    buffer: int = 500
    steps_per_observe: int = 2
    min_motion: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.layers, tuple) or not self.layers:
            raise BadInput(f"dnn.layers must be a non-empty tuple of hidden sizes, got {self.layers!r}")
        for i, width in enumerate(self.layers):
            check_number(f"dnn.layers[{i}]", width, integer=True, at_least=1, at_most=4096)
        if self.activation not in ACTIVATIONS:
            raise BadInput(f"dnn.activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        check_number("dnn.lr", self.lr, above=0, at_most=1)
        check_number("dnn.fit_epochs", self.fit_epochs, integer=True, at_least=1, at_most=100_000)
        check_number("dnn.batch_size", self.batch_size, integer=True, at_least=1)
        check_number("dnn.buffer", self.buffer, integer=True, at_least=1)
        check_number("dnn.steps_per_observe", self.steps_per_observe, integer=True, at_least=0)
        check_number("dnn.min_motion", self.min_motion, at_least=0)
        check_number("dnn.seed", self.seed, integer=True, at_least=0, at_most=2**63 - 1)


class _Network:
    """The network, its RMSProp state and the data scales of one fit; replaced whole by every fit.

    The weights live in one flat float32 vector ``w`` (P,) (per layer W (out, in), then b (out,), in
    ``parameters_to_vector``'s order), initialised as ``torch.nn.Linear`` does under ``seed``. A step's
    forward, backward and update are written out as torch operations without autograd, the same
    ones autograd and ``torch.optim.RMSprop`` (alpha 0.99, eps 1e-8) run, so the weights are theirs
    bit for bit (tests/test_dnn.py; not for a hidden layer one unit wide fed a batch of one, whose
    (1, 1) input autograd multiplies in another order: 1e-8 apart) for a tenth of the dispatches:
    a control tick's update and command stay inside the loop's budget also when rendering has
    flushed the caches."""

    ALPHA, EPS = 0.99, 1e-8

    def __init__(self, cfg: DnnConfig, m: int, n: int, ds_scale: float, du_scale: np.ndarray) -> None:
        sizes = (m, *cfg.layers, n)
        with seeded(cfg.seed):
            layers = [torch.nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:])]
        self.w = torch.cat([t.detach().reshape(-1) for layer in layers for t in (layer.weight, layer.bias)])
        self.grad = torch.zeros_like(self.w)
        self.square_avg = torch.zeros_like(self.w)  # RMSProp's running mean of grad^2
        self.layers: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        start = 0
        for a, b in zip(sizes[:-1], sizes[1:]):  # (W, b, dW, db) views of w and grad
            views = [v[start:start + b * a].view(b, a) for v in (self.w, self.grad)]
            biases = [v[start + b * a:start + b * a + b] for v in (self.w, self.grad)]
            self.layers.append((views[0], biases[0], views[1], biases[1]))
            start += b * a + b
        self.relu = cfg.activation == "relu"
        self.lr = cfg.lr
        self.m, self.n = m, n
        self.ds_scale = ds_scale
        self.du_scale = du_scale
        self.x = torch.zeros(cfg.buffer, m)  # the replay buffer, scaled, a ring from ``head``
        self.y = torch.zeros(cfg.buffer, n)
        self.count = 0
        self.head = 0

    def scaled(self, ds: np.ndarray, du: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """ds (k, m), du (k, n) float64 -> the network's float32 input and target; BadInput when
        the scaled values overflow float32."""
        with np.errstate(over="ignore", invalid="ignore"):
            x = (ds / self.ds_scale).astype(np.float32)
            y = (du / self.du_scale).astype(np.float32)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise BadInput(f"dnn: |ds| up to {np.abs(ds).max():.3g} or |du| up to {np.abs(du).max():.3g} "
                           "overflows the network's float32 range")
        return torch.from_numpy(x), torch.from_numpy(y)

    def push(self, x: torch.Tensor, y: torch.Tensor) -> None:
        """Append scaled pairs x (k, m), y (k, n), dropping the oldest beyond the buffer's size."""
        size = len(self.x)
        for xi, yi in zip(x[-size:], y[-size:]):
            self.x[self.head], self.y[self.head] = xi, yi
            self.head = (self.head + 1) % size
            self.count = min(self.count + 1, size)

    def activations(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The inputs of every layer and the output, [x (B, m), ..., H(x) (B, n)]: z = x W^T + b,
        ReLU on the hidden layers when ``relu``."""
        out = [x]
        for i, (weight, bias, _, _) in enumerate(self.layers):
            z = torch.addmm(bias, out[-1], weight.t())
            out.append(z.relu_() if self.relu and i < len(self.layers) - 1 else z)
        return out

    def step(self, x: torch.Tensor, y: torch.Tensor) -> float:
        """One RMSProp step on the MSE of H(x) against y; returns the loss before the step.

        Backward of the mean of (H - y)^2 over its B n entries: g = 2 (H - y) / (B n) at the output,
        then per layer from the last dW = g^T a, db = sum_rows g, g <- (g W) masked where ReLU cut.
        RMSProp: v <- alpha v + (1 - alpha) grad^2, w <- w - lr grad / (sqrt(v) + eps)."""
        acts = self.activations(x)
        diff = acts[-1] - y
        loss = float(diff.square().mean())
        g = diff.mul_(2.0 / diff.numel())
        for i in range(len(self.layers) - 1, -1, -1):
            weight, _, d_weight, d_bias = self.layers[i]
            torch.mm(g.t(), acts[i], out=d_weight)
            torch.sum(g, 0, out=d_bias)
            if i:
                g = g.mm(weight)
                if self.relu:
                    g.masked_fill_(acts[i] <= 0, 0.0)
        self.square_avg.mul_(self.ALPHA).addcmul_(self.grad, self.grad, value=1.0 - self.ALPHA)
        self.w.addcdiv_(self.grad, self.square_avg.sqrt().add_(self.EPS), value=-self.lr)
        return loss

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """H(x) (B, n) for x (B, m)."""
        return self.activations(x)[-1]

    def snapshot(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Copies of the weights and the RMSProp state, for ``restore``."""
        return self.w.clone(), self.square_avg.clone()

    def restore(self, saved: tuple[torch.Tensor, torch.Tensor]) -> None:
        """Put back a ``snapshot``."""
        self.w.copy_(saved[0])
        self.square_avg.copy_(saved[1])

    def finite(self) -> bool:
        """Whether every weight is finite."""
        return bool(torch.isfinite(self.w).all())


class DnnInverseModel:
    """DeformationModel du = H(ds), an online-trained network (000 V); H ignores s and q."""

    config_class = DnnConfig

    def __init__(self, cfg: DnnConfig | None = None) -> None:
        self.cfg = cfg or DnnConfig()
        self._rng = np.random.default_rng(self.cfg.seed)
        self._nn: _Network | None = None

    @on_one_thread
    def fit(self, batch: ExplorationBatch) -> None:
        """A fresh network (weights from ``seed``) trained ``fit_epochs`` epochs on the batch's
        differences ds (M, m) -> du (M, n); the pairs fill the replay buffer. A fit that diverges
        raises BadInput and leaves the model as it was."""
        if not isinstance(batch, ExplorationBatch):
            raise BadInput(f"fit needs an ExplorationBatch, got {type(batch).__name__}")
        with np.errstate(over="ignore", invalid="ignore"):
            ds = as_array("ds", batch.ds, (None, None), finite=True)
            du = as_array("du", batch.du, (len(ds), None), finite=True)
            ds_scale = float(np.sqrt(np.mean(ds**2)))
            du_scale = np.sqrt(np.mean(du**2, axis=0))
        if not (np.isfinite(ds_scale) and np.all(np.isfinite(du_scale))):
            raise BadInput(f"dnn: samples up to |ds| = {np.abs(ds).max():.3g}, |du| = {np.abs(du).max():.3g} "
                           "overflow their scale")
        tiny = np.finfo(np.float32).tiny
        ds_scale = ds_scale if ds_scale > tiny else 1.0
        floor = float(du_scale.max()) if du_scale.max() > tiny else 1.0  # an axis never moved: the others' scale
        du_scale = np.where(du_scale > tiny, du_scale, floor)
        rng = np.random.default_rng(self.cfg.seed)
        net = _Network(self.cfg, ds.shape[1], du.shape[1], ds_scale, du_scale)
        x, y = net.scaled(ds, du)
        b = self.cfg.batch_size
        for _ in range(self.cfg.fit_epochs):
            order = torch.from_numpy(rng.permutation(len(x)))
            for start in range(0, len(x), b):
                idx = order[start:start + b]
                net.step(x[idx], y[idx])
        if not net.finite():
            raise BadInput("dnn: training on the exploration samples diverged (non-finite weights)")
        net.push(x, y)
        self._nn, self._rng = net, rng

    @on_one_thread
    def observe(self, s: np.ndarray, q: np.ndarray, ds: np.ndarray, du: np.ndarray) -> None:
        """Add the pair ds (m,), du (n,) to the replay buffer and take ``steps_per_observe`` steps on
        it plus up to ``batch_size - 1`` replayed pairs (000 V-B). An update that turns a weight or
        the loss non-finite is undone (weights and optimiser state) and raises BadInput."""
        net = self._fitted()
        ds = as_array("ds", ds, (net.m,), finite=True)
        du = as_array("du", du, (net.n,), finite=True)
        with np.errstate(over="ignore"):  # an overflowing |du| is refused by ``scaled``
            if float(du @ du) < self.cfg.min_motion**2:
                return
        x, y = net.scaled(ds[None], du[None])
        saved = net.snapshot()
        head, count = net.head, net.count
        overwritten = net.x[head].clone(), net.y[head].clone()
        net.push(x, y)
        size = len(net.x)
        newest = (net.head - 1) % size
        ok = True
        for _ in range(self.cfg.steps_per_observe):
            back = self._rng.choice(net.count - 1, size=min(self.cfg.batch_size - 1, net.count - 1), replace=False)
            idx = torch.from_numpy(np.concatenate([[newest], (newest - 1 - back) % size]))
            ok = bool(np.isfinite(net.step(net.x[idx], net.y[idx])))
            if not ok:
                break
        if not (ok and net.finite()):
            net.restore(saved)
            net.head, net.count = head, count
            net.x[head], net.y[head] = overwritten
            raise BadInput(f"dnn: the update from |ds| up to {np.abs(ds).max():.3g}, |du| up to "
                           f"{np.abs(du).max():.3g} diverged; the weights are restored")

    @on_one_thread
    def command(self, s: np.ndarray, q: np.ndarray, ds_wanted: np.ndarray) -> np.ndarray:
        """du (n,) = H(ds_wanted (m,)), float64; BadInput when the answer is not finite."""
        net = self._fitted()
        ds_wanted = as_array("ds_wanted", ds_wanted, (net.m,), finite=True)
        x, _ = net.scaled(ds_wanted[None], np.zeros((1, net.n)))
        out = net.forward(x)[0].numpy().astype(np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            du = out * net.du_scale
        if not np.all(np.isfinite(du)):
            raise BadInput(f"dnn: ds_wanted up to {np.abs(ds_wanted).max():.3g} gives a non-finite motion")
        return du

    def _fitted(self) -> _Network:
        if self._nn is None:
            raise NotFitted(f"{type(self).__name__}: fit it on exploration samples first")
        return self._nn
