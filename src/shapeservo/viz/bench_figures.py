"""Matplotlib figures of a sweep, drawn on an Agg canvas of their own (the caller's pyplot
backend is left alone)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def plot_error_bands(curves: Mapping[str, Sequence[tuple[np.ndarray, ...]]], path: Path, title: str = "") -> Path:
    """The ground-truth error (m, shown in mm) against servo time, one line per method: the mean
    over its episodes with a band from their min to their max.

    ``curves``: method -> one (t (T,), gt_error (T,)) per episode. Each episode is interpolated on
    the times of the method's longest one; past its end it keeps its last value (an episode stops
    once its success has held). Non-finite samples are left out; a method without episodes is
    named in the legend with n=0."""
    fig = Figure(figsize=(7, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, (method, episodes) in enumerate(curves.items()):
        finite = [(t[np.isfinite(e)], e[np.isfinite(e)]) for t, e in episodes]
        finite = [(t, e) for t, e in finite if len(t)]
        if not finite:
            ax.plot([], [], color=f"C{i}", label=f"{method} (n=0)")
            continue
        grid = max((t for t, _ in finite), key=lambda t: t[-1])
        errors = np.array([np.interp(grid, t, e) for t, e in finite]) * 1e3
        ax.fill_between(grid, errors.min(axis=0), errors.max(axis=0), color=f"C{i}", alpha=0.2, lw=0)
        ax.plot(grid, errors.mean(axis=0), color=f"C{i}", label=f"{method} (n={len(finite)})")
    ax.set_yscale("log")
    ax.set_xlabel("servo time [s]")
    ax.set_ylabel("ground-truth error [mm]\n(mean vertex distance)")
    ax.legend(loc="upper right", fontsize=8, title="mean, band: min to max over seeds", title_fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
