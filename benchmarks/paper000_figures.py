"""Paper 000's Figures 12 and 13 from a bench folder of sheet-bend-v0 episodes.

Fig. 12: feature error against time for the 5-layer DNN, the 3-layer DNN and the GP (mean over
seeds with a min-max band), and their per-iteration time (model update + command, p50 ms).
Fig. 13: the 5-layer DNN's feature error against the number of data frames it has learned from
after its exploration start (one frame per control tick).

Usage: python benchmarks/paper000_figures.py --dnn results/bench/000-dnn --gp results/bench/000-baselines \
    --dnn3 results/bench/000-dnn3 --out results/bench/000-figures
(each folder holds OUT/<task>/<method>/seed<k>/trajectory.npz as `shapeservo bench` writes it; the
3-layer DNN is the run with ``--set model.layers=[16]``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def episodes(folder: Path, task: str, method: str) -> list[dict[str, np.ndarray]]:
    """Every seed's trajectory (t, feature error as the component RMS, per-tick model+control ms)."""
    out = []
    for path in sorted((folder / task / method).glob("seed*/trajectory.npz")):
        d = np.load(path)
        err = np.sqrt(np.mean((d["s"] - d["s_goal"]) ** 2, axis=1))
        ms = d["latency_model"] + d["latency_control"] if "latency_model" in d else np.full(len(err), np.nan)
        out.append({"t": d["t"], "error": err, "iteration_ms": ms})
    return out


def band(ax, runs: list[dict[str, np.ndarray]], key_x: str, label: str) -> None:
    """Mean and min-max over runs on a common grid (a run that stopped early holds its last value)."""
    if not runs:
        return
    n = max(len(r["error"]) for r in runs)
    grid = np.stack([np.concatenate([r["error"], np.full(n - len(r["error"]), r["error"][-1])]) for r in runs])
    x = np.arange(n) if key_x == "frames" else np.arange(n) * np.median(np.diff(runs[0]["t"]))
    line = ax.plot(x, grid.mean(axis=0), label=f"{label} (n={len(runs)})")[0]
    ax.fill_between(x, grid.min(axis=0), grid.max(axis=0), color=line.get_color(), alpha=0.2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dnn", type=Path, required=True, help="bench folder of the 5-layer DNN runs")
    parser.add_argument("--gp", type=Path, required=True, help="bench folder of the GP runs")
    parser.add_argument("--dnn3", type=Path, default=None, help="bench folder of the 3-layer DNN runs")
    parser.add_argument("--task", default="sheet-bend-v0")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    series = {"5-layer DNN": episodes(args.dnn, args.task, "dnn+fpfh-pca+gain-servo"),
              "GP": episodes(args.gp, args.task, "gp+fpfh-pca+gain-servo")}
    if args.dnn3 is not None:
        series["3-layer DNN"] = episodes(args.dnn3, args.task, "dnn+fpfh-pca+gain-servo")
    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for label, runs in series.items():
        band(ax, runs, "time", label)
    ax.set_xlabel("servo time [s]")
    ax.set_ylabel("feature error (component RMS)")
    ax.set_title(f"000 Fig. 12 on {args.task}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "fig12_feature_error.png", dpi=110)
    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    band(ax, series["5-layer DNN"], "frames", "5-layer DNN")
    ax.set_xlabel("data frames after the exploration start")
    ax.set_ylabel("feature error (component RMS)")
    ax.set_title(f"000 Fig. 13 on {args.task}")
    fig.tight_layout()
    fig.savefig(args.out / "fig13_error_vs_frames.png", dpi=110)
    timing = {label: {"iteration_ms_p50": float(np.nanmedian(np.concatenate([r["iteration_ms"] for r in runs])))
                      if runs else None, "episodes": len(runs)} for label, runs in series.items()}
    (args.out / "fig12_timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    print(json.dumps(timing, indent=2))


if __name__ == "__main__":
    main()
