"""The depth-image CNN ensemble of 003 III-C: VGG-like nets that read one preprocessed S x S depth
image of the carbon-fibre ply (m, 0 where masked out) and give the human-robot displacement d (3,) m;
the ensemble's estimate is the members' mean.

003 III-C: "blocks of two convolutional layers interspersed by batch normalization and then a
maxpool layer. After those blocks, fully-connected layers combined with dropout layers ... The nets'
differences consisted of number blocks, kernel sizes, and strides of both convolutional and maxpool
layers." The three ``VARIANTS`` differ in exactly those; they are sized for a 2-core CPU (the paper
ran an RTX 3070 Ti). ``ReferenceNet`` is the network the paper's public code trains, kept as a
reference row.

Scaling: a net reads image / depth (the training images' largest depth, so its input lies in
[0, 1]) and gives d standardised per axis: d = mean + std * output. The ensemble file
(``save_ensemble``) holds the format tag, the image side, the scaling, each member's name, kind,
config and state dict, and a ``meta`` dict passed through untouched (the dataset's preprocessing).
It is read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from shapeservo.errors import BadInput, CorruptFile
from shapeservo.offline.files import read_torch_file, write_torch_file
from shapeservo.types import as_array, check_number

FORMAT = "shapeservo-ply-ensemble"
FORMAT_VERSION = 1


def _side(size: int, kernel: int, stride: int, padding: int = 0) -> int:
    """Output side of a convolution or pooling over ``size`` pixels."""
    return (size + 2 * padding - kernel) // stride + 1


@dataclass(frozen=True)
class VggConfig:
    """One VGG-like net of 003 III-C. blocks: output channels of each block of two convolutions
    (conv, batch norm, ReLU, twice; then a max-pool); kernel: the convolutions' kernel size (padding
    kernel // 2); stride: the stride of the first convolution (all others 1); pool, pool_stride: the
    max-pools' kernel and stride; fc: widths of the hidden fully-connected layers, each followed by
    ReLU and dropout with probability ``dropout``."""

    blocks: tuple[int, ...] = (16, 32, 64)
    kernel: int = 3
    stride: int = 2
    pool: int = 2
    pool_stride: int = 2
    fc: tuple[int, ...] = (128,)
    dropout: float = 0.25

    def __post_init__(self) -> None:
        object.__setattr__(self, "blocks", tuple(self.blocks))
        object.__setattr__(self, "fc", tuple(self.fc))
        if not self.blocks:
            raise BadInput("VggConfig.blocks must name at least one block")
        for c in (*self.blocks, *self.fc):
            check_number("VggConfig channel/width", c, integer=True, at_least=1)
        check_number("VggConfig.kernel", self.kernel, integer=True, at_least=1)
        if self.kernel % 2 == 0:
            raise BadInput(f"VggConfig.kernel must be odd (same padding), got {self.kernel}")
        for name in ("stride", "pool", "pool_stride"):
            check_number(f"VggConfig.{name}", getattr(self, name), integer=True, at_least=1)
        check_number("VggConfig.dropout", self.dropout, at_least=0, at_most=0.99)

    def feature_side(self, size: int) -> int:
        """The side of the last block's output for an S = ``size`` input; BadInput when it vanishes."""
        side = _side(size, self.kernel, self.stride, self.kernel // 2)
        for _ in self.blocks:
            side = _side(side, self.pool, self.pool_stride)
            if side < 1:
                raise BadInput(f"{self} reduces a {size} x {size} image to nothing; use fewer blocks or "
                               "smaller strides")
        return side


@dataclass(frozen=True)
class ReferenceConfig:
    """The paper code's net: 5 x 5 convolutions (padding 2, stride 1) with ``channels``, each
    preceded by a BatchNorm2d (the first one's on the input) and followed by ReLU, a 2 x 2 max-pool
    after every second one; then the hidden fully-connected layers ``fc``, each with ReLU and dropout."""

    channels: tuple[int, ...] = (32, 64, 64, 64, 64, 64)
    kernel: int = 5
    fc: tuple[int, ...] = (500, 100)
    dropout: float = 0.25

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(self.channels))
        object.__setattr__(self, "fc", tuple(self.fc))
        if not self.channels or len(self.channels) % 2:
            raise BadInput(f"ReferenceConfig.channels must hold pairs of convolutions, got {self.channels}")
        for c in (*self.channels, *self.fc):
            check_number("ReferenceConfig channel/width", c, integer=True, at_least=1)
        check_number("ReferenceConfig.kernel", self.kernel, integer=True, at_least=1)
        check_number("ReferenceConfig.dropout", self.dropout, at_least=0, at_most=0.99)

    def feature_side(self, size: int) -> int:
        side = size // 2 ** (len(self.channels) // 2)
        if side < 1:
            raise BadInput(f"the reference net reduces a {size} x {size} image to nothing")
        return side


def reference_config() -> ReferenceConfig:
    """The network of the paper's public code (six 5 x 5 convolutions 32-64-64-64-64-64, FC 500-100-3)."""
    return ReferenceConfig()


def _head(features: int, widths: Sequence[int], dropout: float) -> list[nn.Module]:
    """Flatten, then Linear + ReLU + Dropout per hidden width, then Linear(.., 3)."""
    layers: list[nn.Module] = [nn.Flatten()]
    for width in widths:
        layers += [nn.Linear(features, width), nn.ReLU(), nn.Dropout(dropout)]
        features = width
    return [*layers, nn.Linear(features, 3)]


class VggRegressor(nn.Module):
    """003 III-C's VGG-like net: (B, 1, S, S) scaled depth -> (B, 3) standardised displacement."""

    def __init__(self, cfg: VggConfig, size: int = 128) -> None:
        super().__init__()
        self.cfg, self.size = cfg, size
        side = cfg.feature_side(size)
        layers: list[nn.Module] = [nn.BatchNorm2d(1)]
        channels = 1
        for b, out in enumerate(cfg.blocks):
            for i in range(2):
                stride = cfg.stride if (b, i) == (0, 0) else 1
                layers += [nn.Conv2d(channels, out, cfg.kernel, stride=stride, padding=cfg.kernel // 2),
                           nn.BatchNorm2d(out), nn.ReLU()]
                channels = out
            layers.append(nn.MaxPool2d(cfg.pool, cfg.pool_stride))
        self.layers = nn.Sequential(*layers, *_head(channels * side * side, cfg.fc, cfg.dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class ReferenceNet(nn.Module):
    """The paper code's net (``ReferenceConfig``): (B, 1, S, S) -> (B, 3)."""

    def __init__(self, cfg: ReferenceConfig | None = None, size: int = 128) -> None:
        super().__init__()
        cfg = cfg or reference_config()
        self.cfg, self.size = cfg, size
        side = cfg.feature_side(size)
        layers: list[nn.Module] = []  # the first convolution's batch norm is the input's
        channels = 1
        for i, out in enumerate(cfg.channels):
            layers += [nn.BatchNorm2d(channels), nn.Conv2d(channels, out, cfg.kernel, padding=cfg.kernel // 2),
                       nn.ReLU()]
            if i % 2:
                layers.append(nn.MaxPool2d(2))
            channels = out
        self.layers = nn.Sequential(*layers, *_head(channels * side * side, cfg.fc, cfg.dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


VARIANTS: dict[str, VggConfig] = {
    # 128 -> 64 (conv stride 2) -> pools 32, 16, 8: 64 x 8 x 8 features
    "a": VggConfig(blocks=(16, 32, 64), kernel=3, stride=2, pool=2, pool_stride=2, fc=(128,)),
    # one more block, overlapping 3 x 3 pools of stride 2: 64 -> 31, 15, 7, 3
    "b": VggConfig(blocks=(16, 32, 64, 64), kernel=3, stride=2, pool=3, pool_stride=2, fc=(256, 64)),
    # 5 x 5 kernels, a first convolution of stride 4: 128 -> 32 -> pools 16, 8, 4
    "c": VggConfig(blocks=(32, 64, 64), kernel=5, stride=4, pool=2, pool_stride=2, fc=(128,)),
}

NetConfig = VggConfig | ReferenceConfig
_KINDS: dict[str, tuple[type[VggConfig] | type[ReferenceConfig], type[nn.Module]]] = {
    "vgg": (VggConfig, VggRegressor), "reference": (ReferenceConfig, ReferenceNet)}


def kind_of(cfg: NetConfig) -> str:
    """"vgg" or "reference", the file's name for the config's net."""
    return "reference" if isinstance(cfg, ReferenceConfig) else "vgg"


def build_net(cfg: NetConfig, size: int) -> nn.Module:
    """The untrained net of ``cfg`` for S = ``size`` images (its weights drawn from torch's RNG)."""
    return _KINDS[kind_of(cfg)][1](cfg, size)


@dataclass(frozen=True)
class Scaling:
    """net input = image / depth; d = mean + std * net output (mean, std (3,) m)."""

    depth: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def __post_init__(self) -> None:
        check_number("Scaling.depth", self.depth, above=0)
        for name in ("mean", "std"):
            value = tuple(getattr(self, name))
            if len(value) != 3 or not np.all(np.isfinite(value)):
                raise BadInput(f"Scaling.{name} must be 3 finite numbers, got {value}")
            object.__setattr__(self, name, value)
        if min(self.std) <= 0:
            raise BadInput(f"Scaling.std must be positive, got {self.std}")

    @classmethod
    def of(cls, depth: float, displacement: np.ndarray) -> Scaling:
        """From the training images' largest depth (m) and their labels (N, 3) m."""
        if not depth > 0:
            raise BadInput("the training images are all masked out (largest depth 0)")
        std = np.maximum(np.std(displacement, axis=0), 1e-6)  # one axis may never move
        return cls(depth, tuple(float(v) for v in np.mean(displacement, axis=0)), tuple(float(v) for v in std))

    def inputs(self, images: torch.Tensor) -> torch.Tensor:
        """(B, S, S) m -> (B, 1, S, S) net input."""
        return (images / self.depth).unsqueeze(1)

    def displacement(self, outputs: torch.Tensor) -> torch.Tensor:
        """(..., 3) net outputs -> d (..., 3) m."""
        mean, std = (torch.as_tensor(v, dtype=outputs.dtype) for v in (self.mean, self.std))
        return mean + std * outputs


def float32_images(images: Any, size: int) -> np.ndarray:
    """``images`` as (B, size, size) float32 depth (m); BadInput unless they are real, finite numbers
    within float32's range (a value beyond it would become inf)."""
    images = as_array("ply ensemble images", images, (None, size, size), finite=True, copy=False)
    if np.any(np.abs(images) > np.finfo(np.float32).max):
        raise BadInput(f"ply ensemble images: values up to {np.max(np.abs(images)):g} m lie beyond float32's range")
    return images.astype(np.float32)


class PlyEnsemble:
    """The members of 003 III-C's ensemble with their scaling; ``predict`` averages them.

    names: (k,) member names; configs, nets: theirs; size: S; meta: the dataset's facts. The first
    prediction traces each net in eval mode and freezes it with its batch norms folded into the
    convolutions (``torch.jit.optimize_for_inference``: about 5 -> 3.3 ms per image for the three
    variants on 2 threads), so weights changed afterwards need a new ensemble."""

    def __init__(self, names: Sequence[str], configs: Sequence[NetConfig], nets: Sequence[nn.Module],
                 scaling: Scaling, size: int, meta: dict[str, Any] | None = None) -> None:
        if not names or not len(names) == len(configs) == len(nets):
            raise BadInput(f"PlyEnsemble needs one name and config per net, got {len(names)} names, "
                           f"{len(configs)} configs, {len(nets)} nets")
        self.names, self.configs, self.nets = tuple(names), tuple(configs), tuple(nets)
        self.scaling, self.size, self.meta = scaling, size, dict(meta or {})
        for net in self.nets:
            net.eval()
        self._frozen: list[torch.jit.ScriptModule] = []

    def _inference_nets(self) -> list[torch.jit.ScriptModule]:
        if not self._frozen:
            example = torch.zeros(1, 1, self.size, self.size)
            with torch.no_grad(), warnings.catch_warnings():
                # TorchScript is deprecated for torch.compile, which needs a C++ compiler at run time
                # and compiles for tens of seconds; TorchScript still runs, and needs neither
                warnings.simplefilter("ignore", DeprecationWarning)
                self._frozen = [torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(net, example)))
                                for net in self.nets]
        return self._frozen

    def predict_members(self, images: np.ndarray) -> np.ndarray:
        """(k, B, 3) float64 each member's d (m) for ``images`` (B, S, S) float32 m."""
        images = float32_images(images, self.size)
        with torch.inference_mode():
            x = self.scaling.inputs(torch.from_numpy(images))
            out = torch.stack([net(x) for net in self._inference_nets()])
            return self.scaling.displacement(out.double()).numpy()

    def predict(self, images: np.ndarray) -> np.ndarray:
        """(B, 3) float64 the ensemble's d (m): the mean of the members' (003 III-C)."""
        return self.predict_members(images).mean(axis=0)


def save_ensemble(path: str | Path, ensemble: PlyEnsemble) -> None:
    """Write ``ensemble`` to ``path`` atomically (see the module's docstring)."""
    try:
        json.dumps(ensemble.meta, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise BadInput(f"{path}: the ensemble's meta must hold plain JSON values (a dataset manifest's), so "
                       f"torch.load(weights_only=True) reads it back ({exc})") from exc
    members = [{"name": n, "kind": kind_of(c), "config": asdict(c), "model": net.state_dict()}
               for n, c, net in zip(ensemble.names, ensemble.configs, ensemble.nets)]
    write_torch_file(Path(path), FORMAT, FORMAT_VERSION, {"size": ensemble.size, "scaling": asdict(ensemble.scaling),
                                                          "members": members, "meta": ensemble.meta})


def load_ensemble(path: str | Path) -> PlyEnsemble:
    """The ensemble saved at ``path``; CorruptFile when it is missing, damaged or not one."""
    path = Path(path)
    state = read_torch_file(path, FORMAT, FORMAT_VERSION, "ply CNN ensemble")
    try:
        size = int(state["size"])
        s = state["scaling"]
        scaling = Scaling(float(s["depth"]), tuple(map(float, s["mean"])), tuple(map(float, s["std"])))
        names, configs, nets = [], [], []
        for m in state["members"]:
            config = _KINDS[m["kind"]][0](**m["config"])
            with torch.random.fork_rng(devices=[]):  # the drawn weights are overwritten: leave the caller's RNG
                net = build_net(config, size)
            net.load_state_dict(m["model"])
            names.append(str(m["name"]))
            configs.append(config)
            nets.append(net)
        return PlyEnsemble(names, configs, nets, scaling, size, state["meta"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:  # BadInput is a ValueError
        raise CorruptFile(f"{path}: not a valid ply CNN ensemble ({type(exc).__name__}: {exc})") from exc
