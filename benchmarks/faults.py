"""Injected faults on rope-reshape-v0 over seeds: what the loop did with each, and the hard limits.

Every fault is a task config (``faults.*``, see shapeservo/faults.py); each runs as a seed sweep
(``shapeservo bench``'s machinery), and the table says per fault how the episodes ended
(recovered = success; or the failure reason they stopped with), the events that show the loop
detected the fault, and whether any command that reached the robot broke its velocity, workspace
or gripper-distance limit (measured below Safety by LimitAudit).

    python benchmarks/faults.py --seeds 300-304 --out results/faults
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import Counter
from pathlib import Path

from shapeservo.bench.sweep import parse_seeds, run_sweep
from shapeservo.builder import Method

FAULTS: dict[str, tuple[str, ...]] = {
    "none": (),
    "dropped frames (p = 0.2)": ("faults.drop_prob=0.2",),
    "frozen camera (p = 0.2)": ("faults.freeze_prob=0.2",),
    "frames 1 tick late (0.1 s, within max_frame_age_s)": ("faults.delay_frames=1",),
    "frames 2 ticks late (0.2 s, stale)": ("faults.delay_frames=2",),
    "depth noise 2 mm + 20 % holes": ("faults.depth_noise_std=0.002", "faults.hole_fraction=0.2"),
    "1e30 m depth every 7th frame": ("faults.huge_depth_every=7",),
    "grasp slips 4 cm at 1 s": ("faults.slip_at_s=1.0",),
    "grasp released at 1 s": ("faults.release_at_s=1.0",),
    "physics blow-up at 1 s": ("faults.blowup_at_s=1.0",),
    "no fault, servo asks for up to 10x the speed limit (gain 5)": ("controller.gain=5", "controller.max_speed=1.0"),
}


def outcome(row: dict) -> str:
    return "recovered" if row["success"] == "True" else f"stopped: {row['failure_reason']}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="300-304")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("results/faults"))
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="extra config overrides")
    args = parser.parse_args()
    seeds = parse_seeds(args.seeds)
    method = Method("broyden", "rope-curve", "gain-servo")
    table = []
    for i, (name, overrides) in enumerate(FAULTS.items()):
        out = args.out / f"fault{i}"
        run_sweep("rope-reshape-v0", [method], seeds, out, (*args.overrides, *overrides), args.workers)
        rows = list(csv.DictReader(open(out / "results.csv")))
        table.append({
            "fault": name, "overrides": list(overrides), "episodes": len(rows),
            "outcomes": dict(Counter(outcome(r) for r in rows)),
            "bad_frames": sum(int(r["bad_frames"] or 0) for r in rows),
            "zero_command_ticks": sum(int(r["zero_command_ticks"] or 0) for r in rows),
            "feature_jumps": sum(int(r["feature_jumps"] or 0) for r in rows),
            "safety_events": sum(int(r["safety_events"] or 0) for r in rows),
            "faults_injected": sum(int(r["faults_injected"] or 0) for r in rows),
            "episodes_within_limits": sum(r["within_limits"] == "True" for r in rows),
            "max_velocity_ratio": max(float(r["max_velocity_ratio"] or 0) for r in rows),
            "max_separation_m": max(float(r["max_separation_m"] or 0) for r in rows),
            "gt_error_mm": [round(float(r["gt_shape_error_m"]) * 1e3, 2) if r["gt_shape_error_m"] else None
                            for r in rows],
        })
    (args.out / "faults.json").write_text(json.dumps(table, indent=2) + "\n")
    lines = ["| fault | outcome | bad frames | feature jumps | zero-command ticks | safety events | faults fired "
             "| within limits | max \\|u\\|/limit | max gripper distance [m] | gt error [mm] per seed |",
             "|---" * 11 + "|"]
    for r in table:
        outcomes = ", ".join(f"{n} {k}" for k, n in sorted(r["outcomes"].items()))
        lines.append(f"| {r['fault']} | {outcomes} | {r['bad_frames']} | {r['feature_jumps']} "
                     f"| {r['zero_command_ticks']} | {r['safety_events']} | {r['faults_injected']} "
                     f"| {r['episodes_within_limits']}/{r['episodes']} "
                     f"| {r['max_velocity_ratio']:.3f} | {r['max_separation_m']:.3f} | {r['gt_error_mm']} |")
    (args.out / "faults.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
