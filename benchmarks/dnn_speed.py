"""The online DNN's update + command per control tick (000 V-B), alone in a process, beside lm's.

    python benchmarks/dnn_speed.py [--ticks 1300] [--features 39] [--seed 0]

Both models are fitted on the same 100 exploration samples of a random linear plant ds = J du
(features (39,) as fpfh-pca's 30 scores and pose block, commands (6,)); then every tick observes
one new pair (a motion of 1-5 mm per axis, so each passes ``min_motion``) and asks for a command,
alternating the models tick by tick. Prints ms p50 / p95 of observe + command per model (the
first 10 % of ticks dropped as warm-up) and the ratio dnn / lm. The loop's own figure for the same
calls is ``shapeservo perf`` (its "model" and "control" stages), where only the ticks whose motion
passed ``min_motion`` update (a skipped update is the loop's p50 of 0.06 ms).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from shapeservo.models.dnn import DnnInverseModel
from shapeservo.models.lm import LinearInverseModel
from shapeservo.types import ExplorationBatch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--ticks", type=int, default=1300)
    parser.add_argument("--features", type=int, default=39)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    J = rng.normal(size=(args.features, 6)) * 100.0
    q = np.cumsum(rng.uniform(-0.01, 0.01, size=(101, 6)), axis=0)
    batch = ExplorationBatch(s=q @ J.T, q=q)
    models = {"dnn": DnnInverseModel(), "lm": LinearInverseModel()}
    for model in models.values():
        model.fit(batch)
    times: dict[str, list[float]] = {name: [] for name in models}
    s, qk = batch.s[-1], batch.q[-1]
    wanted = batch.s[0] - s
    for _ in range(args.ticks):
        du = rng.uniform(0.001, 0.005, size=6) * rng.choice([-1.0, 1.0], size=6)
        ds = J @ du
        for name, model in models.items():
            t0 = time.perf_counter()
            model.observe(s, qk, ds, du)
            model.command(s, qk, wanted)
            times[name].append((time.perf_counter() - t0) * 1e3)
    skip = args.ticks // 10
    p = {name: np.percentile(t[skip:], [50, 95]) for name, t in times.items()}
    for name, (p50, p95) in p.items():
        print(f"{name}: observe + command {p50:.3f} / {p95:.3f} ms (p50 / p95)")
    print(f"dnn / lm: {p['dnn'][0] / p['lm'][0]:.1f}x at p50, {p['dnn'][1] / p['lm'][1]:.1f}x at p95")


if __name__ == "__main__":
    main()
