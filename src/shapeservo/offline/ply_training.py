"""Training of 003 III-C's depth-CNN ensemble on a ply dataset (``PlySamples``), its Optuna tuning
and its held-out test.

Splits: a seeded ``test_fraction`` of the grid positions (``samples.position``; every placement and
shot of a held-out position) is the ensemble's test set, so the error reported is the one on
unseen human-robot displacements. Each net then trains on its own seeded 80/20 split, by
(placement, position) group, of the remaining samples (003 III-C: "three slightly different nets
on different subsets"); its validation part drives early stopping and the best-validation weights
are the ones the ensemble keeps.

Augmentation on the fly (003 III-C: "pepper and Gaussian noises and random translations"): a random
integer translation with zero fill, Gaussian noise on the ply's pixels, pepper pixels set to 0 or to
the largest depth. Loss: the squared error summed over the three axes (m^2), averaged over the
batch; the reference net (``ReferenceNet``) is trained with the paper code's settings (Adam at
4.6e-5, weight decay 1e-5, batches of 64, patience 10, and its loss: the squared error summed over
the axes, which its code computes under the name MSE).

Files in the output folder: ``checkpoint_<member>.pt`` per net (rewritten atomically after every
epoch: weights, optimiser, RNG states, best-so-far, patience count, history, so ``resume`` goes on
bit-exactly), ``ensemble.pt`` (``ply_cnn.save_ensemble``), ``reference.pt`` when trained,
``metrics.json`` and ``loss.png``; ``tune`` adds ``optuna.db`` and ``optuna_<variant>.json``.
metrics.json: ``members`` (per net: config, params, seed, sample counts, per-epoch ``train_loss``,
``validation_loss`` and ``wall_s``, ``best_epoch``, ``stopped_early``, ``wall_time_s``), ``test``
(the held-out positions: per net, ``ensemble`` and ``reference`` the mean Euclidean error
``mean_error_m`` and the per-axis mean absolute errors ``mae_m``) and ``settings``.
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from shapeservo.config import to_dict
from shapeservo.errors import BadInput, CorruptFile
from shapeservo.features.ply_cnn import (
    VARIANTS,
    NetConfig,
    PlyEnsemble,
    Scaling,
    build_net,
    kind_of,
    reference_config,
    save_ensemble,
)
from shapeservo.offline.files import atomic_path, read_torch_file, write_torch_file
from shapeservo.offline.ply_data import PlySamples
from shapeservo.offline.reproducible import reproducible
from shapeservo.types import check_number

CHECKPOINT_FORMAT = "shapeservo-ply-checkpoint"
CHECKPOINT_VERSION = 1
ENSEMBLE = "ensemble.pt"
REFERENCE = "reference.pt"
METRICS = "metrics.json"
REFERENCE_NAME = "reference"
HYPER = ("lr", "batch", "weight_decay", "dropout")  # what tuning sets per member


@dataclass(frozen=True)
class PlyTrainConfig:
    """epochs: the most per net (early stopping with ``patience`` ends sooner); batch, Adam lr and
    weight decay of the VGG-like members; lr_decay: each epoch's learning rate is the previous one's
    times this (epoch e trains at lr * lr_decay^e; 1 keeps it constant; the reference net keeps its
    constant ``reference_lr``); test_fraction: the grid positions held out; validation_fraction:
    each net's validation share of the rest; pepper: the probability a pixel is set to 0 or the
    largest depth; noise_m: the Gaussian noise (m) on the ply's pixels; shift_px: the largest
    translation (px) per axis; reference_*: the paper code's settings for the reference net (its
    epochs apart: one takes many minutes on a CPU); seed: splits, weights and augmentation.

    shift_px defaults to 0, although 003 III-C translates its images: the camera rides on the tool,
    so where the ply lies in the image is part of the displacement, and a translation of a few
    pixels (at 128 px about 9 mm each where the hands hold the ply) teaches the nets to ignore it.
    On ``shapeservo dataset ply``'s data, member c (30 epochs at lr_decay 0.9) scored 1.08 cm on
    the held-out positions with shift_px = 4 against 0.95 cm with 0, and its error on its own
    training images fell from 0.94 to 0.73 cm. With a constant lr (the first version) the three
    members' validation losses jumped 2-5x between epochs to the end and c scored 1.36 cm.

    Sized for 2 CPU cores: over 8190 synthetic samples of 128 x 128 (5242 training, 1310 validation
    per net) an epoch of variant a, b, c took 18, 19, 16 s on 2 threads, so 40 epochs of the three
    take about 35 min (the 7056 of ``shapeservo dataset ply`` a sixth less); an epoch of the
    reference net took 8.6 min."""

    epochs: int = 40
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-5
    patience: int = 10
    test_fraction: float = 0.2
    validation_fraction: float = 0.2
    pepper: float = 0.01
    noise_m: float = 0.002
    shift_px: int = 0
    lr_decay: float = 0.9
    reference_epochs: int = 3
    reference_batch: int = 64
    reference_lr: float = 4.6e-5
    reference_weight_decay: float = 1e-5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch", "patience", "reference_epochs", "reference_batch"):
            check_number(name, getattr(self, name), integer=True, at_least=1)
        for name in ("lr", "reference_lr"):
            check_number(name, getattr(self, name), above=0)
        for name in ("weight_decay", "reference_weight_decay", "noise_m"):
            check_number(name, getattr(self, name), at_least=0)
        for name in ("test_fraction", "validation_fraction"):
            check_number(name, getattr(self, name), above=0, at_most=0.9)
        check_number("pepper", self.pepper, at_least=0, at_most=1)
        check_number("lr_decay", self.lr_decay, above=0, at_most=1)
        check_number("shift_px", self.shift_px, integer=True, at_least=0)
        check_number("seed", self.seed, integer=True, at_least=0)


@dataclass(frozen=True)
class _Member:
    """One net to train: its config and optimiser settings."""

    name: str
    config: NetConfig
    lr: float
    batch: int
    weight_decay: float
    epochs: int
    lr_decay: float = 1.0  # epoch e trains at lr * lr_decay^e

    def hyper(self) -> dict[str, Any]:
        return {"lr": self.lr, "batch": self.batch, "weight_decay": self.weight_decay,
                "dropout": self.config.dropout}


# ----------------------------------------------------------------------------- splits


def split_by(keys: np.ndarray, fraction: float, seed: int | Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """(kept, held) sorted indices into ``keys`` (N,): a seeded ``fraction`` (in (0, 1]) of the
    distinct keys (at least one, never all) and every sample of theirs is held out."""
    check_number("fraction", fraction, above=0, at_most=1)
    keys = np.asarray(keys)
    distinct = np.unique(keys)
    if len(distinct) < 2:
        raise BadInput(f"cannot hold out a share of {len(distinct)} distinct positions/groups; need at least 2")
    count = min(max(int(round(fraction * len(distinct))), 1), len(distinct) - 1)
    held = np.random.default_rng(seed).choice(distinct, count, replace=False)
    mask = np.isin(keys, held)
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def split_positions(samples: PlySamples, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train_idx, test_idx): a seeded ``fraction`` of the grid positions held out, with all their
    placements and shots (the ensemble's test set: unseen human-robot displacements)."""
    return split_by(samples.position, fraction, seed)


def member_seed(seed: int, name: str) -> int:
    """The seed of member ``name``'s split, initial weights and augmentation (one per name, so a
    net's run does not depend on which others train)."""
    return int(np.random.SeedSequence([seed, zlib.crc32(name.encode())]).generate_state(1)[0])


def member_split(samples: PlySamples, rest: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) indices into ``samples``: ``rest`` split by group, ``fraction`` held out."""
    train, val = split_by(samples.groups()[rest], fraction, [seed, 0])
    return rest[train], rest[val]


# ----------------------------------------------------------------------------- augmentation


def translate(images: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """(B, S, S) images moved by integer ``shifts`` (B, 2) (rows down, columns right), zero fill."""
    out = np.zeros_like(images)
    size = images.shape[1]
    for i, (dy, dx) in enumerate(np.asarray(shifts, dtype=int)):
        if abs(dy) < size and abs(dx) < size:
            out[i, max(dy, 0):size + min(dy, 0), max(dx, 0):size + min(dx, 0)] = \
                images[i, max(-dy, 0):size - max(dy, 0), max(-dx, 0):size - max(dx, 0)]
    return out


def augment(images: np.ndarray, cfg: PlyTrainConfig, depth: float, rng: np.random.Generator) -> np.ndarray:
    """003 III-C's augmentation of (B, S, S) float32 depth images (m): a translation of up to
    ``shift_px`` per axis, Gaussian noise of ``noise_m`` on the ply's (non-zero) pixels, then pepper:
    each pixel with probability ``pepper`` set to 0 or to ``depth`` (half each)."""
    shifts = rng.integers(-cfg.shift_px, cfg.shift_px + 1, size=(len(images), 2))
    out = translate(images, shifts)
    noise = rng.standard_normal(out.shape, dtype=np.float32) * np.float32(cfg.noise_m)
    out = np.where(out > 0, np.maximum(out + noise, 0), out)
    u = rng.random(out.shape, dtype=np.float32)
    out[u < cfg.pepper] = 0.0
    out[u < cfg.pepper / 2] = depth
    return out


# ----------------------------------------------------------------------------- training


def batch_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of the squared error (B, 3) m summed over the axes."""
    squared = (predicted - target).square()
    return squared.sum(dim=1).mean()


@dataclass
class _Data:
    """The samples as tensors and their scaling, shared by every member."""

    images: np.ndarray  # (N, S, S) float32 m
    targets: torch.Tensor  # (N, 3) float32 m
    scaling: Scaling

    @classmethod
    def of(cls, samples: PlySamples, fit: np.ndarray) -> _Data:
        """Scaled by the samples at ``fit`` (the training side)."""
        depth = float(samples.images.max(axis=(1, 2))[fit].max())
        return cls(samples.images, torch.tensor(samples.displacement, dtype=torch.float32),
                   Scaling.of(depth, samples.displacement[fit]))

    def predict(self, net: torch.nn.Module, index: np.ndarray, batch: int = 256) -> torch.Tensor:
        """(n, 3) d (m) of ``net`` (eval mode) for the samples at ``index``."""
        net.eval()
        with torch.inference_mode():
            return torch.cat([self.scaling.displacement(net(self.scaling.inputs(torch.from_numpy(
                self.images[index[i:i + batch]])))) for i in range(0, len(index), batch)])


@dataclass
class _Run:
    """One net's training state: everything a checkpoint holds."""

    net: torch.nn.Module
    optimiser: torch.optim.Optimizer
    rng: np.random.Generator  # batch order and augmentation
    epoch: int = 0  # the next epoch to run
    best_loss: float = float("inf")
    best_epoch: int = -1
    best_model: dict[str, torch.Tensor] | None = None
    bad_epochs: int = 0
    stopped: bool = False
    history: dict[str, list[float]] = field(default_factory=lambda: {"train": [], "validation": [], "wall_s": []})

    @classmethod
    def start(cls, member: _Member, size: int, seed: int) -> _Run:
        torch.manual_seed(seed)
        net = build_net(member.config, size)
        optimiser = torch.optim.Adam(net.parameters(), lr=member.lr, weight_decay=member.weight_decay)
        return cls(net, optimiser, np.random.default_rng([seed, 1]))

    def state(self, settings: dict[str, Any]) -> dict[str, Any]:
        return {"settings": settings, "model": self.net.state_dict(), "optimizer": self.optimiser.state_dict(),
                "torch_rng": torch.get_rng_state(), "numpy_rng": json.dumps(self.rng.bit_generator.state),
                "epoch": self.epoch, "best_loss": self.best_loss, "best_epoch": self.best_epoch,
                "best_model": self.best_model, "bad_epochs": self.bad_epochs, "stopped": self.stopped,
                "history": self.history}

    def restore(self, state: dict[str, Any], path: Path) -> None:
        """Continue from a checkpoint's ``state``; CorruptFile naming ``path`` when it does not fit."""
        try:
            self.net.load_state_dict(state["model"])
            self.optimiser.load_state_dict(state["optimizer"])
            torch.set_rng_state(state["torch_rng"])
            self.rng.bit_generator.state = json.loads(state["numpy_rng"])
            self.epoch, self.best_epoch, self.bad_epochs = (int(state[k]) for k in ("epoch", "best_epoch",
                                                                                    "bad_epochs"))
            self.best_loss, self.stopped, self.best_model = float(state["best_loss"]), bool(state["stopped"]), \
                state["best_model"]
            self.history = {k: list(state["history"][k]) for k in self.history}
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CorruptFile(f"{path}: not a valid ply CNN checkpoint ({type(exc).__name__}: {exc})") from exc

    def train_epoch(self, data: _Data, index: np.ndarray, member: _Member, cfg: PlyTrainConfig) -> float:
        """One pass over ``index`` in a drawn order, augmented; the mean training loss."""
        self.net.train()
        for group in self.optimiser.param_groups:
            group["lr"] = member.lr * member.lr_decay ** self.epoch
        order = index[self.rng.permutation(len(index))]
        total = 0.0
        for batch in np.array_split(order, max(1, -(-len(order) // member.batch))):  # no batch of 1 for BatchNorm
            images = augment(data.images[batch], cfg, data.scaling.depth, self.rng)
            self.optimiser.zero_grad()
            predicted = data.scaling.displacement(self.net(data.scaling.inputs(torch.from_numpy(images))))
            loss = batch_loss(predicted, data.targets[batch])
            if not torch.isfinite(loss):
                raise BadInput(f"ply CNN {member.name} diverged at epoch {self.epoch} (loss {float(loss)}); lower lr")
            loss.backward()
            self.optimiser.step()
            total += float(loss.detach()) * len(batch)
        return total / len(order)

    def validate(self, data: _Data, index: np.ndarray, member: _Member) -> float:
        return float(batch_loss(data.predict(self.net, index), data.targets[index]))

    def fit(self, data: _Data, train: np.ndarray, val: np.ndarray, member: _Member, cfg: PlyTrainConfig,
            after_epoch: Callable[[_Run], None] | None = None, progress: bool = False) -> None:
        """Epochs up to ``member.epochs`` with early stopping; ``after_epoch(self)`` after each."""
        with tqdm(total=member.epochs, initial=self.epoch, desc=f"train ply {member.name}", unit="epoch",
                  disable=not progress) as bar:
            while self.epoch < member.epochs and not self.stopped:
                t0 = time.perf_counter()
                train_loss = self.train_epoch(data, train, member, cfg)
                val_loss = self.validate(data, val, member)
                self.history["train"].append(train_loss)
                self.history["validation"].append(val_loss)
                self.history["wall_s"].append(time.perf_counter() - t0)
                if val_loss < self.best_loss:
                    self.best_loss, self.best_epoch, self.bad_epochs = val_loss, self.epoch, 0
                    self.best_model = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
                else:
                    self.bad_epochs += 1
                    self.stopped = self.bad_epochs >= cfg.patience
                self.epoch += 1
                if after_epoch is not None:
                    after_epoch(self)
                bar.update(1)
                bar.set_postfix(train=f"{train_loss:.3g}", val=f"{val_loss:.3g}")

    def best_net(self) -> torch.nn.Module:
        """The net with its best-validation weights."""
        if self.best_model is not None:
            self.net.load_state_dict(self.best_model)
        return self.net.eval()


def check_members(names: Sequence[str], params: Mapping[str, Mapping[str, Any]] | None = None) -> None:
    """BadInput unless ``names`` are one or more distinct names of ``VARIANTS`` and ``params`` (per
    member, tuned values) names none other."""
    params = params or {}
    unknown = [n for n in names if n not in VARIANTS] + [n for n in params if n not in VARIANTS]
    if unknown or not names or len(set(names)) != len(names):
        tuned = f" (params for {sorted(params)})" if params else ""
        raise BadInput(f"ply ensemble members must be distinct names among {sorted(VARIANTS)}, got {list(names)}"
                       + tuned)


def _tuned(cfg: PlyTrainConfig, name: str, params: Mapping[str, Any]) -> tuple[PlyTrainConfig, NetConfig]:
    """``cfg`` and member ``name``'s net config with its tuned ``params`` (of ``HYPER``) in place,
    checked by those classes' own rules; BadInput naming the member otherwise."""
    unknown = sorted(set(params) - set(HYPER))
    if unknown:
        raise BadInput(f"params of ply member {name}: unknown {unknown}; known {HYPER}")
    try:
        tuned = replace(cfg, **{k: v for k, v in params.items() if k != "dropout"})
        config = replace(VARIANTS[name], dropout=params.get("dropout", VARIANTS[name].dropout))
    except BadInput as exc:
        raise BadInput(f"params of ply member {name}: {exc}") from exc
    return tuned, replace(config, dropout=float(config.dropout))


def _members(cfg: PlyTrainConfig, names: Sequence[str], reference: bool,
             params: Mapping[str, Mapping[str, Any]]) -> list[_Member]:
    check_members(names, params)
    out = []
    for name in names:
        tuned, config = _tuned(cfg, name, params.get(name, {}))
        out.append(_Member(name, config, float(tuned.lr), int(tuned.batch), float(tuned.weight_decay), cfg.epochs,
                           cfg.lr_decay))
    if reference:
        out.append(_Member(REFERENCE_NAME, reference_config(), cfg.reference_lr, cfg.reference_batch,
                           cfg.reference_weight_decay, cfg.reference_epochs))
    return out


def fingerprint(samples: PlySamples) -> str:
    """A hash of the samples' images and labels (a checkpoint is resumed on the data it began with)."""
    h = hashlib.blake2b(digest_size=16)
    for a in (samples.images, samples.displacement, samples.placement, samples.position, samples.shot):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _predict(ensemble: PlyEnsemble, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """(k, N, 3) the members' d (m) for ``images`` (N, S, S), ``batch`` images at a time."""
    return np.concatenate([ensemble.predict_members(images[i:i + batch]) for i in range(0, len(images), batch)],
                          axis=1)


def _errors(predicted: np.ndarray, truth: np.ndarray) -> dict[str, Any]:
    """Mean Euclidean error (m) and per-axis mean absolute errors (3,) m of predictions (n, 3)."""
    diff = predicted - truth
    return {"mean_error_m": float(np.linalg.norm(diff, axis=1).mean()),
            "mae_m": [float(v) for v in np.abs(diff).mean(axis=0)]}


def train_ensemble(samples: PlySamples, out: str | Path, cfg: PlyTrainConfig | None = None, resume: bool = False,
                   progress: bool = True, members: Sequence[str] = ("a", "b", "c"), reference: bool = False,
                   params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """Train the ensemble's ``members`` (names of ``VARIANTS``) in turn, and the reference net when
    ``reference``, into folder ``out`` (see the module's docstring); return the metrics.

    params: per member, tuned values of ``HYPER`` (lr, batch, weight_decay, dropout) over ``cfg``'s.
    resume: go on from each net's checkpoint (a net without one starts afresh); a damaged or foreign
    checkpoint is a CorruptFile, one of other data or settings a BadInput. ``cfg.epochs`` and
    ``cfg.reference_epochs`` may grow between calls: the run goes on as an uninterrupted one would.
    torch's deterministic algorithms are on meanwhile (same seed, same weights); the caller's global
    torch generator is left as it was."""
    with reproducible():
        return _train_ensemble(samples, Path(out), cfg or PlyTrainConfig(), resume, progress,
                               _members(cfg or PlyTrainConfig(), members, reference, params or {}))


def _train_ensemble(samples: PlySamples, out: Path, cfg: PlyTrainConfig, resume: bool, progress: bool,
                    members: list[_Member]) -> dict[str, Any]:
    rest, test = split_positions(samples, cfg.test_fraction, cfg.seed)
    data = _Data.of(samples, rest)
    data_id = {"samples": len(samples), "size": samples.size, "fingerprint": fingerprint(samples)}
    common = {k: v for k, v in to_dict(cfg).items() if k not in ("epochs", "reference_epochs")}
    report: dict[str, Any] = {}
    nets: dict[str, torch.nn.Module] = {}
    for member in members:
        seed = member_seed(cfg.seed, member.name)
        train, val = member_split(samples, rest, cfg.validation_fraction, seed)
        settings = {"member": member.name, "kind": kind_of(member.config), "config": to_dict(member.config),
                    "hyper": member.hyper(), "train": common, "data": data_id}
        run = _Run.start(member, samples.size, seed)
        checkpoint = out / f"checkpoint_{member.name}.pt"
        if resume and checkpoint.exists():
            state = read_torch_file(checkpoint, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, "ply CNN checkpoint")
            if state.get("settings") != settings:
                raise BadInput(f"{checkpoint}: trained with other settings or data ({state.get('settings')}); "
                               "train into a new folder")
            run.restore(state, checkpoint)
        run.fit(data, train, val, member, cfg, progress=progress,
                after_epoch=lambda r, path=checkpoint, s=settings: write_torch_file(
                    path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, r.state(s)))
        nets[member.name] = run.best_net()
        report[member.name] = {
            "kind": settings["kind"], "config": settings["config"], "params": member.hyper(), "seed": seed,
            "train_samples": len(train), "validation_samples": len(val), "epochs_done": run.epoch,
            "stopped_early": run.stopped, "best_epoch": run.best_epoch, "best_validation_loss": run.best_loss,
            "train_loss": run.history["train"],
            "validation_loss": run.history["validation"], "wall_s": run.history["wall_s"],
            "wall_time_s": float(sum(run.history["wall_s"]))}
    ensemble_names = [m.name for m in members if m.name != REFERENCE_NAME]
    meta = {**samples.meta, "training": {"seed": cfg.seed, "test_fraction": cfg.test_fraction,
                                         "test_positions": sorted(int(p) for p in np.unique(samples.position[test])),
                                         "member_seeds": {m.name: report[m.name]["seed"] for m in members}}}
    by_name = {m.name: m for m in members}
    ensemble = PlyEnsemble(ensemble_names, [by_name[n].config for n in ensemble_names],
                           [nets[n] for n in ensemble_names], data.scaling, samples.size, meta)
    save_ensemble(out / ENSEMBLE, ensemble)
    truth = samples.displacement[test]
    members_pred = _predict(ensemble, samples.images[test])
    scores = {n: _errors(p, truth) for n, p in zip(ensemble_names, members_pred)}
    scores["ensemble"] = _errors(members_pred.mean(axis=0), truth)
    if REFERENCE_NAME in nets:
        ref = PlyEnsemble([REFERENCE_NAME], [by_name[REFERENCE_NAME].config], [nets[REFERENCE_NAME]], data.scaling,
                          samples.size, meta)
        save_ensemble(out / REFERENCE, ref)
        scores[REFERENCE_NAME] = _errors(_predict(ref, samples.images[test])[0], truth)
    metrics = {"members": report, "test": {"positions": len(meta["training"]["test_positions"]),
                                           "samples": len(test), **scores},
               "settings": {"train": to_dict(cfg), "data": data_id}}
    with atomic_path(out / METRICS) as tmp:
        tmp.write_text(json.dumps(metrics, indent=2))
    plot_losses(report, out / "loss.png")
    return metrics


def plot_losses(report: Mapping[str, Mapping[str, Any]], path: Path) -> None:
    """loss.png: each net's training (solid) and validation (dashed) loss per epoch, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, (name, r) in enumerate(report.items()):
        epochs = np.arange(1, len(r["train_loss"]) + 1)
        ax.semilogy(epochs, np.maximum(r["train_loss"], 1e-12), color=f"C{i}", marker=".", label=f"{name} train")
        ax.semilogy(epochs, np.maximum(r["validation_loss"], 1e-12), color=f"C{i}", marker=".", ls="--",
                    label=f"{name} val")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (m$^2$)")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------- tuning


PAPER_BUDGET = {"trials": 50, "folds": 5, "epochs": 30, "subsample": None}  # 003 gives no trial count


def suggest(trial: Any) -> dict[str, Any]:
    """The search space of one trial: Adam lr (log 1e-4..1e-2), batch, dropout, weight decay."""
    return {"lr": trial.suggest_float("lr", 1e-4, 1e-2, log=True),
            "batch": trial.suggest_categorical("batch", [32, 64]),
            "dropout": trial.suggest_float("dropout", 0.0, 0.5),
            "weight_decay": trial.suggest_float("weight_decay", 1e-6, 1e-3, log=True)}


def tune(samples: PlySamples, out: str | Path, variant: str, trials: int = 4, folds: int = 5, epochs: int = 3,
         seed: int = 0, storage: str | None = None, subsample: int | None = 1000, cfg: PlyTrainConfig | None = None,
         progress: bool = True) -> dict[str, Any]:
    """Optuna search (003 III-C) of ``HYPER`` for ``variant``; return the best trial's values.

    Objective: the mean over a ``folds``-fold GroupKFold (by ``samples.groups()``) of the best
    validation loss in ``epochs`` epochs, on the ensemble's training positions (``cfg``'s test
    positions never enter), of which a ``seed``-ed ``subsample`` (None: all). The study,
    ``ply-<variant>`` in ``storage`` (default ``sqlite:///<out>/optuna.db``), is loaded when it exists:
    only the trials missing to ``trials`` completed ones run (one left running by a killed process is
    marked failed and run again). The k-th completed trial samples with TPESampler(seed=seed + k), so
    a resumed study draws what an uninterrupted one would (one sampler for all would redraw the first
    trials' values). A study of other data, another test split or another budget is a BadInput.
    Every trial is written to ``<out>/optuna_<variant>.json``. The caller's global torch generator
    is left as it was."""
    import optuna
    from sklearn.model_selection import GroupKFold

    check_number("trials", trials, integer=True, at_least=1)
    check_number("folds", folds, integer=True, at_least=2)
    check_number("epochs", epochs, integer=True, at_least=1)
    check_number("seed", seed, integer=True, at_least=0)
    if subsample is not None:
        check_number("subsample", subsample, integer=True, at_least=1)
    if variant not in VARIANTS:
        raise BadInput(f"unknown ply CNN variant {variant!r}; known {sorted(VARIANTS)}")
    cfg, out = cfg or PlyTrainConfig(), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rest, _ = split_positions(samples, cfg.test_fraction, cfg.seed)
    if subsample is not None and subsample < len(rest):
        rest = np.sort(np.random.default_rng([seed, 2]).choice(rest, subsample, replace=False))
    groups = samples.groups()[rest]
    if len(np.unique(groups)) < folds:
        raise BadInput(f"{len(np.unique(groups))} (placement, position) groups cannot make {folds} folds")
    splits = list(GroupKFold(n_splits=folds).split(rest, groups=groups))
    data = _Data.of(samples, rest)

    def objective(trial: Any) -> float:
        member = _members(replace(cfg, epochs=epochs), [variant], False, {variant: suggest(trial)})[0]
        losses = []
        for k, (train, val) in enumerate(splits):
            run = _Run.start(member, samples.size, member_seed(seed, f"{variant}-fold{k}"))
            run.fit(data, rest[train], rest[val], member, cfg)
            losses.append(run.best_loss)
        trial.set_user_attr("fold_losses", losses)
        return float(np.mean(losses))

    study_name = f"ply-{variant}"
    study = optuna.create_study(study_name=study_name, storage=storage or f"sqlite:///{out}/optuna.db",
                                direction="minimize", load_if_exists=True)
    setup = {"data": fingerprint(samples), "test_fraction": cfg.test_fraction, "split_seed": cfg.seed, "seed": seed,
             "folds": folds, "epochs": epochs, "subsample": subsample}
    if study.user_attrs.get("setup", setup) != setup:  # its trials saw other data or another test split
        raise BadInput(f"{out}/optuna.db holds a study {study_name!r} of other data or settings "
                       f"({study.user_attrs['setup']}); tune into a new folder")
    study.set_user_attr("setup", setup)
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        study.tell(t.number, state=optuna.trial.TrialState.FAIL)
    with reproducible(), tqdm(total=trials, desc=f"tune ply {variant}", unit="trial", disable=not progress) as bar:
        while (done := len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))) < trials:
            bar.n = done
            study.sampler = optuna.samplers.TPESampler(seed=seed + done)  # the k-th completed trial's
            study.optimize(objective, n_trials=1)
        bar.n = done
        bar.refresh()
    best = study.best_trial
    record = {"study": study_name, "variant": variant, "seed": seed, "samples": len(rest),
              "budget": {"trials": trials, "folds": folds, "epochs": epochs, "subsample": subsample},
              "trials": [{"number": t.number, "state": t.state.name, "params": t.params, "value": t.value,
                          "fold_losses": t.user_attrs.get("fold_losses"),
                          "duration_s": t.duration.total_seconds() if t.duration else None} for t in study.trials],
              "best": {"number": best.number, "params": best.params, "value": best.value}}
    with atomic_path(out / f"optuna_{variant}.json") as tmp:
        tmp.write_text(json.dumps(record, indent=2))
    return dict(best.params)
