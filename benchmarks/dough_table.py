"""The per-seed dough table of docs/benchmarks.md from a bench folder (``shapeservo bench --task
dough-indent-v0 --out DIR``): each episode's metrics.json, distances in mm, forces in N, and a
last line with the means over the seeds that ran.

    python benchmarks/dough_table.py DIR
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

COLUMNS = (("chamfer_m", 1e3), ("chamfer_untouched_m", 1e3), ("hausdorff_m", 1e3), ("hausdorff_untouched_m", 1e3),
           ("force_error_n", 1.0), ("force_point_error_m", 1e3))
HEADER = ("| seed | outcome | Chamfer [mm] | Chamfer untouched [mm] | Hausdorff [mm] | Hausdorff untouched [mm] "
          "| force error [N] | point error [mm] |\n|---|---|---|---|---|---|---|---|")


def cell(value: float | None, scale: float) -> str:
    return "-" if value is None else f"{value * scale:.2f}"


def table(folder: Path) -> str:
    episodes = sorted(folder.glob("*/*/seed*/metrics.json"), key=lambda p: int(p.parent.name[4:]))
    if not episodes:
        raise SystemExit(f"{folder}: no */*/seed*/metrics.json (a `shapeservo bench --out` folder)")
    rows, ran = [HEADER], []
    for path in episodes:
        m = json.loads(path.read_text())
        outcome = "success" if m["success"] else (m["failure_reason"] or "failure")
        rows.append("| " + " | ".join([str(m["seed"]), outcome, *(cell(m.get(k), s) for k, s in COLUMNS)]) + " |")
        if m.get("chamfer_m") is not None:
            ran.append(m)
    means = [cell(sum(m[k] for m in ran) / len(ran) if ran and all(m.get(k) is not None for m in ran) else None, s)
             for k, s in COLUMNS]
    successes = sum(bool(m["success"]) for m in ran)
    rows.append("| mean | " + f"{successes}/{len(episodes)} | " + " | ".join(means) + " |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    print(table(parser.parse_args().folder))


if __name__ == "__main__":
    main()
