"""Where graph-tsdf's error on the occluded part comes from (issue 9): the deformation graph alone
(``tracking/graph.py`` with graph-tsdf's settings, no fusion) on benchmarks/occlusion_tracking.py's
run, its correspondences and its reference swapped for ground truth one at a time.

Variants (``--variants``, comma-separated), all fitted frame by frame from the first frame on:
  oracle          reference: the cloth's material points (a barycentric grid of the flex's
                  triangles, on the rendered surface); live: the same points now, each paired with
                  itself where the occluder does not hide it (exact correspondences)
  nearest-truth   the same reference and live points, paired by nearest neighbours
  nearest-cloud   the same reference, the perception's cloud as the live points (nearest neighbours)
  cloud-<mm>      the first cloud thinned to one point per <mm> mm cell as the reference (cloud-0:
                  unthinned; cloud-6 is what graph-tsdf starts from), the perception's clouds live
  graph-tsdf[:k=v;...]  the whole tracker (fusion included) with GraphTSDFConfig fields set, e.g.
                  graph-tsdf:track_voxel=0.004 or graph-tsdf:graph.lambda_reg=0.5
Error ("occluded", mm): over the occluded frames, the mean distance to the ground-truth surface of
the points that project into the occluder's band (the tracked reference's points; for graph-tsdf
its answer's), as occlusion_tracking.py measures it, so that graph-tsdf's number here equals its
occluded error there. For the variants with the material reference also "material" (mm): the
distance of every hidden material point's tracked position from where it is.

    python benchmarks/graph_reference_probe.py --seed 0 --occluder mask \
        [--variants oracle,nearest-truth,nearest-cloud,cloud-6,cloud-0,graph-tsdf] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
import occlusion_tracking as ot  # noqa: E402

from shapeservo.cloud_ops import estimate_normals, voxel_downsample  # noqa: E402
from shapeservo.errors import TrackLost  # noqa: E402
from shapeservo.tracking.graph import GraphTracker  # noqa: E402
from shapeservo.tracking.graph_tsdf import GraphTSDFConfig, GraphTSDFTracker  # noqa: E402

MATERIAL_PER_EDGE = 6  # material points per triangle edge (a 3.5 cm grid: about 6 mm apart)


class _Identity:
    """A stand-in for the live cloud's cKDTree that pairs live point i with reference point i
    where ``seen`` (the oracle's exact correspondences) and leaves the others unpaired."""

    def __init__(self, seen: np.ndarray) -> None:
        self.n, self.seen = len(seen), seen

    def query(self, points: np.ndarray, distance_upper_bound: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        return np.where(self.seen, 0.0, np.inf), np.arange(self.n)


def material_points(vertices: np.ndarray, triangles: np.ndarray, radius: float,
                    viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) material points on the rendered surface (``ot.surface_samples``) and (P, 3) their
    triangles' unit normals facing ``viewpoint``."""
    points = ot.surface_samples(vertices, triangles, radius, viewpoint, MATERIAL_PER_EDGE)
    corners = vertices[triangles]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normal *= np.sign(np.einsum("td,td->t", normal, viewpoint - corners.mean(axis=1)))[:, None]
    return points, np.repeat(normal, len(points) // len(triangles), axis=0)


def tsdf_config(variant: str) -> GraphTSDFConfig:
    """``graph-tsdf:a=1;graph.b=2`` -> GraphTSDFConfig with those fields (numbers) set."""
    cfg = GraphTSDFConfig()
    for item in filter(None, variant.partition(":")[2].split(";")):
        key, value = item.split("=")
        number = float(value) if any(c in value for c in ".e") else int(value)
        if key.startswith("graph."):
            cfg = dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, **{key[6:]: number}))
        else:
            cfg = dataclasses.replace(cfg, **{key: number})
    return cfg


def run(seed: int, occluder: str, variants: list[str], frames: int, clear: int, speed: float) -> dict[str, Any]:
    graph_cfg, tsdf = GraphTSDFConfig().graph, GraphTSDFConfig()
    graphs = {v: GraphTracker(graph_cfg) for v in variants if not v.startswith("graph-tsdf")}
    full = {v: GraphTSDFTracker(tsdf_config(v)) for v in variants if v.startswith("graph-tsdf")}
    errors: dict[str, dict[str, list[float]]] = {v: {"occluded": [], "material": []} for v in variants}
    ms: dict[str, list[float]] = {v: [] for v in full}
    lost = {v: 0 for v in variants}
    for scene, k, frame, cloud in ot.occluded_frames(frames, clear, seed, occluder, speed):
        occ, camera, viewpoint = scene.occluder, scene.camera, frame.camera_position
        vertices = scene.task.ground_truth()
        material, normals = material_points(vertices, scene.triangles, scene.radius, viewpoint)
        hidden = ot.hidden(material, occ, camera, frame.stamp) if occ.active else np.zeros(len(material), bool)
        truth = cKDTree(ot.surface_samples(vertices, scene.triangles, scene.radius, viewpoint))

        def record(name: str, points: np.ndarray, stamp: float = frame.stamp, truth: cKDTree = truth,
                   occ: Any = occ, camera: Any = camera) -> None:
            """The occluded error of ``points`` (P, 3), when the occluder is out and covers some."""
            band = ot.hidden(points, occ, camera, stamp) if occ.active else np.zeros(len(points), bool)
            if band.any():
                errors[name]["occluded"].append(float(truth.query(points[band])[0].mean() * 1e3))

        for name, tracker in full.items():
            if k == 0:
                tracker.reset(cloud)
            t0 = time.perf_counter()
            answer = tracker(cloud).points
            ms[name].append((time.perf_counter() - t0) * 1e3)
            record(name, answer)
        cloud_normals = estimate_normals(cloud.points, tsdf.normal_radius, tsdf.normal_neighbours, viewpoint)
        for name, tracker in graphs.items():
            if k == 0:
                voxel = float(name.partition("-")[2]) / 1e3 if name.startswith("cloud-") else None
                tracker.reset(material if voxel is None else
                              voxel_downsample(cloud.points, voxel) if voxel > 0 else cloud.points)
            try:
                if name == "oracle":
                    fit = tracker.fit(material, normals, tree=_Identity(~hidden))
                elif name == "nearest-truth":
                    fit = tracker.fit(material[~hidden], normals[~hidden])
                else:
                    fit = tracker.fit(cloud.points, cloud_normals)
            except TrackLost:
                lost[name] += 1
                continue
            record(name, fit.warped)
            if not name.startswith("cloud-") and hidden.any():
                errors[name]["material"].append(
                    float(np.linalg.norm(fit.warped[hidden] - material[hidden], axis=1).mean() * 1e3))
    out: dict[str, Any] = {"seed": seed, "occluder": occluder, "frames": frames}
    for name in variants:
        out[name] = {key: round(float(np.mean(v)), 2) for key, v in errors[name].items() if v}
        out[name]["lost_frames"] = lost[name]
        if name in ms:
            out[name]["ms_p50_in_run"] = round(float(np.median(ms[name][1:])), 1)
        elif name in graphs:
            out[name]["reference_points"] = len(graphs[name].reference)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--occluder", default="mask", choices=("mask", "body"))
    parser.add_argument("--variants", default="oracle,nearest-truth,nearest-cloud,cloud-6,cloud-0,graph-tsdf")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--clear", type=int, default=10)
    parser.add_argument("--speed", type=float, default=0.03)
    parser.add_argument("--out", type=Path, default=None, help="a JSON file for the result")
    args = parser.parse_args()
    result = run(args.seed, args.occluder, args.variants.split(","), args.frames, args.clear, args.speed)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
