"""Matplotlib figures of an episode, drawn on an Agg canvas of their own (the caller's pyplot
backend is left alone)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shapeservo.metrics import feature_error_name
from shapeservo.types import EpisodeLog

AXES = ("x", "y", "z")


def _save(fig: Figure, bottom: Axes, path: Path, title: str) -> Path:
    """Label the bottom axes with servo time, title the figure, save it to ``path``."""
    bottom.set_xlabel("servo time [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_errors(log: EpisodeLog, path: Path, title: str = "", tolerance: float | None = None) -> Path:
    """errors.png against servo time: the feature error (RMS per point) and the ground-truth error
    (mean vertex distance), then per world axis where the feature is made of 3-d points.

    Both errors share an axis in mm only when the feature's points are in metres; otherwise the
    feature error gets its own axis in its own unit."""
    points3 = log.feature_point_dim == 3 and log.feature_unit == "m"
    fig = Figure(figsize=(7, 8 if points3 else 5.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(3 if points3 else 2, 1, sharex=True)
    t = log.t
    ax0 = axes[0]
    name = feature_error_name(log)
    if log.feature_unit == "m":
        ax0.semilogy(t, log.feature_error * 1e3, label=f"feature: RMS per point ({name}) [mm]")
    else:
        twin = ax0.twinx()
        twin.semilogy(t, log.feature_error, color="C0", label=f"feature: {name}")
        twin.set_ylabel(f"feature error {log.feature_unit}".strip())
        twin.legend(loc="lower left", fontsize=8)
    ax0.semilogy(t, log.gt_error * 1e3, color="C1", label="ground truth: mean vertex distance [mm]")
    if tolerance is not None:
        ax0.axhline(tolerance * 1e3, color="k", ls="--", lw=0.8, label="success tolerance (ground truth)")
    ax0.set_ylabel("error [mm]")
    ax0.legend(loc="upper right", fontsize=8)
    panels = [("ground truth,\nper axis [mm]", log.gt_axis_error)]
    if points3 and len(t):
        feature_axis = np.abs(log.s - log.s_goal).reshape(len(t), -1, 3).mean(axis=1)
        panels.insert(0, ("feature |e|, mean over\npoints, per axis [mm]", feature_axis))
    for ax, (label, values) in zip(axes[1:], panels):
        if values is not None and len(t):
            for i, a in enumerate(AXES):
                ax.plot(t, values[:, i] * 1e3, label=a)
            ax.legend(loc="upper right", fontsize=8)
        ax.set_ylabel(label)
        ax.set_yscale("symlog", linthresh=1.0)
    return _save(fig, axes[-1], path, title)


def plot_shapes(start: np.ndarray, goal: np.ndarray, reached: np.ndarray, path: Path, title: str = "",
                tolerance: float | None = None) -> Path:
    """shape.png: the object's ground-truth vertices (V, 3) at the start, at the goal and where the
    episode ended, seen from the front (x-z) and from above (x-y), so a reader sees what the
    episode's success or failure was; the title gives the mean vertex distances to the goal."""
    fig = Figure(figsize=(10, 4.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    shapes = (("start", start, "0.6", "o"), ("goal", goal, "C2", "s"), ("reached", reached, "C1", "x"))
    for ax, (i, j) in zip(axes, ((0, 2), (0, 1))):
        for label, v, colour, marker in shapes:
            ax.scatter(v[:, i] * 1e2, v[:, j] * 1e2, s=12, c=colour, marker=marker, label=label, linewidths=0.8)
        ax.set_xlabel(f"{AXES[i]} [cm]")
        ax.set_ylabel(f"{AXES[j]} [cm]")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].set_title("front (x-z)")
    axes[1].set_title("above (x-y)")
    axes[0].legend(loc="best", fontsize=8)
    gap = [float(np.mean(np.linalg.norm(v - goal, axis=1))) * 1e3 for v in (start, reached)]
    tol = f", tolerance {tolerance * 1e3:.1f} mm" if tolerance is not None else ""
    fig.suptitle(f"{title}\nmean vertex distance to the goal: start {gap[0]:.1f} mm, reached {gap[1]:.1f} mm{tol}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_feature_trajectory(t: np.ndarray, s: np.ndarray, s_goal: np.ndarray, model_error: np.ndarray, path: Path,
                            title: str = "") -> Path:
    """features.png of a replay against servo time t (T,): the distance |s - s_goal| of the
    features s (T, m) to the goal's (m,), the first components of s - s_goal, and the model's
    prediction error (T,) per tick (NaN where it had nothing to predict)."""
    fig = Figure(figsize=(7, 7.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    e = s - s_goal
    axes[0].plot(t, np.linalg.norm(e, axis=1))
    axes[0].set_ylabel("|s - s_goal|")
    for i in range(min(6, e.shape[1])):
        axes[1].plot(t, e[:, i], lw=1, label=f"s{i}")
    if e.shape[1]:
        axes[1].legend(loc="upper right", fontsize=7, ncol=3)
    axes[1].set_ylabel("s - s_goal,\nfirst components")
    axes[2].plot(t, model_error, ".", ms=3)
    axes[2].set_ylabel("|J du - ds|, the model's\nprediction error per tick")
    return _save(fig, axes[-1], path, title)
