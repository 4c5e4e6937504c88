"""The shapeservo command: listings, typed errors, and a tiny bench end to end."""

import csv
import json
import subprocess
import sys

import pytest
from click.testing import CliRunner

from shapeservo.bench.sweep import parse_seeds
from shapeservo.cli import cli
from tests.conftest import SMALL_SIM


def test_listings():
    runner = CliRunner()
    assert "rope-reshape-v0" in runner.invoke(cli, ["tasks"]).output
    out = runner.invoke(cli, ["methods"]).output
    for name in ("rope-curve", "oracle-vertices", "broyden", "linear", "gain-servo"):
        assert name in out


def test_unknown_names_and_bad_overrides_are_clear_errors():
    for args in (["run", "rope-reshape-v0", "--model", "brodyen"],
                 ["run", "rope-reshape-v0", "--set", "object.stifness=1"]):
        proc = subprocess.run([sys.executable, "-m", "shapeservo.cli", *args], capture_output=True, text=True)
        assert proc.returncode == 2 and proc.stderr.startswith("error:")
    assert "did you mean 'broyden'" in subprocess.run(
        [sys.executable, "-m", "shapeservo.cli", "run", "rope-reshape-v0", "--model", "brodyen"],
        capture_output=True, text=True).stderr


def test_import_stays_light():
    code = "import shapeservo, sys; print([m for m in ('mujoco', 'open3d', 'torch') if m in sys.modules])"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "[]"


def test_parse_seeds():
    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]


@pytest.mark.sim
def test_bench_writes_csv_and_summary(tmp_path):
    sets = [a for s in (*SMALL_SIM, "loop.min_time_s=2.0", "loop.explore_samples=8") for a in ("--set", s)]
    result = CliRunner().invoke(cli, ["bench", "--task", "rope-reshape-v0", "--models", "broyden",
                                      "--feature", "oracle-vertices", "--seeds", "5", "--workers", "1",
                                      "--out", str(tmp_path), *sets])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert len(rows) == 1 and rows[0]["model"] == "broyden" and rows[0]["seed"] == "5"
    assert "| broyden | oracle-vertices | gain-servo |" in (tmp_path / "summary.md").read_text()
    metrics = tmp_path / "rope-reshape-v0" / "broyden+oracle-vertices+gain-servo" / "seed5" / "metrics.json"
    assert set(json.loads(metrics.read_text())["latency_ms"]) >= {"perception", "feature", "model", "control"}
