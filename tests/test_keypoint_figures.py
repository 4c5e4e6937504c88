"""Figures of keypoint episodes (001 Figs. 12-24) and benchmarks/paper001_figures.py on a fake bench folder."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from shapeservo.bench.report import COLUMNS, write_csv
from shapeservo.errors import BadInput
from shapeservo.metrics import funnel_violations
from shapeservo.types import EpisodeLog
from shapeservo.viz.bench_figures import band_on_grid
from shapeservo.viz.keypoint_figures import (
    outside_funnel,
    plot_control_inputs,
    plot_funnel_errors,
    plot_keypoint_paths,
    plot_total_error_comparison,
)
from tests.conftest import benchmark_module

PNG = b"\x89PNG\r\n\x1a\n"
START = np.array([0.10, 0.00, 0.80, -0.10, 0.05, 0.82])  # 2 keypoints (m)
GOAL = np.array([0.12, 0.03, 0.78, -0.06, 0.05, 0.85])


def linear_episode(ticks: int = 11) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """t (T,) over 1 s and s (T, 6): 2 keypoints moving in straight lines from START to GOAL; the
    funnel (T, 2, 6) +-(|e(0)| + 5 mm), constant, so it holds every tick."""
    t = np.linspace(0.0, 1.0, ticks)
    s = START + (GOAL - START) * t[:, None]
    radius = np.abs(START - GOAL) + 0.005
    funnel = np.broadcast_to(np.stack([-radius, radius]), (ticks, 2, 6)).copy()
    return t, s, funnel


def assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == PNG and path.stat().st_size > 1000


def figures_script() -> ModuleType:
    """benchmarks/paper001_figures.py."""
    return benchmark_module("paper001_figures")


def test_outside_funnel_marks_exactly_the_ticks_at_or_past_a_bound() -> None:
    t, s, funnel = linear_episode()
    e = s - GOAL
    funnel[4, 1, 2] = e[4, 2] - 0.001  # tick 4, keypoint 1's z: past its upper bound
    funnel[7, 0, 4] = e[7, 4]  # tick 7, keypoint 2's y: on its lower bound (the bounds are strict)
    s[9] = np.nan  # a tick without a reading is never outside
    funnel[9, 1, 0] = -1.0
    mask = outside_funnel(s - GOAL, funnel)
    expected = np.zeros((len(t), 6), dtype=bool)
    expected[4, 2] = expected[7, 4] = True
    np.testing.assert_array_equal(mask, expected)
    log = EpisodeLog(t=t, s=s, s_goal=GOAL, q=np.zeros((len(t), 6)), u=np.zeros((len(t), 6)),
                     gt_error=np.zeros(len(t)), latency_ms={}, funnel=funnel)
    assert funnel_violations(log) == int(mask.any(axis=1).sum()) == 2


def test_band_on_grid_holds_early_stops_and_means_on_the_longest_times() -> None:
    band = band_on_grid([
        (np.array([0.0, 1.0, 2.0, 3.0]), np.array([4.0, 3.0, 2.0, 1.0])),
        (np.array([0.0, 1.0]), np.array([2.0, 0.0])),  # stopped early: keeps 0.0
        (np.array([0.0, 1.5, 3.0]), np.array([0.0, 3.0, np.nan])),  # interpolated; the NaN left out
    ])
    assert band is not None and band.n == 3
    np.testing.assert_array_equal(band.grid, [0.0, 1.0, 2.0, 3.0])
    third = np.array([0.0, 2.0, 3.0, 3.0])
    np.testing.assert_allclose(band.mean, (np.array([4.0, 3.0, 2.0, 1.0]) + [2.0, 0.0, 0.0, 0.0] + third) / 3)
    np.testing.assert_allclose(band.low, [0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(band.high, [4.0, 3.0, 3.0, 3.0])
    assert band_on_grid([(np.array([0.0]), np.array([np.nan]))]) is None
    assert band_on_grid([]) is None


def test_each_figure_writes_a_png(tmp_path: Path) -> None:
    t, s, funnel = linear_episode()
    funnel[4, 1, 2] = (s - GOAL)[4, 2] - 0.001
    u = np.sin(t[:, None] + np.arange(6))
    assert_png(plot_keypoint_paths(t, s, GOAL, tmp_path / "paths.png", title="two keypoints"))
    assert_png(plot_funnel_errors(t, s, GOAL, funnel, tmp_path / "funnel.png", title="two keypoints"))
    assert_png(plot_control_inputs(t, u, tmp_path / "u.png", "inputs", labels=[f"q{i}" for i in range(6)]))
    total = np.linalg.norm(s - GOAL, axis=1)
    curves = {"fuzzy": [(t, total), (t[:6], total[:6] * 1.2)], "broyden": [(t, total * 2)], "enn": []}
    assert_png(plot_total_error_comparison(curves, tmp_path / "total.png", title="compared"))


def test_bad_shapes_are_refused(tmp_path: Path) -> None:
    t, s, funnel = linear_episode()
    with pytest.raises(BadInput, match="3-d keypoints"):
        plot_keypoint_paths(t, s[:, :5], GOAL[:5], tmp_path / "x.png")
    with pytest.raises(BadInput, match="s: expected shape"):
        plot_keypoint_paths(t[:-1], s, GOAL, tmp_path / "x.png")
    with pytest.raises(BadInput, match="funnel"):
        plot_funnel_errors(t, s, GOAL, funnel[:, 0], tmp_path / "x.png")
    with pytest.raises(BadInput, match="funnel"):
        outside_funnel(s - GOAL, funnel[:-1])
    with pytest.raises(BadInput, match="labels"):
        plot_control_inputs(t, np.zeros((len(t), 6)), tmp_path / "x.png", labels=["a", "b"])
    with pytest.raises(BadInput, match="u: expected shape"):
        plot_control_inputs(t, np.zeros((len(t) + 1, 6)), tmp_path / "x.png")
    with pytest.raises(BadInput, match="episode 0 value"):
        band_on_grid([(t, t[:-1])])
    assert not list(tmp_path.iterdir())


def fake_bench(root: Path) -> None:
    """A bench folder of sponge-shape-v0: fuzzy and broyden with ppc (funnels recorded), seeds 0
    and 1, broyden's seed 1 stopped early; broyden with gain-servo (no funnel), seed 1."""
    t, s, funnel = linear_episode()
    rows = []
    for model, controller, seed, ticks in (("fuzzy", "ppc", 0, 11), ("fuzzy", "ppc", 1, 11),
                                           ("broyden", "ppc", 0, 11), ("broyden", "ppc", 1, 6),
                                           ("broyden", "gain-servo", 1, 11)):
        folder = root / "sponge-shape-v0" / f"{model}+keypoints-oracle+{controller}" / f"seed{seed}"
        folder.mkdir(parents=True)
        arrays = {"t": t[:ticks], "s": s[:ticks] + 0.001 * seed, "s_goal": GOAL, "q": np.zeros((ticks, 6)),
                  "u": np.full((ticks, 6), 0.01), "gt_error": np.full(ticks, 0.01)}
        if controller == "ppc":
            arrays["funnel"] = funnel[:ticks]
        np.savez_compressed(folder / "trajectory.npz", **arrays)
        row = dict.fromkeys(COLUMNS)
        row.update(task="sponge-shape-v0", model=model, feature="keypoints-oracle", controller=controller, seed=seed,
                   success=True, steady_state_total_point_error_m=0.002, funnel_violations=0)
        rows.append(row)
    write_csv(rows, root / "results.csv")


def test_paper001_figures_script_writes_every_figure_and_its_index(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    fake_bench(tmp_path / "bench")
    out = tmp_path / "figures"
    figures_script().main([str(tmp_path / "bench"), "--out", str(out)])
    task = out / "sponge-shape-v0"
    names = ("keypoint_paths", "funnel_errors", "control_inputs", "total_error")
    for name in names:
        assert_png(task / f"{name}.png")
    index = json.loads((out / "index.json").read_text())
    entry = index["tasks"]["sponge-shape-v0"]
    assert entry["seed"] == 0 and entry["skipped"] == []
    assert entry["files"] == {name: str(task / f"{name}.png") for name in names}
    assert entry["episodes"] == {"fuzzy+keypoints-oracle+ppc": 2, "broyden+keypoints-oracle+ppc": 2,
                                 "broyden+keypoints-oracle+gain-servo": 1}
    assert f"wrote {task / 'funnel_errors.png'}" in capsys.readouterr().out


def test_paper001_figures_script_skips_the_funnel_figure_without_funnel_data(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fake_bench(tmp_path / "bench")
    out = tmp_path / "figures"
    figures_script().main([str(tmp_path / "bench"), "--out", str(out),
                           "--method", "broyden+keypoints-oracle+gain-servo", "--tasks", "sponge-shape-v0"])
    task = out / "sponge-shape-v0"
    assert sorted(p.name for p in task.iterdir()) == ["control_inputs.png", "keypoint_paths.png", "total_error.png"]
    entry = json.loads((out / "index.json").read_text())["tasks"]["sponge-shape-v0"]
    assert entry["seed"] == 1 and len(entry["skipped"]) == 1 and "no funnel" in entry["skipped"][0]
    assert "skip: sponge-shape-v0: broyden+keypoints-oracle+gain-servo seed 1 recorded no funnel" in (
        capsys.readouterr().out)


def test_the_tracked_keypoint_table_counts_every_episode_over_the_ones_that_have_each_value(tmp_path) -> None:
    """benchmarks/paper001_tracked_table.py on a sweep folder: a success (2 violations, 4 mm at the
    end), a timeout without a funnel reading and an episode that raised before its metrics.json
    (only results.csv has it): 1/3, violations and errors over the episodes that have them, the
    crashed seed among the failures; a stale results.csv row and two episodes whose settings could
    not run are left out; no episode with a value gives "-", never nan."""
    table = benchmark_module("paper001_tracked_table")
    method = {"task": "sponge-shape-v0", "model": "fuzzy", "feature": "keypoints-learned", "controller": "ppc",
              "tracker": None}
    folder = tmp_path / "sponge-shape-v0" / "fuzzy+keypoints-learned+ppc"
    for seed, success, violations, gt in ((0, True, 2, 0.004), (1, False, None, 0.010)):
        (folder / f"seed{seed}").mkdir(parents=True)
        metrics = {**method, "seed": seed, "success": success, "settling_time_s": 5.0 if success else None,
                   "final_gt_error_m": gt, "steady_state_total_point_error_m": gt,
                   "latency_ms": {"feature": {"p95": 8.0}},
                   **({} if violations is None else {"funnel_violations": violations})}
        (folder / f"seed{seed}" / "metrics.json").write_text(json.dumps(metrics))
    (tmp_path / "results.csv").write_text(
        "task,model,feature,controller,tracker,seed,success,failure_reason,ticks\n"
        "sponge-shape-v0,fuzzy,keypoints-learned,ppc,,0,True,,100\n"
        "sponge-shape-v0,fuzzy,keypoints-learned,ppc,,1,False,timeout,600\n"
        "sponge-shape-v0,fuzzy,keypoints-learned,ppc,,2,False,episode: RuntimeError: a bug,\n"
        "sponge-shape-v0,fuzzy,keypoints-learned,ppc,,3,False,timeout,600\n"  # a stale row: its folder cleared
        "sponge-shape-v0,fuzzy,keypoints-learned,ppc,,4,False,servo/feature: NotFitted: no weights,0\n")
    (folder / "seed5").mkdir()  # settings that could not run: no result
    (folder / "seed5" / "metrics.json").write_text(json.dumps(
        {**method, "seed": 5, "success": False, "ticks": 0, "failure_reason": "setup/feature: ConfigError: x"}))
    episodes = list(table.episodes_of(tmp_path).values())
    line = table.row("sponge-shape-v0", "fuzzy", episodes)
    assert line.startswith("| sponge-shape-v0 | fuzzy | 1/3 | 5.00 ± 0.00 | 7.00 ± 3.00 (n=2) |")
    assert "| 7.00 ± 3.00 (n=2) (max 10.0) | 2 (max 2) | 8 | 1,2 |" in line
    crashed = [m for m in episodes if m["seed"] == 2]
    assert table.row("sponge-shape-v0", "fuzzy", crashed) == (
        "| sponge-shape-v0 | fuzzy | 0/1 | - (n=0) | - (n=0) | - (n=0) | - | - | 2 |")
