"""003's figures: a step response (Fig. 6: estimated against real displacement per axis, the
estimation error beside the tool's speed) and manual guidance (Fig. 7: the robot's position
against the reference position, each human move between dashed lines)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shapeservo.viz.figures import AXES


def _save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    FigureCanvasAgg(fig).print_png(str(path))


def plot_step_response(t: np.ndarray, d_est: np.ndarray, d_true: np.ndarray, d_ref: np.ndarray, u: np.ndarray,
                       path: Path, title: str) -> None:
    """003 Fig. 6. t: (T,) s; d_est, d_true: (T, 3) m; d_ref: (3,) m; u: (T, 3) m/s the tool's twist."""
    fig = Figure(figsize=(7, 9))
    axes = fig.subplots(4, 1, sharex=True)
    for k, ax in enumerate(axes[:3]):
        ax.plot(t, d_true[:, k], label="real", color="tab:blue")
        ax.plot(t, d_est[:, k], label="estimated", color="tab:orange", linestyle="--")
        ax.axhline(d_ref[k], color="grey", linewidth=0.8, linestyle=":", label="reference")
        ax.set_ylabel(f"d_{AXES[k]} (m)")
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    error = np.linalg.norm(d_est - d_true, axis=1)
    ax = axes[3]
    ax.plot(t, error, color="tab:red", label="|estimated - real| (m)")
    ax.set_ylabel("estimation error (m)")
    twin = ax.twinx()
    twin.plot(t, np.linalg.norm(u, axis=1), color="tab:green", label="tool speed (m/s)")
    twin.set_ylabel("tool speed (m/s)")
    twin.set_ylim(bottom=0.0)
    ax.set_xlabel("t (s)")
    lines = ax.get_lines() + twin.get_lines()
    ax.legend(lines, [line.get_label() for line in lines], loc="upper right", fontsize=8)
    _save(fig, path)


def plot_guidance(t: np.ndarray, robot: np.ndarray, reference: np.ndarray, spans: list[tuple[float, float]],
                  path: Path, title: str) -> None:
    """003 Fig. 7. t: (T,) s; robot, reference: (T, 3) m the tool's position and the position that
    would hold d_ref; spans: each human move's (start, end) s."""
    fig = Figure(figsize=(7, 7))
    axes = fig.subplots(3, 1, sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(t, reference[:, k], color="tab:orange", label="reference position")
        ax.plot(t, robot[:, k], color="tab:blue", label="robot position")
        for start, end in spans:
            ax.axvline(start, color="tab:green", linestyle="--", linewidth=0.8)
            ax.axvline(end, color="tab:red", linestyle="--", linewidth=0.8)
        ax.set_ylabel(f"{AXES[k]} (m)")
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t (s)")
    _save(fig, path)
