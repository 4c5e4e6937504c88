"""003 IV-B on ply-comanip-v0: step responses from known displacements back to rest (one beyond the
dataset's range, 0.18 and 0.23 m in x and z) and manual guidance (the human moves x -> z -> y -> x),
with 003's method (depth-cnn + twist-servo at 7 Hz), or the controller alone on the true d
(``--feature oracle-displacement``).

    python benchmarks/ply_experiments.py --weights results/ply/net/ensemble.pt --seeds 0-2 \
        --out results/bench/003-experiments

Writes ``results.json`` (per run: settled, final |d - d_ref|, settling time, estimation error,
for guidance the tracking error) and per run the figures of 003 Figs. 6 / 7. The true
displacement comes from the simulator's poses (evaluation only; the servo never reads it).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from shapeservo.bench.sweep import parse_seeds
from shapeservo.builder import Method, build, resolve
from shapeservo.loop import run_episode
from shapeservo.metrics import episode_metrics
from shapeservo.types import Frame
from shapeservo.viz.ply_figures import plot_guidance, plot_step_response

TASK = "ply-comanip-v0"
# 003 IV-B 1: displaced by known values from rest (0, 0.6, 0); the last beyond the dataset's range
STEPS: dict[str, tuple[float, float, float]] = {
    "step-a": (0.10, 0.70, -0.10),
    "step-b": (-0.12, 0.52, 0.12),
    "step-c": (0.05, 0.82, 0.08),
    "step-beyond": (0.18, 0.60, 0.23),
}
# 003 IV-B 2: four human moves of arbitrary lengths, x -> z -> y -> x
GUIDANCE = (("x", 0.12), ("z", -0.10), ("y", 0.10), ("x", -0.20))


@dataclass
class TruthObserver:
    """Loop observer: at every servo frame, by the robot's clock, the true displacement and the
    hands' midpoint (m) (a retried frame at the same clock replaces the first)."""

    task: Any
    seen: dict[float, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def frame(self, role: str, frame: Frame, q: np.ndarray, clock: float, refused: str | None) -> None:
        if role.startswith("servo"):
            self.seen[round(clock, 9)] = (self.task.displacement(), self.task.hands.midpoint())

    def at(self, clocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) d and (T, 3) the hands' midpoint at each of ``clocks`` (T,) (robot clock, s; the
        nearest frame's, which lies within rounding of it)."""
        keys = np.array(sorted(self.seen))
        nearest = np.abs(keys[None, :] - np.asarray(clocks)[:, None]).argmin(axis=1) if len(clocks) else []
        rows = [self.seen[keys[k]] for k in nearest]
        return np.array([r[0] for r in rows]).reshape(-1, 3), np.array([r[1] for r in rows]).reshape(-1, 3)

    def tick(self, stamp: float, q: np.ndarray, u: np.ndarray) -> None:
        """Nothing: the frames carry what this observer records."""


def run(name: str, seed: int, feature: str, weights: Path | None, overrides: tuple[str, ...],
        out: Path) -> dict[str, Any]:
    given = () if weights is None else (f"feature.weights={weights}",)
    resolved = resolve(TASK, Method(feature=feature), seed, (*given, *overrides))
    task = build(resolved, "task")
    observer = TruthObserver(task)
    try:
        log = run_episode(task, build(resolved, "perception"), build(resolved, "feature"), build(resolved, "model"),
                          build(resolved, "controller"), resolved.configs["loop"], observer=observer)
        spans = list(task.guidance_spans)
    finally:
        task.close()
    metrics = episode_metrics(log, 1 / resolved.configs["loop"].rate_hz, resolved.configs["metrics"])
    t0 = min(observer.seen, default=0.0)  # the servo's start on the robot's clock
    good = np.all(np.isfinite(log.s), axis=1)  # ticks with a reading (a bad frame's row is NaN)
    t, d_est, u, q = log.t[good], log.s[good], log.u[good], log.q[good]
    d_true, hands = observer.at(t + t0)
    n = len(t)
    d_ref = log.s_goal
    error = np.linalg.norm(d_true - d_ref, axis=1)
    estimate = np.linalg.norm(d_est - d_true, axis=1)
    folder = out / name / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    title = f"{TASK} {name} seed {seed}"
    result = {"name": name, "seed": seed, "failure": log.failure_reason, "success_time_s": metrics["success_time_s"],
              "final_error_m": float(error[-1]) if n else None, "max_error_m": float(error.max()) if n else None,
              "estimation_error_mean_m": float(np.nanmean(estimate)) if n else None,
              "estimation_error_max_m": float(np.nanmax(estimate)) if n else None,
              "ticks": n, "latency_ms": metrics["latency_ms"]}
    if n and spans:  # without a reading (the failure says why) there is nothing to score or plot
        moving = np.zeros(n, bool)
        for start, end in spans:
            moving |= (t + t0 >= start) & (t + t0 <= end)
        result.update(tracking_error_mean_m=float(error.mean()), tracking_error_max_m=float(error.max()),
                      tracking_error_moving_mean_m=float(error[moving].mean()) if moving.any() else None,
                      tracking_error_still_mean_m=float(error[~moving].mean()) if (~moving).any() else None)
        plot_guidance(t, q, hands - d_ref, [(a - t0, b - t0) for a, b in spans], folder / "guidance.png", title)
    elif n:
        settled = error <= 0.01
        outside = np.flatnonzero(~settled)
        result["settled_within_1cm"] = bool(settled[-1])
        result["settling_time_s"] = (None if not settled[-1] else float(t[outside[-1] + 1]) if len(outside) else 0.0)
        plot_step_response(t, d_est, d_true, d_ref, u, folder / "step.png", title)
    np.savez_compressed(folder / "trajectory.npz", t=t, d_est=d_est, d_true=d_true, hands=hands, q=q, u=u)
    (folder / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=Path, help="the ensemble.pt `shapeservo train ply` wrote (depth-cnn)")
    parser.add_argument("--feature", default="depth-cnn", help="depth-cnn, or oracle-displacement (the true d)")
    parser.add_argument("--seeds", default="0-2", help="camera-noise seeds, e.g. 0-2 or 0,5")
    parser.add_argument("--placement", type=int, default=4, help="the hands' placement (0..8)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    if args.feature == "depth-cnn" and args.weights is None:
        parser.error("depth-cnn needs --weights (an ensemble.pt of `shapeservo train ply`)")
    runs = [(name, (f"start=[{','.join(map(str, d))}]", "success.max_time_s=30", "loop.stop_on_success=false"))
            for name, d in STEPS.items()]
    moves = ",".join(f"[{axis},{length}]" for axis, length in GUIDANCE)
    runs.append(("guidance", (f"guidance=[{moves}]", "success.max_time_s=45", "loop.stop_on_success=false")))
    results = []
    seeds = parse_seeds(args.seeds)
    for name, overrides in tqdm([(n, o) for n, o in runs], desc="003 experiments", unit="kind"):
        for seed in seeds:
            results.append(run(name, seed, args.feature, args.weights, (f"placement={args.placement}", *overrides),
                               args.out))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    for r in results:
        if not r["ticks"]:
            print(f"{r['name']:12s} seed {r['seed']}: no servo tick ({r['failure']})")
            continue
        extra = (f"tracking mean {r['tracking_error_mean_m'] * 1e3:.1f} mm max {r['tracking_error_max_m'] * 1e3:.1f} mm"
                 if "tracking_error_mean_m" in r else f"settled {r['settled_within_1cm']} at {r['settling_time_s']}")
        print(f"{r['name']:12s} seed {r['seed']}: final |d - d_ref| {r['final_error_m'] * 1e3:.1f} mm, "
              f"estimate err mean {r['estimation_error_mean_m'] * 1e3:.1f} mm; {extra}")


if __name__ == "__main__":
    main()
