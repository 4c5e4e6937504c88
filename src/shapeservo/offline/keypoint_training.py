"""Training of the self-supervised keypoint network (001 IV-A, V-C) on a recorded keypoint dataset.

001 V-C: Adadelta at lr 0.1, batches of 16 clouds, gradient norm clipped at 1.0, normalised
clouds, L_all = 0.1 L_geo + 10 L_sim + 1 L_far (eq. 13), K = 16 keypoints. A batch here holds
``groups`` groups of ``frames`` clouds, each group from one sequence (the T frames of eq. 12's
geodesic loss; 4 x 4 = 16 clouds). The order of the batches of epoch e is drawn from the seed and
e alone, so an interrupted run resumed from its last checkpoint goes on exactly as the
uninterrupted one would; so does a finished run resumed with more epochs.

Normalisation: every cloud is shifted by one centre and divided by one scale, the training
clouds' mean point and their largest distance from it (so the clouds fill [-1, 1]^3 and a
keypoint's position keeps its meaning across frames; a per-cloud normalisation would move every
keypoint whenever the object's extent changes). The same centre and scale go with the weights.

After training, the a keypoints the servo uses are chosen (001 footnote 3): among the K keypoints
of the desired shapes (the static clouds), those inside the task's region of interest, spread by
farthest-point sampling over their mean positions. 001 chooses by hand; the choice is stored with
the weights and may be overridden by the feature's ``keypoint_ids``.

Files in the output folder: ``checkpoint.pt`` (weights, optimiser, history; rewritten atomically
after every epoch), ``keypoints.pt`` (the trained detector: weights, network config,
normalisation, chosen keypoints), ``metrics.json`` (per-epoch losses and wall time) and
``loss.png``. Every file is read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from shapeservo.errors import BadInput, CorruptFile
from shapeservo.features.keypoint_net import KeypointNet, KeypointNetConfig, LossWeights, level_tensors, total_loss
from shapeservo.features.keypoint_weights import (
    FORMAT,
    FORMAT_VERSION,
    Normalisation,
    load_checkpoint,
    normalisation_of,
)
from shapeservo.features.point_hierarchy import Level, farthest_point_sample, hierarchy
from shapeservo.offline.files import atomic_path, write_torch_file
from shapeservo.offline.keypoint_dataset import KeypointDataset
from shapeservo.offline.reproducible import reproducible
from shapeservo.types import check_number

CHECKPOINT = "checkpoint.pt"
DETECTOR = "keypoints.pt"


@dataclass(frozen=True)
class KeypointTrainConfig:
    """epochs; a batch of ``groups`` x ``frames`` clouds; Adadelta ``lr``; gradient norm clipped at
    ``clip``; the loss weights of eq. 13; ``selected``: the a keypoints chosen for the servo;
    ``seed``: the initial weights and the batch order."""

    net: KeypointNetConfig = field(default_factory=KeypointNetConfig)
    epochs: int = 30
    groups: int = 4
    frames: int = 4
    lr: float = 0.1
    clip: float = 1.0
    lambda_sim: float = 10.0
    lambda_far: float = 1.0
    lambda_geo: float = 0.1
    selected: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        check_number("epochs", self.epochs, integer=True, at_least=1)
        check_number("groups", self.groups, integer=True, at_least=1)
        check_number("frames", self.frames, integer=True, at_least=1)
        check_number("lr", self.lr, above=0)
        check_number("clip", self.clip, above=0)
        for name in ("lambda_sim", "lambda_far", "lambda_geo"):
            check_number(name, getattr(self, name), at_least=0)
        check_number("selected", self.selected, integer=True, at_least=1, at_most=self.net.num_keypoints)
        check_number("seed", self.seed, integer=True, at_least=0)


@dataclass
class _Cloud:
    """One training cloud, ready for the network (normalised units)."""

    points: torch.Tensor  # (N, 3)
    levels: tuple[Level, ...]
    spread: torch.Tensor  # (K, 3) its farthest-point samples (L_far's targets)
    assignment: torch.Tensor  # (N,) nearest anchor
    distances: torch.Tensor  # (M, M) geodesics between anchors


def prepare_clouds(data: KeypointDataset, norm: Normalisation, cfg: KeypointNetConfig,
                   progress: bool = True) -> list[list[_Cloud]]:
    """Every cloud of ``data`` normalised, with its sampling indices, spread targets and geodesics,
    grouped by sequence (computed once: the clouds repeat every epoch)."""
    out: list[list[_Cloud]] = []
    with tqdm(total=data.num_clouds, desc="prepare clouds", unit="cloud", disable=not progress) as bar:
        for seq in data.sequences:
            clouds = []
            for points, geo in zip(seq.points, seq.geodesics):
                if len(points) != len(data.sequences[0].points[0]):
                    raise BadInput(f"{data.path}: sequence {seq.index} holds clouds of {len(points)} points, the "
                                   f"first one {len(data.sequences[0].points[0])}; train on clouds of one size")
                x = norm.apply(points)
                spread = x[farthest_point_sample(x, cfg.num_keypoints)]
                clouds.append(_Cloud(
                    points=torch.as_tensor(x, dtype=torch.float32),
                    levels=hierarchy(x, cfg.counts, cfg.radii, cfg.neighbours),
                    spread=torch.as_tensor(spread, dtype=torch.float32),
                    assignment=torch.tensor(geo.assignment, dtype=torch.int64),
                    distances=torch.tensor(geo.distances / norm.scale, dtype=torch.float32)))
                bar.update(1)
            out.append(clouds)
    return out


def epoch_batches(sizes: Sequence[int], groups: int, frames: int, seed: int, epoch: int) -> list[list[list[int]]]:
    """The batches of epoch ``epoch``: lists of ``groups`` groups, each a (sequence, frame, ...) list
    of ``frames`` frames of one sequence. Every frame appears once per epoch (a sequence's last
    group filled with frames drawn again); order from (seed, epoch) alone."""
    rng = np.random.default_rng([seed, epoch])
    chunks: list[list[int]] = []
    for s, size in enumerate(sizes):
        order = rng.permutation(size)
        fill = (-size) % frames
        if fill:
            order = np.concatenate([order, rng.choice(size, fill, replace=size < fill)])
        chunks += [[s, *order[i:i + frames].tolist()] for i in range(0, len(order), frames)]
    chunks = [chunks[i] for i in rng.permutation(len(chunks))]
    return [chunks[i:i + groups] for i in range(0, len(chunks), groups)]


def batch_loss(net: KeypointNet, clouds: list[list[_Cloud]], batch: list[list[int]],
               cfg: KeypointTrainConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """L_all of eq. 13 on one batch (``keypoint_net.total_loss``) and its parts: loss, sim, far, geo."""
    items = [clouds[g[0]][f] for g in batch for f in g[1:]]
    s, t = len(batch), cfg.frames
    points = torch.stack([c.points for c in items])
    out = net(points, level_tensors([c.levels for c in items]))
    distances = torch.stack([c.distances for c in items])
    total, parts = total_loss(out, points, torch.stack([c.spread for c in items]),
                              torch.stack([c.assignment for c in items]).reshape(s, t, -1),
                              distances.reshape(s, t, *distances.shape[1:]),
                              LossWeights(sim=cfg.lambda_sim, far=cfg.lambda_far, geo=cfg.lambda_geo))
    return total, {"loss": parts["total"], "sim": parts["sim"], "far": parts["far"], "geo": parts["geo"]}


def _dataset_id(data: KeypointDataset) -> dict[str, Any]:
    return {"task": data.task, "seed": data.manifest.get("seed"), "clouds": data.num_clouds}


def train(data: KeypointDataset, out: str | Path, cfg: KeypointTrainConfig | None = None, resume: bool = False,
          progress: bool = True, stop_after: int | None = None) -> dict[str, Any]:
    """Train on ``data`` into folder ``out`` (see the module's docstring) and return the metrics.
    ``resume``: go on from ``out``'s checkpoint (CorruptFile when it is damaged or foreign,
    BadInput when it was trained with other settings or data, ``check_resumable``); ``cfg.epochs``
    may grow between calls. ``stop_after``: end after this many epochs of this call (a checkpoint
    is written; a later ``resume`` goes on).

    torch's deterministic algorithms are on meanwhile: the heatmap's gather of edge weights
    accumulates its gradient by an indexed sum whose order, on several threads, changes the last
    bits from run to run otherwise (and the same seed must give the same weights). The caller's
    global torch generator is left as it was."""
    with reproducible():
        return _train(data, Path(out), cfg or KeypointTrainConfig(), resume, progress, stop_after)


def _train(data: KeypointDataset, out: Path, cfg: KeypointTrainConfig, resume: bool, progress: bool,
           stop_after: int | None) -> dict[str, Any]:
    torch.manual_seed(cfg.seed)
    net = KeypointNet(cfg.net)
    optimiser = torch.optim.Adadelta(net.parameters(), lr=cfg.lr)
    history: dict[str, list[float]] = {"loss": [], "sim": [], "far": [], "geo": [], "wall_s": []}
    settings = {"train": _plain(asdict(cfg)), "dataset": _dataset_id(data)}
    num_points = len(data.sequences[0].points[0])
    start = 0
    if resume:
        state = load_checkpoint(out / CHECKPOINT)
        check_resumable(state, settings, out / CHECKPOINT)
        try:
            net.load_state_dict(state["model"])
            optimiser.load_state_dict(state["optimizer"])
            history = {k: list(state["history"][k]) for k in history}
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise CorruptFile(f"{out / CHECKPOINT}: not a valid keypoint checkpoint ({type(exc).__name__}: "
                              f"{exc})") from exc
        norm = normalisation_of(state, out / CHECKPOINT)
        start = _epoch(state, out / CHECKPOINT) + 1
        if start < cfg.epochs:  # a finished run trained further: its detector is not this run's until it ends
            (out / DETECTOR).unlink(missing_ok=True)
    else:
        norm = Normalisation.of([p for s in data.sequences for p in s.points])
    clouds = prepare_clouds(data, norm, cfg.net, progress)
    sizes = [len(c) for c in clouds]
    end = cfg.epochs if stop_after is None else min(cfg.epochs, start + stop_after)
    for epoch in tqdm(range(start, end), desc="train keypoints", unit="epoch", disable=not progress,
                      initial=start, total=cfg.epochs):
        t0 = time.perf_counter()
        net.train()
        parts: list[dict[str, float]] = []
        for batch in epoch_batches(sizes, cfg.groups, cfg.frames, cfg.seed, epoch):
            optimiser.zero_grad()
            loss, values = batch_loss(net, clouds, batch, cfg)
            if not torch.isfinite(loss):
                raise BadInput(f"keypoint training diverged at epoch {epoch} (loss {float(loss)}); lower lr")
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.clip)
            optimiser.step()
            parts.append(values)
        for k in ("loss", "sim", "far", "geo"):
            history[k].append(float(np.mean([p[k] for p in parts])))
        history["wall_s"].append(time.perf_counter() - t0)
        _save(out / CHECKPOINT, {"epoch": epoch, "model": net.state_dict(), "optimizer": optimiser.state_dict(),
                                 "history": history, "settings": settings, "net": asdict(cfg.net),
                                 "normalisation": asdict(norm), "num_points": num_points})
    metrics = {"task": data.task, "epochs_done": len(history["loss"]), "epochs": cfg.epochs,
               "wall_time_s": float(sum(history["wall_s"])), **history, "settings": settings}
    if len(history["loss"]) == cfg.epochs:
        selected = choose_keypoints(net, clouds, data, norm, cfg.selected)
        _save(out / DETECTOR, {"model": net.state_dict(), "net": asdict(cfg.net), "normalisation": asdict(norm),
                               "num_points": num_points, "selected": selected, "task": data.task,
                               "settings": settings})
        metrics["selected"] = selected
    with atomic_path(out / "metrics.json") as tmp:
        tmp.write_text(json.dumps(metrics, indent=2))
    plot_losses(history, out / "loss.png")
    return metrics


def check_resumable(state: dict[str, Any], settings: dict[str, Any], path: Path) -> None:
    """BadInput unless checkpoint ``state`` (file ``path``) was trained with ``settings`` but for
    its epochs, which may grow (as ``train ply``'s: the run goes on as an uninterrupted one would)
    but not shrink (a killed run resumed with fewer would finish early as if whole), and has done
    no more epochs than they are now; the message names the settings that differ."""
    changed = differences(state.get("settings"), settings)
    epochs_then, epochs_now = changed.pop("train.epochs", (settings["train"]["epochs"],) * 2)
    if changed:
        named = "; ".join(f"{k} {old!r}, now {new!r}" for k, (old, new) in changed.items())
        raise BadInput(f"{path}: trained with other settings or data ({named}); train into a new folder")
    if not (isinstance(epochs_then, int) and epochs_now >= epochs_then):
        raise BadInput(f"{path}: a run of epochs = {epochs_then!r}, resumed with epochs = {epochs_now}; resume with "
                       f"epochs >= {epochs_then!r} (more goes on further) or train into a new folder")
    done, epochs = _epoch(state, path) + 1, settings["train"]["epochs"]
    if done > epochs:
        raise BadInput(f"{path}: {done} epochs done, more than epochs = {epochs}; resume with epochs >= {done} or "
                       "train into a new folder")


def differences(old: Any, new: Any, key: str = "") -> dict[str, tuple[Any, Any]]:
    """dotted key -> (old, new) for every value that differs between nested dicts ``old`` and
    ``new`` below ``key`` (a key one of them lacks: None there)."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return {} if old == new else {key or "settings": (old, new)}
    found: dict[str, tuple[Any, Any]] = {}
    for k in sorted(old.keys() | new.keys(), key=str):
        found.update(differences(old.get(k), new.get(k), f"{key}.{k}" if key else str(k)))
    return found


def _epoch(state: dict[str, Any], path: Path) -> int:
    """The last epoch checkpoint ``state`` has done; CorruptFile naming ``path`` when it has none."""
    try:
        return int(state["epoch"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CorruptFile(f"{path}: no valid epoch ({type(exc).__name__}: {exc})") from exc


def _plain(value: Any) -> Any:
    """Tuples as lists, as a checkpoint gives them back."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _save(path: Path, state: dict[str, Any]) -> None:
    write_torch_file(path, FORMAT, FORMAT_VERSION, state)


@torch.no_grad()
def detect(net: KeypointNet, clouds: Sequence[_Cloud]) -> np.ndarray:
    """(C, K, 3) the keypoints of ``clouds`` (normalised units), in eval mode."""
    net.eval()
    found = [net(c.points[None], level_tensors([c.levels])).keypoints[0].numpy() for c in clouds]
    return np.asarray(found, dtype=np.float64)


def choose_keypoints(net: KeypointNet, clouds: list[list[_Cloud]], data: KeypointDataset, norm: Normalisation,
                     count: int) -> list[int]:
    """The ``count`` keypoint ids for the servo (001 footnote 3): mean positions over the static
    clouds (the desired shapes; all clouds when none is static), those inside the ROI (all when
    fewer than ``count`` are), spread by farthest-point sampling."""
    chosen = [c for seq, cs in zip(data.sequences, clouds) for c, st in zip(cs, seq.static) if st] \
        or [c for cs in clouds for c in cs]
    mean = norm.undo(detect(net, chosen).mean(axis=0))
    ids = np.arange(len(mean))
    if data.roi is not None:
        lo, hi = np.asarray(data.roi[0]), np.asarray(data.roi[1])
        inside = ids[np.all((mean >= lo) & (mean <= hi), axis=1)]
        ids = inside if len(inside) >= count else ids
    return sorted(int(ids[i]) for i in farthest_point_sample(mean[ids], count))


def plot_losses(history: dict[str, list[float]], path: Path) -> None:
    """loss.png: L_all and its weighted parts per epoch, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    epochs = np.arange(1, len(history["loss"]) + 1)
    for key, label in (("loss", "L_all"), ("sim", "L_sim"), ("far", "L_far"), ("geo", "L_geo")):
        if history[key]:
            ax.semilogy(epochs, np.maximum(history[key], 1e-12), label=label, marker="." if key == "loss" else None)
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (normalised units)")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)

