"""The offline model comparison of paper 000 VII-B: Table I (DNN vs linear model) and Fig. 9 (the
DNN's linear vs ReLU activations) on an offline dataset.

Split in time order: the first ``train_fraction`` of the (ds, du) pairs train, the rest test (000:
75 % / 25 %); a random split would test on pairs interleaved with, so nearly the same as, training
pairs. Each model is fitted once on the training pairs (``fit`` on their ExplorationBatch; the
linear model's window holds all of them) and predicts du for every test ds, from the test pair's
s and q. Scores (000: "the two dimensional control velocity (along x and z axis)"): the absolute
error of the predicted velocity along x and z, of both grippers pooled (every command component
whose label ends in _x or _z), its mean (MAE) and its population standard deviation (ddof = 0)
over those components of every test pair, in m/s. A third row predicts no motion at all (du = 0:
its MAE is the mean |du| of the test pairs), the reference a model must beat to have learned
anything.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shapeservo.errors import BadInput
from shapeservo.models import DeformationModel
from shapeservo.models.dnn import DnnConfig, DnnInverseModel
from shapeservo.models.lm import LinearInverseConfig, LinearInverseModel
from shapeservo.offline.dataset import OfflineDataset
from shapeservo.offline.files import atomic_path
from shapeservo.types import ExplorationBatch, check_number

AXES = ("x", "z")
MIN_PAIRS = 10  # each side of the split needs this many pairs: a mean and std of fewer are no table row
MAX_SEED = 2**63 - 1  # the networks' seeds (torch's generator takes 64-bit seeds)
ACTIVATION_LABELS = {"linear": "linear", "relu": "ReLU"}


def velocity_columns(labels: tuple[str, ...], axes: tuple[str, ...] = AXES) -> np.ndarray:
    """Indices (k,) of the command components along ``axes``: labels "<name>_<axis>" or "<axis>"."""
    columns = [i for i, label in enumerate(labels) if label.rsplit("_", 1)[-1] in axes]
    if not columns:
        raise BadInput(f"evaluate: no command component along {axes} among {labels}")
    return np.array(columns)


def result_names(paths: list[Path], tasks: list[str]) -> list[str]:
    """One table row name per dataset file: its task, or "task (file name)" where several files hold
    that task, or "task (path)" where their names clash too. BadInput when a file comes twice."""
    resolved = [Path(p).resolve() for p in paths]
    twice = sorted({str(p) for p in resolved if resolved.count(p) > 1})
    if twice:
        raise BadInput(f"eval-models: the same dataset given more than once: {', '.join(twice)}")
    names = [task if tasks.count(task) == 1 else f"{task} ({Path(p).name})" for p, task in zip(paths, tasks)]
    return [name if names.count(name) == 1 else f"{task} ({p})" for name, p, task in zip(names, resolved, tasks)]


def check_split(dataset: OfflineDataset, train_fraction: float, seed: int) -> tuple[int, np.ndarray]:
    """(n_train, columns): how many of ``dataset``'s first pairs train, and the command components
    along x and z that are scored. BadInput when ``dataset`` is no OfflineDataset, ``train_fraction``
    or ``seed`` is out of range, the split leaves fewer than MIN_PAIRS pairs to train or to test,
    the feature was fitted on frames of the test pairs (its PCA would have seen them), or no
    component is along x or z."""
    if not isinstance(dataset, OfflineDataset):
        raise BadInput(f"evaluate: needs an OfflineDataset, got {type(dataset).__name__}")
    check_number("train_fraction", train_fraction, above=0, at_most=1)
    check_number("seed", seed, integer=True, at_least=0, at_most=MAX_SEED)
    pairs = len(dataset.du)
    n_train = int(np.floor(train_fraction * pairs))
    if not (n_train >= MIN_PAIRS and pairs - n_train >= MIN_PAIRS):
        raise BadInput(f"evaluate: train_fraction {train_fraction} of {pairs} pairs leaves {n_train} to train and "
                       f"{pairs - n_train} to test; each needs at least {MIN_PAIRS}")
    if dataset.fit_frames - 1 > n_train:  # pair k holds frames k and k + 1: training frames are 0..n_train
        raise BadInput(f"evaluate: the feature was fitted on the first {dataset.fit_frames} frames, but the test pairs "
                       f"start at frame {n_train}: the fit would have seen test frames; train on more "
                       f"(train_fraction >= {math.ceil(100 * (dataset.fit_frames - 1) / pairs) / 100:g}) or record "
                       "more frames")
    return n_train, velocity_columns(dataset.command_labels)


def check_files(datasets: list[tuple[Path, OfflineDataset]], train_fraction: float, seed: int) -> None:
    """``check_split`` of every (file, dataset) before any is trained on; BadInput naming the file."""
    for path, dataset in datasets:
        try:
            check_split(dataset, train_fraction, seed)
        except BadInput as exc:
            raise BadInput(f"evaluate: {path}: {str(exc).removeprefix('evaluate: ')}") from exc


def evaluate_models(dataset: OfflineDataset, train_fraction: float = 0.75, seed: int = 0) -> dict[str, Any]:
    """Train DNN (linear activations, 000's choice), LM and a ReLU DNN on the first
    ``train_fraction`` of the pairs, score them on the rest; ``seed``: the networks' weights and
    minibatches. Returns a JSON-ready dict: task, feature, seed, train_fraction, split, n_train,
    n_test, components, unit, models {"DNN", "LM", "zero" (du = 0)} -> {"mae", "std"}, activation_mae
    {"linear", "relu"}. BadInput as ``check_split``."""
    n_train, columns = check_split(dataset, train_fraction, seed)
    pairs = len(dataset.du)
    train = ExplorationBatch.from_differences(dataset.ds[:n_train], dataset.du[:n_train])
    models: dict[str, DeformationModel] = {
        "DNN": DnnInverseModel(DnnConfig(activation="linear", seed=seed)),
        "LM": LinearInverseModel(LinearInverseConfig(window=max(2, n_train))),
        "DNN-relu": DnnInverseModel(DnnConfig(activation="relu", seed=seed)),
    }
    scores = {}
    for name, model in models.items():
        model.fit(train)
        error = np.abs(_predict(model, dataset, n_train) - dataset.du[n_train:])[:, columns]
        scores[name] = _score(error)
    scores["zero"] = _score(np.abs(dataset.du[n_train:])[:, columns])
    return {
        "task": dataset.task, "feature": dataset.feature, "seed": seed, "train_fraction": train_fraction,
        "split": f"time order: pairs 0-{n_train - 1} train, {n_train}-{pairs - 1} test",
        "n_train": n_train, "n_test": pairs - n_train,
        "components": [dataset.command_labels[i] for i in columns], "unit": "m/s",
        "models": {"DNN": scores["DNN"], "LM": scores["LM"], "zero": scores["zero"]},
        "activation_mae": {"linear": scores["DNN"]["mae"], "relu": scores["DNN-relu"]["mae"]},
    }


def _score(error: np.ndarray) -> dict[str, float]:
    """MAE and population std (ddof = 0) of the absolute errors ``error`` (k, c), all pooled."""
    return {"mae": float(error.mean()), "std": float(error.std())}


def _predict(model: DeformationModel, dataset: OfflineDataset, start: int) -> np.ndarray:
    """du (k, n) the model commands for each test pair's ds, from its s and q (pairs ``start``..)."""
    rows = range(start, len(dataset.du))
    return np.array([model.command(dataset.s[k], dataset.q[k], dataset.ds[k]) for k in rows])


def table_markdown(results: dict[str, dict[str, Any]]) -> str:
    """Table I (rows "<name>-DNN", "<name>-LM" and the reference "<name>-zero (du = 0)"; MAE and Std
    in m/s) and the Fig. 9 table (MAE per activation) for ``results``: name (a task, say) ->
    ``evaluate_models``'s dict."""
    fractions = sorted({r["train_fraction"] for r in results.values()})
    split = " / ".join(f"{100 * f:g} %" for f in fractions)
    lines = ["| Model | Mean Absolute Error (m/s) | Standard Deviation (m/s) |", "|---|---|---|"]
    for name, r in results.items():
        for model, label in (("DNN", "DNN"), ("LM", "LM"), ("zero", "zero (du = 0)")):
            lines.append(f"| {name}-{label} | {r['models'][model]['mae']:.3g} | {r['models'][model]['std']:.3g} |")
    lines += ["", f"Absolute error of the predicted gripper velocity along x and z (both grippers pooled) on the "
                  f"pairs after the first {split} of each dataset in time order, which train the models: its mean and "
                  "its population std. zero predicts no motion (its MAE is the mean |du|): a model must beat it "
                  "to have learned anything.", "",
              "| Dataset | MAE, linear activations (m/s) | MAE, ReLU activations (m/s) |", "|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['activation_mae']['linear']:.3g} | {r['activation_mae']['relu']:.3g} |")
    return "\n".join(lines) + "\n"


def plot_activation_mae(results: dict[str, dict[str, Any]], path: str | Path) -> Path:
    """A bar chart like 000 Fig. 9: the DNN's MAE (m/s) with linear and with ReLU activations, per
    dataset; written to ``path`` (PNG)."""
    path = Path(path)
    names = list(results)
    fig = Figure(figsize=(max(5.0, 1.6 * len(names) + 2), 4.0))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    x = np.arange(len(names))
    width = 0.38
    for i, (key, label) in enumerate(ACTIVATION_LABELS.items()):
        ax.bar(x + (i - 0.5) * width, [results[n]["activation_mae"][key] for n in names], width, label=label)
    ax.set_xticks(x, names, rotation=20, ha="right")
    ax.set_ylabel("MAE (m/s)")
    ax.set_title("DNN: linear vs ReLU activations")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path
