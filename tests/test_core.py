"""Registry, config overrides, types validation and metrics with known answers."""

import numpy as np
import pytest

from shapeservo.bench.runner import Method, resolve
from shapeservo.config import apply_overrides, to_dict
from shapeservo.errors import BadInput, ConfigError, DuplicateName, UnknownName
from shapeservo.metrics import episode_metrics, settling_time, tail_mean
from shapeservo.registry import MODELS, Registry
from shapeservo.tasks.rope_reshape import RopeReshapeConfig
from shapeservo.types import CommandSpace, EpisodeLog, PointCloud


def test_registry_refuses_duplicates_and_suggests_close_names():
    reg = Registry("model")
    reg.register("broyden", dict)
    with pytest.raises(DuplicateName):
        reg.register("broyden", dict)
    with pytest.raises(UnknownName, match="did you mean 'broyden'"):
        reg.factory("broyde")
    assert MODELS.factory("broyden").__name__ == "BroydenJacobian"


def test_overrides_are_typed_and_nested():
    cfg = apply_overrides(RopeReshapeConfig(), ["object.stiffness_scale=0.5", "camera.width=320"])
    assert cfg.object.stiffness_scale == 0.5 and cfg.camera.width == 320
    assert to_dict(cfg)["object"]["stiffness_scale"] == 0.5
    with pytest.raises(ConfigError, match="unknown field"):
        apply_overrides(RopeReshapeConfig(), ["object.stifness=2"])
    with pytest.raises(ConfigError, match="expected a number"):
        apply_overrides(RopeReshapeConfig(), ["object.stiffness_scale=soft"])
    with pytest.raises(BadInput):
        apply_overrides(RopeReshapeConfig(), ["object.stiffness_scale=-1"])


def test_resolve_routes_overrides_to_their_stage():
    run = resolve("rope-reshape-v0", Method(), 3, ["model.step=0.5", "object.stiffness_scale=0.5", "loop.rate_hz=5"])
    assert run.configs["model"].step == 0.5
    assert run.configs["task"].object.stiffness_scale == 0.5
    assert run.configs["loop"].rate_hz == 5.0 and run.configs["loop"].seed == 3
    assert run.as_dict()["config"]["perception"]["seed"] == 3


def test_types_validate_shapes():
    with pytest.raises(BadInput):
        PointCloud(np.zeros((4, 2)))
    with pytest.raises(BadInput):
        PointCloud(np.array([[np.nan, 0, 0]]))
    with pytest.raises(BadInput):
        CommandSpace("v", ("a",), np.array([0.0]), np.array([0.0]), np.array([1.0]))


def test_settling_time_and_tail_mean_known_answers():
    t = np.arange(10.0)
    e = np.array([10, 8, 6, 0.5, 2, 0.5, 0.4, 0.3, 0.2, 0.1])
    assert settling_time(t, e, 1.0) == 5.0
    assert settling_time(t, np.full(10, 3.0), 1.0) is None
    assert tail_mean(t, e, 2.0) == pytest.approx(np.mean([0.2, 0.1]))  # t in (7, 9]


def test_episode_metrics_have_the_required_keys():
    n = 30
    t = np.arange(n) * 0.1
    log = EpisodeLog(t=t, s=np.exp(-t)[:, None] * np.ones((n, 3)), s_goal=np.zeros(3), q=np.zeros((n, 2)),
                     u=np.zeros((n, 2)), gt_error=np.exp(-t) * 0.01,
                     latency_ms={k: np.ones(n) for k in ("perception", "feature", "model", "control")},
                     info={"success_time_s": 1.0, "wall_time_s": 2.0})
    m = episode_metrics(log, 0.1)
    for key in ("success", "failure_reason", "settling_time_s", "steady_state_error_m", "gt_shape_error_m",
                "sim_time_s", "wall_time_s", "latency_ms"):
        assert key in m
    assert m["success"] and m["latency_ms"]["pipeline"]["p95"] == pytest.approx(4.0)
    assert m["sim_time_s"] == pytest.approx(3.0)


def test_rerun_recording_is_written(tmp_path):
    pytest.importorskip("rerun")
    from shapeservo.viz.rerun_log import log_episode

    n = 5
    log = EpisodeLog(t=np.arange(n) * 0.1, s=np.ones((n, 6)), s_goal=np.zeros(6), q=np.zeros((n, 2)),
                     u=np.zeros((n, 2)), gt_error=np.ones(n), latency_ms={})
    assert log_episode(log, tmp_path / "e.rrd").stat().st_size > 1000


def test_presets_become_overrides(tmp_path):
    from shapeservo.config import preset_overrides

    preset = tmp_path / "p.yaml"
    preset.write_text("object:\n  stiffness_scale: 0.5\ncamera:\n  position: [0.0, -1.0, 0.7]\nloop:\n  rate_hz: 5\n")
    items = preset_overrides(preset)
    run = resolve("rope-reshape-v0", Method(), 0, items)
    assert run.configs["task"].object.stiffness_scale == 0.5
    assert run.configs["task"].camera.position == (0.0, -1.0, 0.7)
    assert run.configs["loop"].rate_hz == 5.0
    preset.write_text("object: [unclosed\n")
    with pytest.raises(ConfigError):
        preset_overrides(preset)


def test_shipped_presets_resolve():
    from pathlib import Path

    from shapeservo.config import preset_overrides

    for preset in sorted(Path(__file__).parent.parent.joinpath("configs").glob("*.yaml")):
        resolve("rope-reshape-v0", Method(), 0, preset_overrides(preset))
