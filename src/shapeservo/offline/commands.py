"""Click commands of the offline datasets: ``shapeservo dataset collect`` and ``shapeservo eval-models``
(the CLI adds them with ``cli.add_command``). The work is imported when a command runs, so the
``shapeservo`` command starts without h5py, mujoco or torch."""

from __future__ import annotations

import json
from pathlib import Path

import click


@click.group()
def dataset() -> None:
    """Offline datasets of feature and gripper velocities (paper 000 VII-B)."""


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

    data = collect_dataset(task, frames, out, seed=seed, overrides=overrides, feature=feature)
    click.echo(f"{out}: {len(data.t)} frames of {data.task} ({data.feature}), {len(data.du)} velocity pairs")


@click.command("eval-models")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="folder for table.md, results.json and activation_mae.png")
@click.option("--train-fraction", default=0.75, show_default=True, type=float,
              help="the first part of each dataset, in time order, that trains the models")
@click.option("--seed", default=0, show_default=True, type=int)
def eval_models(files: tuple[Path, ...], out: Path, train_fraction: float, seed: int) -> None:
    """Train the DNN and the linear model on each dataset FILE and score them (000 Table I, Fig. 9)."""
    from shapeservo.offline.dataset import load
    from shapeservo.offline.evaluate import evaluate_models, plot_activation_mae, table_markdown

    datasets = [(path, load(path)) for path in files]  # every file is checked before any training
    tasks = [d.task for _, d in datasets]
    results = {}
    for path, data in datasets:
        name = data.task if tasks.count(data.task) == 1 else f"{data.task} ({path.name})"
        name = f"{data.task} ({path})" if name in results else name
        results[name] = {"file": str(path), **evaluate_models(data, train_fraction, seed)}
    out.mkdir(parents=True, exist_ok=True)
    table = table_markdown(results)
    (out / "table.md").write_text(table)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    plot_activation_mae(results, out / "activation_mae.png")
    click.echo(table)
    click.echo(f"results in {out}")
