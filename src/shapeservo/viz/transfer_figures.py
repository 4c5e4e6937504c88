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


def _cloud(ax: Axes, points: np.ndarray, colour: str, label: str) -> np.ndarray:
    """The cloud's points (N, 3) from above; their (N, 2) positions in mm."""
    xy = np.asarray(points)[:, :2] * 1e3
    ax.scatter(xy[:, 0], xy[:, 1], s=2, c=colour, label=label, alpha=0.6, linewidths=0)
    return xy


def _forces(ax: Axes, forces: tuple[Force, ...], colour: str, label: str) -> np.ndarray:
    """Each force an arrow ending at its point, ARROW_MM_PER_N long per newton; one legend entry;
    the arrows' tails and heads (2 F, 2) in mm."""
    ends = []
    for force in forces:
        head = force.point[:2] * 1e3
        tail = head - force.direction[:2] * force.magnitude * ARROW_MM_PER_N
        ax.annotate("", xy=head, xytext=tail,
                    arrowprops={"arrowstyle": "->", "color": colour, "lw": 2 if len(forces) == 1 else 1})
        ends += [head, tail]
    magnitudes = [f.magnitude for f in forces]
    what = f"{magnitudes[0]:.2f} N" if len(forces) == 1 else \
        f"x{len(forces)}, {min(magnitudes):.2f}-{max(magnitudes):.2f} N"
    ax.plot([], [], color=colour, lw=2, label=f"{label} {what}")
    return np.array(ends)


def plot_transfer(transfer: Any, entries: list[Any], achieved: np.ndarray, path: Path, title: str = "") -> Path:
    """transfer.png of one teach-and-transfer plan (``TeachLibrary.last``, its ``entries``):
    taught initial, taught shape with its forces, rigid then non-rigid registration onto the
    desired shape (all in the taught frame), and the desired against the ``achieved`` cloud (N, 3,
    world) with the planned forces."""
    entry = entries[transfer.chosen]
    fig = Figure(figsize=(17, 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 5)
    drawn = [_cloud(axes[0], entry.initial, "tab:gray", "taught initial")]
    axes[0].set_title("initial shape (teach)")
    drawn += [_cloud(axes[1], entry.final, "tab:blue", "taught shape"),
              _forces(axes[1], entry.sample.forces, "tab:red", "taught force")]
    axes[1].set_title(f"taught shape and force (entry {transfer.chosen})")
    for ax, moved, name in ((axes[2], transfer.rigid_moved, "rigid"), (axes[3], transfer.nonrigid_moved, "non-rigid")):
        drawn += [_cloud(ax, transfer.desired, "tab:green", "desired"),
                  _cloud(ax, moved, "tab:blue", f"taught, {name}ly registered")]
        ax.set_title(f"{name} registration")
    desired_world = transfer.initial_registration(transfer.desired)
    drawn += [_cloud(axes[4], desired_world, "tab:green", "desired"),
              _cloud(axes[4], achieved, "tab:orange", "achieved"),
              _forces(axes[4], transfer.forces, "tab:red", "planned force")]
    axes[4].set_title("desired against achieved")
    taught_frame, world_frame = np.concatenate(drawn[:-3]), np.concatenate(drawn[-3:])
    half = max(float(np.ptp(xy, axis=0).max()) for xy in (taught_frame, world_frame)) / 2 + 5.0
    for ax in axes:  # one square view, arrows included, of the same size in either frame
        xy = world_frame if ax is axes[4] else taught_frame
        centre = (xy.max(axis=0) + xy.min(axis=0)) / 2
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [mm]")
        ax.legend(fontsize=7, loc="lower left", markerscale=4)
    axes[0].set_ylabel("y [mm]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return path
