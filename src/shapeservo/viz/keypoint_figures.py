"""Matplotlib figures of a keypoint episode and of methods compared on a task (001 V-D, V-E, Figs.
12-24), drawn on an Agg canvas of their own (the caller's pyplot backend is left alone).

Keypoint features are stacked 3-d points in metres: s (T, m) with m = 3a for a keypoints, point k
in components 3k..3k+2. Positions are shown in cm, errors in mm, as in ``figures``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from shapeservo.errors import BadInput
from shapeservo.types import as_array
from shapeservo.viz.bench_figures import plot_error_bands
from shapeservo.viz.figures import AXES

VIEWS = (("front (x-z)", 0, 2), ("above (x-y)", 0, 1), ("side (y-z)", 1, 2))


def keypoint_arrays(t: np.ndarray, s: np.ndarray, s_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """t (T,), s (T, m), s_goal (m,) as arrays; BadInput unless m is a positive multiple of 3 and the
    shapes agree."""
    t = as_array("t", t, (None,))
    s_goal = as_array("s_goal", s_goal, (None,))
    if len(s_goal) == 0 or len(s_goal) % 3:
        raise BadInput(f"s_goal: {len(s_goal)} components are not stacked 3-d keypoints (m = 3a, a >= 1)")
    return t, as_array("s", s, (len(t), len(s_goal))), s_goal


def outside_funnel(e: np.ndarray, funnel: np.ndarray) -> np.ndarray:
    """(T, m) True where the error component e (T, m) is at or past its bound of ``funnel`` (T, 2, m)
    (lower then upper; 001 (22) bounds are strict, as ``metrics.funnel_violations`` counts them). A
    NaN error or bound is never outside."""
    e = as_array("e", e, (None, None))
    funnel = as_array("funnel", funnel, (*e.shape[:1], 2, e.shape[1]))
    return (e <= funnel[:, 0]) | (e >= funnel[:, 1])


def _save(fig: Figure, path: Path, title: str) -> Path:
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_keypoint_paths(t: np.ndarray, s: np.ndarray, s_goal: np.ndarray, path: Path, title: str = "") -> Path:
    """Each keypoint's path, t (T,), s (T, 3a), goal s_goal (3a,), seen from the front (x-z), above
    (x-y) and the side (y-z): a colour per keypoint, hollow circles at the start, filled at the end,
    stars at the desired positions (001 Figs. 12, 14, 16 (b)). Ticks without a reading (NaN) break
    the line; the title gives the total keypoint error at the start and the end."""
    t, s, s_goal = keypoint_arrays(t, s, s_goal)
    a = len(s_goal) // 3
    points, goal = s.reshape(len(t), a, 3) * 1e2, s_goal.reshape(a, 3) * 1e2
    read = np.flatnonzero(np.all(np.isfinite(s), axis=1))
    fig = Figure(figsize=(13, 4.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    for ax, (view, i, j) in zip(axes, VIEWS):
        for k in range(a):
            colour = f"C{k}"
            ax.plot(points[:, k, i], points[:, k, j], color=colour, lw=1.2, label=f"keypoint {k + 1}")
            ax.plot(goal[k, i], goal[k, j], "*", color=colour, ms=12, mec="k", mew=0.5)
            if len(read):
                ax.plot(*points[read[0], k, [i, j]], "o", mfc="none", mec=colour, ms=8, mew=1.5)
                ax.plot(*points[read[-1], k, [i, j]], "o", color=colour, ms=6)
        ax.set_xlabel(f"{AXES[i]} [cm]")
        ax.set_ylabel(f"{AXES[j]} [cm]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(view)
    for marker, label, style in (("o", "start", {"mfc": "none"}), ("o", "end", {}), ("*", "desired", {"ms": 10})):
        axes[0].plot([], [], marker, color="k", ls="none", label=label, **style)
    axes[0].legend(loc="best", fontsize=8)
    if len(read):
        total = [float(np.linalg.norm(s[i] - s_goal)) * 1e3 for i in (read[0], read[-1])]
        title = f"{title}\ntotal keypoint error: start {total[0]:.1f} mm, end {total[1]:.1f} mm"
    return _save(fig, path, title)


def plot_funnel_errors(t: np.ndarray, s: np.ndarray, s_goal: np.ndarray, funnel: np.ndarray, path: Path,
                       title: str = "") -> Path:
    """The error e = s - s_goal, t (T,), s (T, 3a), s_goal (3a,), of each keypoint (rows) along x, y
    and z (columns) inside its funnel (T, 2, 3a), lower and upper bounds dashed; components at or
    past a bound (``outside_funnel``) marked in red (001 Figs. 13, 15, 17). The title counts the
    ticks with any component outside."""
    t, s, s_goal = keypoint_arrays(t, s, s_goal)
    funnel = as_array("funnel", funnel, (len(t), 2, len(s_goal)))
    e = s - s_goal
    outside = outside_funnel(e, funnel)
    a = len(s_goal) // 3
    fig = Figure(figsize=(11, 1.9 * a + 1.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(a, 3, sharex=True, squeeze=False)
    for k in range(a):
        for j, axis in enumerate(AXES):
            c, ax = 3 * k + j, axes[k, j]
            ax.plot(t, e[:, c] * 1e3, color="C0", lw=1.2, label="error e")
            ax.plot(t, funnel[:, 0, c] * 1e3, "k--", lw=0.8, label="funnel bounds")
            ax.plot(t, funnel[:, 1, c] * 1e3, "k--", lw=0.8)
            if outside[:, c].any():
                ax.plot(t[outside[:, c]], e[outside[:, c], c] * 1e3, "o", color="red", ms=3, ls="none")
            if k == 0:
                ax.set_title(axis)
            if j == 0:
                ax.set_ylabel(f"keypoint {k + 1}\ne [mm]")
    for ax in axes[-1]:
        ax.set_xlabel("servo time [s]")
    if outside.any():
        axes[0, 0].plot([], [], "o", color="red", ms=3, ls="none", label="outside the funnel")
    axes[0, 0].legend(loc="best", fontsize=7)
    ticks = int(np.sum(outside.any(axis=1)))
    return _save(fig, path, f"{title}\n{ticks} of {len(t)} ticks with an error component outside the funnel")


def plot_control_inputs(t: np.ndarray, u: np.ndarray, path: Path, title: str = "",
                        labels: Sequence[str] | None = None) -> Path:
    """The commands u (T, n), joint velocities in rad/s, against servo time t (T,), one line per
    joint named by ``labels`` (n; "joint 1".. by default) (001 Fig. 19)."""
    t = as_array("t", t, (None,))
    u = as_array("u", u, (len(t), None))
    labels = [f"joint {i + 1}" for i in range(u.shape[1])] if labels is None else list(labels)
    if len(labels) != u.shape[1]:
        raise BadInput(f"labels: {len(labels)} names for {u.shape[1]} inputs")
    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, label in enumerate(labels):
        ax.plot(t, u[:, i], color=f"C{i}", lw=1.2, label=label)
    ax.set_xlabel("servo time [s]")
    ax.set_ylabel("joint velocity [rad/s]")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    return _save(fig, path, title)


def plot_total_error_comparison(curves: Mapping[str, Sequence[tuple[np.ndarray, np.ndarray]]], path: Path,
                                title: str = "") -> Path:
    """The total keypoint error ||s - s_goal|| (m, shown in mm) against servo time, one line per
    method (001 Figs. 20, 22, 24), on a linear axis: ``curves`` maps a method to one (t (T,),
    total error (T,)) per episode, drawn as ``bench_figures.plot_error_bands`` draws them."""
    return plot_error_bands(curves, path, title, ylabel="total keypoint error [mm]\n||s - s*||", log=False)


def plot_keypoints_on_clouds(clouds: Sequence[np.ndarray], keypoints: np.ndarray, selected: Sequence[int],
                             path: Path, labels: Sequence[str] = (), title: str = "") -> Path:
    """001 Fig. 10: the detected keypoints drawn on the clouds of a sequence, one 3-d panel per
    cloud (C clouds of (N, 3) points, m), keypoints (C, K, 3) one colour per keypoint id in every
    panel, the ``selected`` (the servo's a) drawn larger and ringed; positions in cm."""
    keypoints = as_array("keypoints", keypoints, (len(clouds), None, 3))
    fig = Figure(figsize=(3.2 * len(clouds), 3.6))
    FigureCanvasAgg(fig)
    chosen = set(int(k) for k in selected)
    lo = np.min([c.min(axis=0) for c in clouds], axis=0) * 1e2
    hi = np.max([c.max(axis=0) for c in clouds], axis=0) * 1e2
    for i, (cloud, kp) in enumerate(zip(clouds, keypoints)):
        ax = fig.add_subplot(1, len(clouds), i + 1, projection="3d")
        pts = np.asarray(cloud)[:: max(1, len(cloud) // 800)] * 1e2
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c="0.7", depthshade=False)
        for k, p in enumerate(kp * 1e2):
            big = k in chosen
            ax.scatter(*p, s=60 if big else 18, color=f"C{k % 10}", edgecolors="k" if big else "none",
                       linewidths=1.2, depthshade=False, marker="o" if k < 10 else "^")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(np.maximum(hi - lo, 1e-3))
        ax.set_title(labels[i] if i < len(labels) else f"cloud {i}", fontsize=9)
        ax.tick_params(labelsize=6)
    return _save(fig, path, title)
