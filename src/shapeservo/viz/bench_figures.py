"""Matplotlib figures of a sweep, drawn on an Agg canvas of their own (the caller's pyplot
backend is left alone)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shapeservo.types import as_array


class Band(NamedTuple):
    """A method's curve over its episodes: on ``grid`` (G,) their mean, min and max (G,) each, of
    ``n`` episodes."""

    grid: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n: int


def band_on_grid(episodes: Sequence[tuple[np.ndarray, np.ndarray]]) -> Band | None:
    """The mean and min-max of episodes (t (T,), value (T,)) each on the times of the longest one:
    an episode that stopped early keeps its last value. Non-finite samples are left out; None when
    no episode has a finite one."""
    finite = []
    for i, (t, v) in enumerate(episodes):
        t = as_array(f"episode {i} t", t, (None,))
        v = as_array(f"episode {i} value", v, t.shape)
        keep = np.isfinite(v)
        if keep.any():
            finite.append((t[keep], v[keep]))
    if not finite:
        return None
    grid = max((t for t, _ in finite), key=lambda t: t[-1])
    values = np.array([np.interp(grid, t, v) for t, v in finite])
    return Band(grid, values.mean(axis=0), values.min(axis=0), values.max(axis=0), len(finite))


def plot_error_bands(curves: Mapping[str, Sequence[tuple[np.ndarray, ...]]], path: Path, title: str = "",
                     ylabel: str = "ground-truth error [mm]\n(mean vertex distance)", log: bool = True) -> Path:
    """An error (m, shown in mm; the ground-truth error by default) against servo time, one line
    per method: the mean over its episodes with a band from their min to their max.

    ``curves``: method -> one (t (T,), error (T,)) per episode. Each episode is interpolated on
    the times of the method's longest one; past its end it keeps its last value (an episode stops
    once its success has held). Non-finite samples are left out; a method without episodes is
    named in the legend with n=0. ``log``: a log y axis, else linear from 0."""
    fig = Figure(figsize=(7, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, (method, episodes) in enumerate(curves.items()):
        band = band_on_grid(episodes)
        if band is None:
            ax.plot([], [], color=f"C{i}", label=f"{method} (n=0)")
            continue
        ax.fill_between(band.grid, band.low * 1e3, band.high * 1e3, color=f"C{i}", alpha=0.2, lw=0)
        ax.plot(band.grid, band.mean * 1e3, color=f"C{i}", label=f"{method} (n={band.n})")
    if log:
        ax.set_yscale("log")
    else:
        ax.set_ylim(bottom=0)
    ax.set_xlabel("servo time [s]")
    ax.set_ylabel(ylabel)
    ax.legend(loc="upper right", fontsize=8, title="mean, band: min to max over seeds", title_fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
