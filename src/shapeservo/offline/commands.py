"""Click commands of the offline datasets and trainings: ``shapeservo dataset collect``, ``shapeservo
dataset keypoints``, ``shapeservo train keypoints``, ``shapeservo eval-models`` and ``shapeservo
eval-keypoints`` (the CLI adds them with ``cli.add_command``). The work is imported when a command runs, so the
``shapeservo`` command starts without h5py, mujoco or torch."""

from __future__ import annotations

import json
from pathlib import Path

import click

from shapeservo.errors import BadInput
from shapeservo.extras import require
from shapeservo.registry import real_task


def simulated_only(task: str, command: str) -> None:
    """A usage error when ``task`` runs on real devices, which only ``shapeservo run`` drives (it asks
    before the first motion); ``command`` names the command that refuses it."""
    if real_task(task):
        raise click.UsageError(f"{task} runs on real devices: one episode at a time, with shapeservo run "
                               f"(which asks first); {command} runs simulated tasks only")


@click.group()
def dataset() -> None:
    """Offline datasets: feature and gripper velocities (000 VII-B), keypoint clouds (001 V-C)."""


@dataset.command()
@click.argument("task")
@click.option("--frames", default=1000, show_default=True, type=click.IntRange(min=2), help="frames to record")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="the .h5 file to write")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--feature", default=None, help="feature name [default: the task's paper method's]")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="override a config field, e.g. loop.explore_amplitude=0.02 or camera.width=320")
def collect(task: str, frames: int, out: Path, seed: int, feature: str | None, overrides: tuple[str, ...]) -> None:
    """Record FRAMES frames of seeded random gripper motion on TASK into an HDF5 dataset."""
    from shapeservo.offline.dataset import collect as collect_dataset

    simulated_only(task, "dataset collect")
    data = collect_dataset(task, frames, out, seed=seed, overrides=overrides, feature=feature)
    click.echo(f"{out}: {len(data.t)} frames of {data.task} ({data.feature}), {len(data.du)} velocity pairs")


@dataset.command("ply")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="the folder to record into (a rerun there records only what is missing)")
@click.option("--fraction", default=1.0, show_default=True, type=click.FloatRange(min=0, min_open=True, max=1),
              help="the share of each placement's grid displacements to record (seeded)")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1), help="worker processes")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="override a field of ply-comanip-v0's config, e.g. camera.depth_noise=0.003")
def ply(out: Path, fraction: float, workers: int, seed: int, overrides: tuple[str, ...]) -> None:
    """Record 003 III-A's ply dataset: every grid displacement of every hand placement, two images each."""
    from shapeservo.offline.ply_dataset import PlyDatasetConfig, record

    data = record(out, PlyDatasetConfig(fraction=fraction), seed=seed, overrides=overrides, workers=workers)
    click.echo(f"{out}: {len(data)} images of {data.size}x{data.size} over {len(set(data.groups().tolist()))} "
               "displacements")


@click.command("eval-models")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="folder for table.md, results.json and activation_mae.png")
@click.option("--train-fraction", default=0.75, show_default=True, type=float,
              help="the first part of each dataset, in time order, that trains the models")
@click.option("--seed", default=0, show_default=True, type=int)
def eval_models(files: tuple[Path, ...], out: Path, train_fraction: float, seed: int) -> None:
    """Train the DNN and the linear model on each dataset FILE and score them (000 Table I, Fig. 9)."""
    from tqdm import tqdm

    require("eval-models", "torch")  # the DNN it trains
    from shapeservo.offline.dataset import load
    from shapeservo.offline.evaluate import (
        check_files,
        evaluate_models,
        plot_activation_mae,
        result_names,
        table_markdown,
    )
    from shapeservo.offline.files import output_folder, write_text_atomic

    datasets = [(path, load(path)) for path in files]
    check_files(datasets, train_fraction, seed)  # every file is checked before any training
    names = result_names([path for path, _ in datasets], [d.task for _, d in datasets])
    output_folder(out, "eval-models")
    results = {}
    for name, (path, data) in tqdm(list(zip(names, datasets)), desc="eval-models", unit="file"):
        try:
            results[name] = {"file": str(path), **evaluate_models(data, train_fraction, seed)}
        except BadInput as exc:  # a fit the file's values make impossible (all ds zero, an overflow)
            raise BadInput(f"eval-models: {path}: {exc}") from exc
    table = table_markdown(results)
    write_text_atomic(out / "table.md", table)
    write_text_atomic(out / "results.json", json.dumps(results, indent=2))
    plot_activation_mae(results, out / "activation_mae.png")
    click.echo(table)
    click.echo(f"results in {out}")


@dataset.command("keypoints")
@click.argument("task")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="the folder to record into (a killed run resumes there)")
@click.option("--clouds", default=600, show_default=True, type=click.IntRange(min=2), help="clouds in all")
@click.option("--sequences", default=10, show_default=True, type=click.IntRange(min=1),
              help="goals (sequence j runs the task's seed SEED + j)")
@click.option("--static-fraction", default=1 / 3, show_default="1/3", type=click.FloatRange(0, 1),
              help="the share of each sequence's clouds read at rest at its goal")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="override a task config field")
def keypoints_dataset(task: str, out: Path, clouds: int, sequences: int, static_fraction: float, seed: int,
                      overrides: tuple[str, ...]) -> None:
    """Record TASK's point-cloud sequences for the keypoint network (001 V-C: 400 moving, 200 static)."""
    from shapeservo.offline.keypoint_dataset import KeypointDatasetConfig, record

    simulated_only(task, "dataset keypoints")
    cfg = KeypointDatasetConfig(clouds=clouds, sequences=sequences, static_fraction=static_fraction)
    data = record(task, out, cfg, seed=seed, overrides=overrides)
    click.echo(f"{out}: {data.num_clouds} clouds of {data.task} in {len(data.sequences)} sequences")


@click.group()
def train() -> None:
    """Offline training of the learned features (001's keypoint network)."""


@train.command("keypoints")
@click.option("--data", required=True, type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="a folder recorded by shapeservo dataset keypoints")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="folder for checkpoint.pt, keypoints.pt, metrics.json and loss.png")
@click.option("--epochs", default=None, type=click.IntRange(min=1), help="[default: 30]")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--resume", is_flag=True, help="go on from the folder's last checkpoint")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="override a training field, e.g. net.aggregation=max or lambda_geo=0")
def train_keypoints(data: Path, out: Path, epochs: int | None, seed: int, resume: bool,
                    overrides: tuple[str, ...]) -> None:
    """Train the self-supervised keypoint network (001 IV-A) on a recorded keypoint dataset."""
    require("train keypoints", "torch")
    from shapeservo.config import from_dict, parse_overrides
    from shapeservo.offline.keypoint_dataset import load
    from shapeservo.offline.keypoint_training import KeypointTrainConfig
    from shapeservo.offline.keypoint_training import train as run_training

    fields = parse_overrides(overrides) | {"seed": seed} | ({"epochs": epochs} if epochs else {})
    cfg = from_dict(KeypointTrainConfig, fields, path="train")
    metrics = run_training(load(data), out, cfg, resume=resume)
    click.echo(f"{out}: {metrics['epochs_done']} epochs, loss {metrics['loss'][-1]:.4g}, "
               f"{metrics['wall_time_s']:.0f} s")


@train.command("ply")
@click.option("--data", required=True, type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="a folder recorded by shapeservo dataset ply")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="folder for the checkpoints, ensemble.pt, metrics.json, loss.png and the Optuna study")
@click.option("--epochs", default=None, type=click.IntRange(min=1), help="most epochs per net [default: 40]")
@click.option("--resume", is_flag=True, help="go on from the folder's last checkpoints")
@click.option("--tune/--no-tune", "tune_nets", default=True, show_default=True,
              help="search each net's lr, batch, dropout and weight decay with Optuna first (003 III-C); a "
                   "killed search resumes from OUT/optuna.db")
@click.option("--trials", default=None, type=click.IntRange(min=1),
              help="Optuna trials per net [default: 4, or 50 with --paper-budget]")
@click.option("--paper-budget", is_flag=True,
              help="tune on all training positions, 30 epochs per fold, 50 trials (days on a CPU) instead of "
                   "3 epochs on 1000 samples")
@click.option("--reference", is_flag=True,
              help="also train the paper code's net as a reference row (minutes per epoch on a CPU)")
@click.option("--members", default="a,b,c", show_default=True,
              help="the ensemble's variants (comma-separated, of a, b, c)")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="override a training field, e.g. patience=5 or reference_epochs=10")
def train_ply(data: Path, out: Path, epochs: int | None, resume: bool, tune_nets: bool, trials: int | None,
              paper_budget: bool, reference: bool, members: str, seed: int, overrides: tuple[str, ...]) -> None:
    """Train 003 III-C's ensemble of three depth CNNs (ply displacement) on a recorded ply dataset and
    score it on held-out grid positions."""
    require("train ply", "torch", *(("optuna", "sklearn") if tune_nets else ()))  # the search: Optuna, GroupKFold
    from shapeservo.config import from_dict, parse_overrides
    from shapeservo.offline.ply_dataset import load
    from shapeservo.offline.ply_training import PAPER_BUDGET, PlyTrainConfig, check_members, train_ensemble, tune

    fields = parse_overrides(overrides) | {"seed": seed} | ({"epochs": epochs} if epochs else {})
    cfg = from_dict(PlyTrainConfig, fields, path="train")
    names = tuple(m.strip() for m in members.split(",") if m.strip())
    check_members(names)  # before any net is tuned
    samples = load(data)
    budget = (dict(PAPER_BUDGET) if paper_budget else {}) | ({"trials": trials} if trials else {})
    params = {m: tune(samples, out, m, seed=seed, cfg=cfg, **budget) for m in names} if tune_nets else {}
    metrics = train_ensemble(samples, out, cfg, resume=resume, members=names, reference=reference, params=params)
    test = metrics["test"]
    rows = [f"{name} {100 * test[name]['mean_error_m']:.2f} cm" for name in (*names, "ensemble", "reference")
            if name in test]
    click.echo(f"{out}: mean displacement error on {test['positions']} held-out positions: {', '.join(rows)}")


@click.command("eval-keypoints")
@click.option("--weights", required=True, type=click.Path(dir_okay=False, exists=True, path_type=Path),
              help="a trained detector (keypoints.pt)")
@click.option("--data", required=True, type=click.Path(file_okay=False, exists=True, path_type=Path),
              help="held-out sequences (shapeservo dataset keypoints with another seed)")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="folder for results.json and keypoints.png")
def eval_keypoints(weights: Path, data: Path, out: Path) -> None:
    """Score a keypoint detector against the simulator's ground truth: drift on the material,
    reconstruction Chamfer, inference time (001 V-C; the paper shows only pictures)."""
    require("eval-keypoints", "torch")
    from shapeservo.offline.files import output_folder, write_text_atomic
    from shapeservo.offline.keypoint_dataset import load
    from shapeservo.offline.keypoint_eval import detector_for, evaluate, plot_sequence

    dataset = load(data)
    detector = detector_for(weights, dataset)  # the inputs first, then --out: nothing made for refused inputs
    output_folder(out, "eval-keypoints --out")  # before the evaluation, whose results it would lose
    results = evaluate(detector, dataset)
    write_text_atomic(out / "results.json", json.dumps(results, indent=2))
    plot_sequence(detector, dataset, out / "keypoints.png")
    click.echo(f"drift {100 * results['drift_m']:.2f} cm (chosen {100 * results['drift_selected_m']:.2f} cm), "
               f"reconstruction {1000 * results['chamfer_m']:.1f} mm, {results['inference_ms']:.1f} ms per cloud")
    click.echo(f"results in {out}")
