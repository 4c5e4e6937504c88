"""Matplotlib figures of an episode, drawn headless (Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from shapeservo.types import EpisodeLog  # noqa: E402

AXES = ("x", "y", "z")


def plot_errors(log: EpisodeLog, path: Path, title: str = "", tolerance: float | None = None) -> Path:
    """errors.png: total feature and ground-truth error, then both per world axis, against time."""
    fig, (ax0, ax1, ax2) = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    t = log.t
    ax0.semilogy(t, log.feature_error * 1e3, label="feature ||s - s*||")
    ax0.semilogy(t, log.gt_error * 1e3, label="ground truth (mean vertex)")
    if tolerance is not None:
        ax0.axhline(tolerance * 1e3, color="k", ls="--", lw=0.8, label="success tolerance")
    ax0.set_ylabel("error [mm]")
    ax0.legend(loc="upper right", fontsize=8)
    if log.s.shape[1] % 3 == 0 and len(t):
        per_axis = np.abs(log.s - log.s_goal).reshape(len(t), -1, 3).mean(axis=1)
        for i, a in enumerate(AXES):
            ax1.plot(t, per_axis[:, i] * 1e3, label=a)
        ax1.set_ylabel("feature |e| per axis [mm]")
        ax1.legend(loc="upper right", fontsize=8)
    if log.gt_axis_error is not None and len(t):
        for i, a in enumerate(AXES):
            ax2.plot(t, log.gt_axis_error[:, i] * 1e3, label=a)
        ax2.set_ylabel("ground truth |e| per axis [mm]")
        ax2.legend(loc="upper right", fontsize=8)
    ax2.set_xlabel("servo time [s]")
    for ax in (ax1, ax2):
        ax.set_yscale("symlog", linthresh=1.0)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
