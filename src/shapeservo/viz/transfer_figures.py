"""Figures like 002's Figs. 2-6 and 7-11: the taught initial shape, the taught shape with its
force(s), the rigid and the non-rigid registration onto the desired shape, and desired against
achieved; each panel a view from above (x, y in mm), the clouds as points, a force as an arrow."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shapeservo.types import Force

ARROW_MM_PER_N = 5.0  # a force's arrow: this many mm per newton


def _cloud(ax: Axes, points: np.ndarray, colour: str, label: str) -> None:
    ax.scatter(points[:, 0] * 1e3, points[:, 1] * 1e3, s=2, c=colour, label=label, alpha=0.6, linewidths=0)


def _forces(ax: Axes, forces: tuple[Force, ...], colour: str, label: str) -> None:
    """Each force an arrow ending at its point, ARROW_MM_PER_N long per newton; one legend entry."""
    for force in forces:
        tail = force.point[:2] * 1e3 - force.direction[:2] * force.magnitude * ARROW_MM_PER_N
        step = force.direction[:2] * force.magnitude * ARROW_MM_PER_N
        ax.annotate("", xy=force.point[:2] * 1e3, xytext=tail,
                    arrowprops={"arrowstyle": "->", "color": colour, "lw": 2 if len(forces) == 1 else 1})
        ax.set_xlim(min(ax.get_xlim()[0], tail[0] - 5), max(ax.get_xlim()[1], tail[0] + step[0] + 5))
        ax.set_ylim(min(ax.get_ylim()[0], tail[1] - 5), max(ax.get_ylim()[1], tail[1] + step[1] + 5))
    magnitudes = [f.magnitude for f in forces]
    what = f"{magnitudes[0]:.2f} N" if len(forces) == 1 else \
        f"x{len(forces)}, {min(magnitudes):.2f}-{max(magnitudes):.2f} N"
    ax.plot([], [], color=colour, lw=2, label=f"{label} {what}")


def plot_transfer(transfer: Any, entries: list[Any], achieved: np.ndarray, path: Path, title: str = "") -> Path:
    """transfer.png of one teach-and-transfer plan (``TeachLibrary.last``, its ``entries``):
    taught initial, taught shape with its forces, rigid then non-rigid registration onto the
    desired shape (all in the taught frame), and the desired against the ``achieved`` cloud (N, 3,
    world) with the planned forces."""
    entry = entries[transfer.chosen]
    fig = Figure(figsize=(17, 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 5)
    _cloud(axes[0], entry.initial, "tab:gray", "taught initial")
    axes[0].set_title("initial shape (teach)")
    _cloud(axes[1], entry.final, "tab:blue", "taught shape")
    _forces(axes[1], entry.sample.forces, "tab:red", "taught force")
    axes[1].set_title(f"taught shape and force (entry {transfer.chosen})")
    for ax, moved, name in ((axes[2], transfer.rigid_moved, "rigid"), (axes[3], transfer.nonrigid_moved, "non-rigid")):
        _cloud(ax, transfer.desired, "tab:green", "desired")
        _cloud(ax, moved, "tab:blue", f"taught, {name}ly registered")
        ax.set_title(f"{name} registration")
    desired_world = transfer.initial_registration(transfer.desired)
    _cloud(axes[4], desired_world, "tab:green", "desired")
    _cloud(axes[4], achieved, "tab:orange", "achieved")
    _forces(axes[4], transfer.forces, "tab:red", "planned force")
    axes[4].set_title("desired against achieved")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [mm]")
        ax.legend(fontsize=7, loc="lower left", markerscale=4)
    axes[0].set_ylabel("y [mm]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
