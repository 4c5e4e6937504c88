"""The extended FPFH's noise against its signal on every task (issue 6: the feature's noise is part
of the design). Per task: the histogram's change (L2 norm) between frames of a still object
(noise) and after a 1 cm gripper move on every axis (signal, the mean over ``--moves`` random
directions, settled), for the perception's random resampling and the deterministic stride one,
each without and with Gaussian depth noise of ``--depth-noise`` m (a RealSense at 1 m is 1-2 mm).

Usage: python benchmarks/fpfh_noise.py --out results/bench/fpfh_noise.json [--moves 5 --frames 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from shapeservo.builder import Method, build, resolve
from shapeservo.faults import FaultConfig, FaultyCamera
from shapeservo.features.fpfh_pca import FpfhPcaFeature
from shapeservo.perception.depth_pipeline import DepthPerception
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.types import Frame, Percept

TASKS_000 = ("towel-bend-v0", "fabric-peg-v0", "sheet-bend-v0", "towel-fold-v0", "sponge-v0", "rope-reshape-v0")


def frames_of(task_name: str, moves: int, frames: int) -> tuple[list[Frame], list[Frame], object]:
    """(still frames at the start, one settled frame per 1 cm move from it, the resolved run)."""
    run = resolve(task_name, Method(feature="fpfh-pca"), 0, ())
    task = build(run, "task")
    try:
        robot = Safety(task.robot)
        still = [task.camera.capture() for _ in range(frames)]
        rng = np.random.default_rng(0)
        moved = []
        for _ in range(moves):
            task.reset()
            move_to(robot, task.start_q + 0.01 * rng.choice([-1.0, 1.0], size=6), 0.05)
            hold(robot, 1.0)
            moved.append(task.camera.capture())
        return still, moved, run
    finally:
        task.close()


def spread(task_name: str, run: object, still: list[Frame], moved: list[Frame], sampling: str,
           depth_noise: float) -> dict[str, float]:
    perception = DepthPerception(dataclasses.replace(run.configs["perception"], sampling=sampling))  # type: ignore[attr-defined]
    feature = FpfhPcaFeature(run.configs["feature"])  # type: ignore[attr-defined]
    replay = _Replay(still[0])
    noisy = FaultyCamera(replay, FaultConfig(depth_noise_std=depth_noise))  # one seeded noise stream

    def histogram(frame: Frame) -> np.ndarray:
        replay.frame = frame
        f = noisy.capture()
        return feature.histogram(Percept(f, perception(f)))

    h0 = [histogram(f) for f in still]
    hm = [histogram(f) for f in moved]
    noise = float(np.mean([np.linalg.norm(h - h0[0]) for h in h0[1:]]))
    signal = float(np.mean([np.linalg.norm(h - h0[0]) for h in hm]))
    return {"noise": noise, "signal_1cm": signal, "snr": signal / noise if noise > 0 else float("inf")}


class _Replay:
    """A Camera that returns one recorded frame."""

    def __init__(self, frame: Frame) -> None:
        self.frame = frame

    def capture(self) -> Frame:
        return self.frame


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("results/bench/fpfh_noise.json"))
    parser.add_argument("--moves", type=int, default=5)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--depth-noise", type=float, default=0.001)
    args = parser.parse_args()
    results: dict[str, dict[str, dict[str, float]]] = {}
    for name in tqdm(TASKS_000, desc="tasks"):
        still, moved, run = frames_of(name, args.moves, args.frames)
        results[name] = {f"{sampling}, depth noise {noise * 1e3:g} mm": spread(name, run, still, moved, sampling, noise)
                         for sampling in ("random", "stride") for noise in (0.0, args.depth_noise)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    for name, rows in results.items():
        for label, r in rows.items():
            print(f"{name:16s} {label:28s} noise {r['noise']:6.2f}  1 cm signal {r['signal_1cm']:6.2f}  "
                  f"SNR {r['snr']:6.1f}")


if __name__ == "__main__":
    main()
