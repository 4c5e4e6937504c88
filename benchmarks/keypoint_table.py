"""The learned-keypoint table of docs/benchmarks.md from evaluation folders (``shapeservo
eval-keypoints --out DIR``), each beside the training folder it scored (its ``metrics.json``).

    python benchmarks/keypoint_table.py NAME=EVAL_DIR:TRAIN_DIR [NAME=EVAL_DIR:TRAIN_DIR ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def row(name: str, evaluation: Path, training: Path) -> str:
    r = json.loads((evaluation / "results.json").read_text())
    m = json.loads((training / "metrics.json").read_text())
    cells = [
        name, r["task"], f"{m['epochs_done']}", f"{m['wall_time_s'] / 60:.1f}", f"{m['loss'][-1]:.4f}",
        f"{100 * r['drift_m']:.2f} (max {100 * r['drift_max_m']:.2f})",
        f"{100 * r['drift_selected_m']:.2f} (max {100 * r['drift_selected_max_m']:.2f})",
        f"{100 * r['goal_shift_selected_m']:.2f} (max {100 * r['goal_shift_selected_max_m']:.2f})",
        f"{r['collapsed']:.1f}", f"{1000 * r['chamfer_m']:.1f}", f"{r['inference_ms']:.1f}",
    ]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="NAME=EVAL_DIR:TRAIN_DIR")
    args = parser.parse_args()
    print("| variant | task | epochs | training [min] | final L_all | drift, all K [cm] | drift, the servo's a [cm] "
          "| start-to-goal shift of the a [cm] | keypoints within 5 mm of another | reconstruction Chamfer [mm] "
          "| inference [ms] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for item in args.runs:
        name, _, dirs = item.partition("=")
        evaluation, _, training = dirs.partition(":")
        print(row(name, Path(evaluation), Path(training)))


if __name__ == "__main__":
    main()
