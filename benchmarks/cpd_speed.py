"""CPD per EM iteration against pycpd at M = 200 source, N = 2000 target points, in one process.

Both run the same non-rigid (and rigid) registration for a fixed number of iterations
(tolerance 0, pycpd's conventions: normalize=False) on the same clouds, alternating runs so that
machine load falls on both alike; the report is the median time per iteration and their ratio,
and the RMS distance between the two results (the same answer up to the float32 E-step).

    python benchmarks/cpd_speed.py [--iterations 30] [--repeats 5] [--out results/bench/cpd_speed.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pycpd
from tqdm import tqdm

from shapeservo.tracking.cpd import nonrigid_cpd, rigid_cpd


def clouds(m: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A 30 x 20 cm wavy sheet: target (n, 3) sampled on it, source (m, 3) sampled on a bent,
    shifted copy with 1 mm noise."""
    rng = np.random.default_rng(seed)

    def sheet(k: int, bend: float) -> np.ndarray:
        u = rng.uniform(-1, 1, size=(k, 2))
        return np.column_stack([0.15 * u[:, 0], 0.1 * u[:, 1], 0.02 * np.sin(3 * u[:, 0]) + bend * u[:, 0] ** 2])

    return sheet(n, 0.0), sheet(m, 0.02) + [0.01, -0.005, 0.01] + rng.normal(scale=0.001, size=(m, 3))


def per_iteration(run, iterations: int) -> tuple[float, np.ndarray]:
    t0 = time.perf_counter()
    moved = run()
    return (time.perf_counter() - t0) / iterations, moved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--m", type=int, default=200)
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results/bench/cpd_speed.json"))
    args = parser.parse_args()
    target, source = clouds(args.m, args.n, args.seed)
    k = args.iterations
    beta, lamb, w = 0.05, 2.0, 0.1  # beta in metres: pycpd does not normalise
    runs = {
        "nonrigid": (lambda: nonrigid_cpd(target, source, beta=beta, lamb=lamb, w=w, max_iterations=k, tolerance=0.0,
                                          normalize=False).moved,
                     lambda: pycpd.DeformableRegistration(X=target, Y=source, beta=beta, alpha=lamb, w=w,
                                                          max_iterations=k, tolerance=0.0).register()[0]),
        "rigid": (lambda: rigid_cpd(target, source, w=w, max_iterations=k, tolerance=0.0, normalize=False).moved,
                  lambda: pycpd.RigidRegistration(X=target, Y=source, w=w, max_iterations=k,
                                                  tolerance=0.0).register()[0]),
    }
    report = {"m": args.m, "n": args.n, "iterations": k, "repeats": args.repeats}
    for name, (ours, theirs) in runs.items():
        times: dict[str, list[float]] = {"shapeservo": [], "pycpd": []}
        for _ in tqdm(range(args.repeats), desc=f"cpd {name}"):
            t_ours, moved_ours = per_iteration(ours, k)
            t_theirs, moved_theirs = per_iteration(theirs, k)
            times["shapeservo"].append(t_ours)
            times["pycpd"].append(t_theirs)
        ours_ms, theirs_ms = (1e3 * float(np.median(times[key])) for key in ("shapeservo", "pycpd"))
        rms = float(np.sqrt(np.mean(np.sum((moved_ours - moved_theirs) ** 2, axis=1))))
        report[name] = {"shapeservo_ms_per_iteration": ours_ms, "pycpd_ms_per_iteration": theirs_ms,
                        "ratio": theirs_ms / ours_ms, "rms_difference_m": rms}
        print(f"{name}: shapeservo {ours_ms:.2f} ms/iteration, pycpd {theirs_ms:.2f} ms/iteration, "
              f"{theirs_ms / ours_ms:.1f}x faster; results differ by {rms:.2e} m RMS")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
