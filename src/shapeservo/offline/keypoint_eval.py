"""A trained keypoint detector scored against the simulator's ground truth (001 V-C shows only
pictures; these are the numbers behind them).

- Semantic consistency: where on the material each keypoint lies in every frame of held-out
  sequences (``offline.material.material_coordinates``: the keypoint mapped through the local
  deformed-to-rest map of the object's mesh onto the object at its start); a keypoint's drift is
  its mean distance on the material from its mean material position over the sequence (m).
  ``drift_m`` averages every keypoint and sequence, ``drift_selected_m`` the a the servo uses.
  What a servo needs most is that a keypoint marks the same material at the start and at the goal:
  ``goal_shift_selected_m``, the distance on the material between the chosen keypoints at a
  sequence's first cloud and their mean over its static clouds (at the goal).
- Reconstruction: the Chamfer distance between the decoder's reconstruction and the input cloud,
  the mean of the two directed mean nearest-neighbour distances (m, world units).
- Collapse: how many of the K keypoints lie within ``COLLAPSE_M`` of another one (mean over the
  clouds); softmax keypoints whose weights spread over the whole cloud gather near its centroid.
- Inference time per cloud on this CPU: sampling and grouping plus the encoder, what the servo
  runs (ms, median and 95th percentile).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from shapeservo.distances import chamfer_distance
from shapeservo.errors import BadInput
from shapeservo.features.keypoints_learned import Detector
from shapeservo.offline.keypoint_dataset import KeypointDataset
from shapeservo.offline.material import drift, material_coordinates
from shapeservo.viz.keypoint_figures import plot_keypoints_on_clouds

COLLAPSE_M = 0.005


def collapsed(keypoints: np.ndarray, within: float = COLLAPSE_M) -> int:
    """How many of ``keypoints`` (K, 3) have another keypoint within ``within`` (m)."""
    gaps = np.linalg.norm(keypoints[:, None] - keypoints[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    return int(np.sum(gaps.min(axis=1) < within))


def detector_for(weights: Path, data: KeypointDataset) -> Detector:
    """The detector of file ``weights``; BadInput when it was trained on another task than ``data``
    was recorded on (a file that names no task is taken as it is)."""
    detector = Detector(Path(weights))
    if detector.task is not None and detector.task != data.task:
        raise BadInput(f"{weights}: a detector trained on {detector.task}, and {data.path} holds sequences of "
                       f"{data.task}; score it on sequences of {detector.task}")
    return detector


def evaluate(detector: Detector, data: KeypointDataset, progress: bool = True) -> dict[str, Any]:
    """The scores above for ``detector`` (``detector_for``: of ``data``'s task) on every sequence
    of ``data``, a progress bar over its clouds unless ``progress`` is False."""
    drifts, chamfers, times, collapses, shifts = [], [], [], [], []
    with tqdm(total=data.num_clouds, desc="eval-keypoints", unit="cloud", disable=not progress) as bar:
        for seq in data.sequences:
            material = []
            for points, vertices in zip(seq.points, seq.vertices):
                bar.update()
                t0 = time.perf_counter()
                detector.keypoints(points)
                times.append((time.perf_counter() - t0) * 1e3)
                keypoints, reconstruction = detector(points)
                chamfers.append(chamfer_distance(reconstruction, points))
                collapses.append(collapsed(keypoints))
                material.append(material_coordinates(keypoints, vertices, seq.rest_vertices))
            drifts.append(drift(np.asarray(material)))
            at_goal = np.asarray(material)[seq.static].mean(axis=0) if seq.static.any() else material[-1]
            shifts.append(np.linalg.norm(at_goal - material[0], axis=1))
    per_keypoint = np.mean(drifts, axis=0)
    selected = list(detector.selected) or list(range(len(per_keypoint)))
    return {
        "task": data.task, "weights": str(detector.path), "data": str(data.path), "sequences": len(data.sequences),
        "clouds": data.num_clouds, "drift_m": float(np.mean(drifts)), "drift_max_m": float(np.max(drifts)),
        "drift_selected_m": float(np.mean(np.asarray(drifts)[:, selected])),
        "drift_selected_max_m": float(np.max(np.asarray(drifts)[:, selected])),
        "drift_per_keypoint_m": per_keypoint.tolist(), "drift_per_sequence_m": np.mean(drifts, axis=1).tolist(),
        "goal_shift_selected_m": float(np.mean(np.asarray(shifts)[:, selected])),
        "goal_shift_selected_max_m": float(np.max(np.asarray(shifts)[:, selected])),
        "selected": selected, "chamfer_m": float(np.mean(chamfers)), "collapsed": float(np.mean(collapses)),
        "inference_ms": float(np.median(times)), "inference_p95_ms": float(np.percentile(times, 95)),
    }


def plot_sequence(detector: Detector, data: KeypointDataset, path: Path, panels: int = 5) -> Path:
    """001 Fig. 10 on the first sequence of ``data``: ``panels`` clouds from its start to its goal
    with ``detector``'s keypoints drawn on them."""
    seq = data.sequences[0]
    frames = np.unique(np.linspace(0, len(seq.points) - 1, panels).round().astype(int))
    keypoints = np.asarray([detector(seq.points[f])[0] for f in frames])
    labels = [f"frame {f}" + (" (static)" if seq.static[f] else "") for f in frames]
    return plot_keypoints_on_clouds([seq.points[f] for f in frames], keypoints, detector.selected, path, labels,
                                    title=f"{data.task}: learned keypoints along sequence {seq.index}")
