"""The simulated dough's force-depth curve and its spread over azimuths (docs/benchmarks.md):
dough-indent-v0's press (``robots/press.py``) of each force at each azimuth on a fresh dough, the
dent's depth (the largest inward radial move of a vertex, ground truth) after the hand has left.

    python benchmarks/dough_dents.py [--forces 2.4,3.6] [--azimuths 0,30,45,200] [--set KEY=VALUE ...]
        [--out results/bench/dough_dents.json]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shapeservo.builder import Method, resolve
from shapeservo.tasks.dough import PressSpec, applied_presses, build_world, execute


def numbers(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--forces", type=numbers, default=[2.4, 3.6])
    parser.add_argument("--azimuths", type=numbers, default=[0.0, 30.0, 45.0, 200.0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="task config override")
    parser.add_argument("--out", type=Path, default=Path("results/bench/dough_dents.json"))
    args = parser.parse_args()
    cfg = resolve("dough-indent-v0", Method(), 0, args.set).configs["task"]
    built = build_world(cfg, cfg.pose, "dough-dents")
    rows = []
    try:
        rest = built.world.flex_vertices(0)
        for force in args.forces:
            for azimuth in tqdm(args.azimuths, desc=f"{force} N", unit="press"):
                built.world.set_state(built.start)
                built.hand.open_fingers()
                built.hand.contact_log = []
                clock, sim = time.perf_counter(), built.world.time
                execute(built, [PressSpec(azimuth, 0.5, force).force(cfg.dough, cfg.pose)], cfg.press)
                wall, sim = time.perf_counter() - clock, built.world.time - sim
                a = np.radians(azimuth + cfg.pose.yaw_deg)
                inward = (rest - built.world.flex_vertices(0)) @ np.array([np.cos(a), np.sin(a), 0.0])
                presses = applied_presses(built.hand.contact_log)
                rows.append({"force_n": force, "azimuth_deg": azimuth, "depth_mm": 1e3 * float(inward.max()),
                             "peak_contact_n": presses[0][0].magnitude if presses else None,
                             "sim_s": sim, "real_time_factor": sim / wall})
    finally:
        built.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"dough": asdict(cfg.dough), "presses": rows},
                                   indent=1))
    for force in args.forces:
        depths = [r["depth_mm"] for r in rows if r["force_n"] == force]
        print(f"{force} N: dents " + ", ".join(f"{d:.1f}" for d in depths) + f" mm (azimuths {args.azimuths})")
    print(f"real time factor in contact: {np.mean([r['real_time_factor'] for r in rows]):.2f}")


if __name__ == "__main__":
    main()
