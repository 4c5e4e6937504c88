"""Occlusion-robust perception on a deforming cloth (issue 9; 000 VI, Fig. 8): the raw, the cpd-tracked
and the graph-tsdf-completed clouds against the ground-truth surface, on the visible and the occluded
parts, frame by frame, and each tracker's time per frame.

cloth-occluded-v0's cloth (``--occluder mask``: 000 Fig. 8's synthetic mask; ``body``: the box) is
swung by its grippers along a smooth seeded path (10 Hz frames, 2048-point clouds), from a start
with its top edge slack (``START``: each gripper 2 cm in from its corner, so the path bends it as
well; the task's own start holds the edge nearly taut for its carried goals). The occluder
stays away for the first ``--clear`` frames (the trackers see the whole cloth once, as the loop's
exploration does), then hides 30 % of the cloth's width, sweeping across it. Errors are distances
(mm) from each cloud point to the cloth's rendered surface (the flex mid-surface moved by its
radius toward the camera, sampled densely); a point is on the occluded part when the occluder hides
where it projects. Coverage: the share of the occluded ground-truth surface with a cloud point
within 5 mm (a cloud that leaves the part out gets no error there, and no coverage). The occluded
part's error is also given by how long the surface under each point has stayed hidden: a point's
nearest ground-truth sample (a material point: the samples lie on a fixed barycentric grid of the
flex's triangles) has been hidden that many frames in a row (``HIDDEN_BINS``; 0: the point lies in
the occluder's shadow but nearest a sample outside it: on the band's rim, or far off the surface). Time per
frame: each tracker's calls in the run (the simulation and the other tracker between them), and
then again on the run's clouds back to back, a fresh tracker alone ("alone": the rate it sustains;
graph-tsdf fuses a cloud in a worker process while it tracks the next).

    python benchmarks/occlusion_tracking.py [--frames 150] [--seed 0] [--occluder mask] \
        [--out results/bench/occlusion]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402
from tqdm import tqdm  # noqa: E402

from shapeservo.builder import Method, build, resolve  # noqa: E402
from shapeservo.errors import TrackLost  # noqa: E402
from shapeservo.perception.backproject import project  # noqa: E402
from shapeservo.robots.safety import Safety  # noqa: E402
from shapeservo.tracking.cpd_tracker import CPDTracker  # noqa: E402
from shapeservo.tracking.graph_tsdf import GraphTSDFTracker  # noqa: E402

COVERED_M = 0.005
# frames in a row the surface under an occluded point has been hidden, as inclusive ranges (None: no end)
HIDDEN_BINS = ((0, 0), (1, 2), (3, 5), (6, 10), (11, 20), (21, None))
START = "start_inward=0.02"  # the slack start every table in docs/benchmarks.md was measured from
CLOUDS = ("raw", "cpd", "graph-tsdf")
EDGE_MARGIN = 0.1  # less of the cloth's width than this seen beyond the band: it hides a side edge
PLACES = ("inside", "side edge")


def surface_samples(vertices: np.ndarray, triangles: np.ndarray, radius: float, viewpoint: np.ndarray,
                    per_edge: int = 16) -> np.ndarray:
    """(S, 3) points on the mesh ``vertices`` (V, 3), ``triangles`` (T, 3), every triangle sampled on a
    barycentric grid of ``per_edge`` steps and moved by ``radius`` along its normal toward ``viewpoint``."""
    i, j = np.meshgrid(np.arange(per_edge + 1), np.arange(per_edge + 1), indexing="ij")
    keep = i + j <= per_edge
    bary = np.c_[i[keep], j[keep], per_edge - i[keep] - j[keep]] / per_edge  # (B, 3)
    corners = vertices[triangles]  # (T, 3, 3)
    points = np.einsum("bc,tcd->tbd", bary, corners)  # (T, B, 3)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    facing = np.sign(np.einsum("td,td->t", normal, viewpoint - corners.mean(axis=1)))
    return (points + (radius * facing)[:, None, None] * normal[:, None, :]).reshape(-1, 3)


def hidden(points: np.ndarray, occluder: Any, camera: Any, t: float) -> np.ndarray:
    """(N,) whether the occluder hides where each of ``points`` (N, 3) projects at time ``t``."""
    u, v, _ = project(points, camera.intrinsics, camera.pose())
    band = occluder.band
    return (np.abs(u - occluder.centre(t)) <= band.width / 2) & (v >= band.v_low - 2) & (v <= band.v_high + 2)


def band_margin(truth: np.ndarray, occluder: Any, camera: Any, t: float) -> float:
    """The cloth seen beyond the occluder's band on its nearer side at time ``t``, as a share of the
    cloth's width in the image (its ground-truth samples ``truth`` (S, 3), leftmost to rightmost):
    0 when the band reaches a side edge, negative past it."""
    u = project(truth, camera.intrinsics, camera.pose())[0]
    half = occluder.band.width / 2
    centre = occluder.centre(t)
    return float(min(centre - half - u.min(), u.max() - centre - half) / (u.max() - u.min()))


def band_place(margin: float) -> str:
    """"side edge" when less than EDGE_MARGIN of the cloth's width is seen beyond the band on its
    nearer side (the hidden part then reaches, or nearly reaches, a free side of the cloth, where
    the tracker can only extrapolate), else "inside" (seen cloth on both sides of the band)."""
    return "side edge" if margin < EDGE_MARGIN else "inside"


def bin_label(low: int, high: int | None) -> str:
    """The name of a ``HIDDEN_BINS`` range: "0", "1-2", ..., "21+"."""
    return f"{low}+" if high is None else (f"{low}" if low == high else f"{low}-{high}")


def by_time_hidden(distance: np.ndarray, frames_hidden: np.ndarray) -> dict[str, list[float]]:
    """The occluded points' distances (P,) in m to the ground truth and the frames (P,) the surface
    nearest each has been hidden in a row -> {bin label: [sum of the distances in mm, count]} over
    ``HIDDEN_BINS`` (sums, so that frames add up point by point)."""
    out: dict[str, list[float]] = {}
    for low, high in HIDDEN_BINS:
        inside = (frames_hidden >= low) & (frames_hidden <= (np.inf if high is None else high))
        out[bin_label(low, high)] = [float(distance[inside].sum() * 1e3), int(inside.sum())]
    return out


def count_hidden(previous: np.ndarray | None, hidden_now: np.ndarray) -> np.ndarray:
    """(S,) frames in a row each ground-truth sample has been hidden, this frame counted: the last
    frame's counts ``previous`` (S,) (None before the first frame) plus one where ``hidden_now`` (S,),
    0 where the sample is seen."""
    return np.where(hidden_now, (0 if previous is None else previous) + 1, 0)


def path(frames: int, dt: float, speed: float, seed: int) -> np.ndarray:
    """(frames, 6) gripper velocities: a seeded sum of two sines per axis, at most ``speed`` m/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None] * dt
    f, phase = rng.uniform(0.05, 0.2, (2, 6)), rng.uniform(0, 2 * np.pi, (2, 6))
    u = np.sin(2 * np.pi * f[0] * t + phase[0]) + 0.5 * np.sin(2 * np.pi * f[1] * t + phase[1])
    u[:, 3:] *= -1  # the grippers swing in opposite phases: the cloth bends and twists
    return speed * u / 1.5


class Scene(NamedTuple):  # not a dataclass: tests load this file by path, outside sys.modules
    """The run's built task (its ground truth), camera and occluder, the cloth's triangles (T, 3)
    and radius m, and the resolved run."""

    task: Any
    camera: Any
    occluder: Any
    triangles: np.ndarray
    radius: float
    resolved: Any


def occluded_frames(frames: int, clear: int, seed: int, occluder: str,
                    speed: float) -> Iterator[tuple[Scene, int, Any, Any]]:
    """cloth-occluded-v0 from the slack ``START`` moved along ``path``: per frame k (scene, k, the
    camera's frame, the perception's cloud), the occluder out from frame ``clear`` on; the grippers
    take the frame's step once the caller has read it. The task is closed on every exit."""
    resolved = resolve("cloth-occluded-v0", Method(), seed, (f"occluder.kind={occluder}", START))
    task = build(resolved, "task")
    perception = build(resolved, "perception")
    try:
        task.reset()
        perception.reset(task.object_info)
        robot, camera = Safety(task.robot), task.camera
        scene = Scene(task, camera, camera.occluder, task.world.flex_triangles(0), task.config.object.radius, resolved)
        dt = 1.0 / resolved.configs["loop"].rate_hz
        for k, u in enumerate(tqdm(path(frames, dt, speed, seed), desc="frames", unit="frame")):
            scene.occluder.active = k >= clear
            frame = camera.capture()
            yield scene, k, frame, perception(frame)
            robot.apply(u, dt)
    finally:
        task.close()


def run(frames: int, clear: int, seed: int, occluder: str, speed: float) -> dict[str, Any]:
    trackers = {"cpd": CPDTracker(), "graph-tsdf": GraphTSDFTracker()}
    rows: list[dict[str, Any]] = []
    seen = []  # the raw clouds, for the trackers' timing alone
    previous: dict[str, Any] = {}  # the last frame's clouds by name: a tracker missing there lost track (or none yet)
    frames_hidden = None  # (S,) count_hidden's, per ground-truth sample
    for scene, k, frame, cloud in occluded_frames(frames, clear, seed, occluder, speed):
        task, camera, occ, triangles, radius = scene.task, scene.camera, scene.occluder, scene.triangles, scene.radius
        seen.append(cloud)
        clouds, ms = {"raw": cloud.points}, {}
        for name, tracker in trackers.items():
            t0 = time.perf_counter()
            answer = answered(tracker, cloud, restart=name not in previous)  # first frame too
            ms[name] = (time.perf_counter() - t0) * 1e3
            if answer is not None:
                clouds[name] = answer.points
        previous = clouds
        truth = surface_samples(task.ground_truth(), triangles, radius, frame.camera_position)
        truth_hidden = hidden(truth, occ, camera, frame.stamp) if occ.active else np.zeros(len(truth), bool)
        frames_hidden = count_hidden(frames_hidden, truth_hidden)
        tree = cKDTree(truth)
        row: dict[str, Any] = {"frame": k, "t": frame.stamp, "occluded": bool(occ.active), "ms": ms,
                               "points": {n: len(c) for n, c in clouds.items()},
                               "band_margin": band_margin(truth, occ, camera, frame.stamp)}
        for name in CLOUDS:
            if name not in clouds:  # the tracker lost the cloth on this frame: no cloud, no error
                row[name] = {"visible_mm": None, "occluded_mm": None, "all_mm": None, "occluded_coverage": None,
                             "lost": True}
                continue
            points = clouds[name]
            d, nearest = tree.query(points)
            part = hidden(points, occ, camera, frame.stamp) if occ.active else np.zeros(len(points), bool)
            reach = cKDTree(points).query(truth[truth_hidden])[0] if truth_hidden.any() else np.zeros(0)
            row[name] = {"visible_mm": float(d[~part].mean() * 1e3) if (~part).any() else None,
                         "occluded_mm": float(d[part].mean() * 1e3) if part.any() else None,
                         "all_mm": float(d.mean() * 1e3),
                         "occluded_coverage": float((reach < COVERED_M).mean()) if len(reach) else None,
                         "occluded_by_frames_hidden": by_time_hidden(d[part], frames_hidden[nearest[part]])}
        rows.append(row)
    alone = {name: alone_ms(type(tracker), seen) for name, tracker in trackers.items()}
    return {"frames": rows, "seed": seed, "occluder": occluder, "clear_frames": clear, "alone_ms": alone,
            "perception_points": scene.resolved.configs["perception"].num_points}


def answered(tracker: Any, cloud: Any, restart: bool) -> Any:
    """``tracker``'s answer to ``cloud``, after a reset on it when ``restart`` (the first frame, or
    the one after a lost track: the loop starts a tracker over so); None when it loses track."""
    try:
        if restart:
            tracker.reset(cloud)
        return tracker(cloud)
    except TrackLost:
        return None


def alone_ms(tracker_class: type, clouds: list[Any]) -> list[float]:
    """ms of each call but the first of a fresh ``tracker_class()`` answering ``clouds`` back to back
    (started over after a lost track, as in the run)."""
    tracker = tracker_class()
    out, restart = [], True
    for cloud in clouds:
        t0 = time.perf_counter()
        restart = answered(tracker, cloud, restart) is None
        out.append((time.perf_counter() - t0) * 1e3)
    return out[1:]


def summary(result: dict[str, Any]) -> dict[str, Any]:
    """Per cloud: the mean over the occluded frames of each error and coverage; per tracker its
    median and p95 time per frame in the run and alone, the frames per second of its median alone,
    and the frames on which it lost track (no cloud; it starts over on the next); per cloud the
    occluded error by frames hidden (``by_time_hidden``), the mean over every occluded point of every
    frame in each bin (points, not frames, weigh alike) and the bin's share of those points; and the
    occluded error's mean over the frames whose band lies inside the cloth and over those whose band
    hides a side edge (``band_place``), with their numbers of frames."""
    rows = [r for r in result["frames"] if r["occluded"]]
    out: dict[str, Any] = {"occluded_frames": len(rows)}
    for name in CLOUDS:
        values = {key: [r[name][key] for r in rows if r[name][key] is not None]
                  for key in ("visible_mm", "occluded_mm", "occluded_coverage")}
        out[name] = {key: (float(np.mean(v)) if v else None) for key, v in values.items()}
        out[name]["occluded_mm_p95_over_frames"] = (float(np.percentile(values["occluded_mm"], 95))
                                                    if values["occluded_mm"] else None)
        per_frame = [[r[name]["occluded_by_frames_hidden"][bin_label(*b)] for b in HIDDEN_BINS]
                     for r in rows if "occluded_by_frames_hidden" in r[name]]
        totals = np.sum(np.reshape(per_frame, (-1, len(HIDDEN_BINS), 2)), axis=0)
        points = totals[:, 1].sum()
        placed = [(band_place(r["band_margin"]), r[name]["occluded_mm"]) for r in rows
                  if r.get("band_margin") is not None and r[name]["occluded_mm"] is not None]
        places = {p: [mm for place, mm in placed if place == p] for p in PLACES}
        out[name]["occluded_mm_by_band_place"] = {p: (float(np.mean(v)) if v else None) for p, v in places.items()}
        out[name]["occluded_frames_by_band_place"] = {p: len(v) for p, v in places.items()}
        out[name]["occluded_mm_by_frames_hidden"] = {
            bin_label(*b): (float(mm / n) if n else None) for b, (mm, n) in zip(HIDDEN_BINS, totals)}
        out[name]["occluded_share_by_frames_hidden"] = {
            bin_label(*b): (float(n / points) if points else None) for b, (_, n) in zip(HIDDEN_BINS, totals)}
    for name in ("cpd", "graph-tsdf"):
        ms = np.array([r["ms"][name] for r in result["frames"][1:]])
        alone = np.array(result["alone_ms"][name])
        out[name].update(ms_p50=float(np.median(ms)), ms_p95=float(np.percentile(ms, 95)),
                         alone_ms_p50=float(np.median(alone)), alone_ms_p95=float(np.percentile(alone, 95)),
                         fps_p50=float(1e3 / np.median(alone)),
                         lost_frames=sum(bool(r[name].get("lost")) for r in result["frames"]))
    return out


def figure(result: dict[str, Any], path: Path) -> None:
    """000 Fig. 8's bottom row: each cloud's error against the frame, on the visible and occluded
    parts; then the occluded part's error by how long its surface has been hidden (the summary's)."""
    rows = result["frames"]
    frame = [r["frame"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8), sharey=True)
    labels = [bin_label(*b) for b in HIDDEN_BINS]
    for i, name in enumerate(CLOUDS[1:], start=1):  # the raw cloud has no occluded part (a stray point or two)
        means = result["summary"][name]["occluded_mm_by_frames_hidden"]
        heights = [np.nan if means[b] is None else means[b] for b in labels]
        axes[2].bar(np.arange(len(labels)) + (i - 1.5) * 0.4, heights, width=0.4, color=f"C{i}", label=name)
    axes[2].set(title="occluded part, by frames hidden", xticks=np.arange(len(labels)), xticklabels=labels,
                xlabel="frames the surface has been hidden in a row")
    for ax, key, title in zip(axes, ("visible_mm", "occluded_mm"), ("visible part", "occluded part")):
        for name in CLOUDS:
            ax.plot(frame, [np.nan if r[name][key] is None else r[name][key] for r in rows], label=name)
        ax.axvline(result["clear_frames"], color="0.5", ls=":", lw=1)
        ax.set(title=title, xlabel="frame (10 Hz)")
    axes[0].set_ylabel("mean distance to the ground-truth surface [mm]")
    axes[1].legend()
    fig.suptitle(f"cloth-occluded-v0, {result['occluder']} occluder from frame {result['clear_frames']}, "
                 f"seed {result['seed']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--clear", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--occluder", default="mask", choices=("mask", "body"))
    parser.add_argument("--speed", type=float, default=0.03, help="m/s, the grippers' top speed on the path")
    parser.add_argument("--out", type=Path, default=Path("results/bench/occlusion"))
    args = parser.parse_args()
    result = run(args.frames, args.clear, args.seed, args.occluder, args.speed)
    result["summary"] = summary(result)
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"{args.occluder}_seed{args.seed}"
    (args.out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    figure(result, args.out / f"{name}.png")
    print(json.dumps(result["summary"], indent=2))


if __name__ == "__main__":
    main()
