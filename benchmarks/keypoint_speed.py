"""Keypoint inference per 2048-point cloud on this CPU: 001's WFA network against the same network
with PointNet++ max-pooling (the ablation's plain PointNet++), side by side in one process.

What is timed is what the servo runs per frame (``Detector.keypoints``): the sampling and grouping
indices of the cloud (``prepare``) and the encoder, traced by TorchScript (``traced_encoder``),
beside the eager encoder (``KeypointNet.encode``); the variants alternate cloud by cloud
so that machine load falls on both alike. Weights do not change the time: a trained detector is
timed when ``--weights`` names one (its variant beside an untrained one of the other aggregation),
else two untrained networks of the default config. Clouds: the first ``--clouds`` of a keypoint
dataset (``--data``), else a seeded bent sheet.

    python benchmarks/keypoint_speed.py [--data DIR] [--weights keypoints.pt] [--clouds 200] \
        [--out results/bench/keypoint_speed.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from shapeservo.features.keypoint_net import KeypointNet, KeypointNetConfig, prepare
from shapeservo.features.keypoint_weights import Normalisation
from shapeservo.features.keypoints_learned import Detector, traced_encoder
from shapeservo.offline.keypoint_dataset import load


def sheet(count: int, seed: int) -> list[np.ndarray]:
    """``count`` clouds of 2048 points on a 20 x 10 cm sheet bent by a seeded amount each, normalised."""
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(count):
        u = rng.uniform(-1, 1, size=(2048, 2))
        clouds.append(np.column_stack([u[:, 0], 0.5 * u[:, 1], rng.uniform(0, 0.4) * u[:, 0] ** 2]))
    return clouds


def flat(levels: list[tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
    return [t for level in levels for t in level]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None)
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--clouds", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results/bench/keypoint_speed.json"))
    args = parser.parse_args()
    if args.weights is not None:
        detector = Detector(args.weights)
        cfg, norm = detector.cfg, detector.norm
        nets = {cfg.aggregation: detector.net}
    else:
        cfg, norm, nets = KeypointNetConfig(), None, {}
    torch.manual_seed(args.seed)
    for name in ("wfa", "max"):
        nets.setdefault(name, KeypointNet(dataclasses.replace(cfg, aggregation=name)))
    for net in nets.values():
        net.eval()
    if args.data is not None:
        data = load(args.data)
        clouds = [p for s in data.sequences for p in s.points][: args.clouds]
        norm = norm or Normalisation.of(clouds)
        clouds = [norm.apply(c) for c in clouds]
    else:
        clouds = sheet(args.clouds, args.seed)
    runs = {}
    for name, net in nets.items():
        traced = traced_encoder(net, clouds[0])
        runs[name] = lambda x, net=net, traced=traced: traced(x, *flat(prepare(x.numpy()[0], net.cfg)))
        runs[f"{name}_eager"] = lambda x, net=net: net.encode(x, prepare(x.numpy()[0], net.cfg))
    times: dict[str, list[float]] = {name: [] for name in runs}
    with torch.no_grad():
        for cloud in tqdm(clouds, desc="keypoint inference", unit="cloud"):
            for name, run in runs.items():
                t0 = time.perf_counter()
                run(torch.as_tensor(cloud, dtype=torch.float32)[None])
                times[name].append((time.perf_counter() - t0) * 1e3)
    result = {
        "clouds": len(clouds), "points": int(len(clouds[0])), "torch_threads": torch.get_num_threads(),
        "trained": str(args.weights) if args.weights else None, "config": dataclasses.asdict(cfg),
        **{f"{name}_ms": {"median": float(np.median(t)), "p95": float(np.percentile(t, 95))}
           for name, t in times.items()},
        "wfa_over_max": float(np.median(times["wfa"]) / np.median(times["max"])),
        "traced_over_eager": float(np.median(times["wfa"]) / np.median(times["wfa_eager"])),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result.items() if k != "config"}, indent=2))


if __name__ == "__main__":
    main()
