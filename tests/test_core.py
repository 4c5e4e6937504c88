"""Registry, config overrides, types validation and metrics with known answers."""

import dataclasses
import json
import math

import numpy as np
import pytest

from shapeservo.builder import Method, resolve
from shapeservo.config import apply_overrides, from_saved, to_dict
from shapeservo.errors import BadInput, ConfigError, DuplicateName, UnknownName
from shapeservo.metrics import episode_metrics, latency_table, settling_time, tail_mean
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


def test_a_saved_config_round_trips_and_must_hold_every_field():
    """from_saved rebuilds what to_dict wrote; a field missing at any depth is named, not defaulted."""
    cfg = apply_overrides(RopeReshapeConfig(), ["object.stiffness_scale=0.5", "camera.width=320"])
    saved = to_dict(cfg)
    assert from_saved(RopeReshapeConfig, saved) == cfg
    del saved["camera"]["width"], saved["height"]
    with pytest.raises(ConfigError, match=r"missing field\(s\) \['camera.width', 'height'\]"):
        from_saved(RopeReshapeConfig, saved)
    with pytest.raises(ConfigError, match="unknown field.*'colour'"):
        from_saved(RopeReshapeConfig, {**to_dict(cfg), "colour": "red"})
    with pytest.raises(ConfigError, match="expected a mapping"):
        from_saved(RopeReshapeConfig, [("seed", 1)])


@dataclasses.dataclass(frozen=True)
class _Item:
    a: int = 1
    b: float = 2.0


@dataclasses.dataclass(frozen=True)
class _Holder:
    items: tuple[_Item, ...] = (_Item(),)
    maybe: _Item | None = None


def test_a_saved_config_must_hold_every_field_inside_optional_and_tuple_configs_too():
    saved = to_dict(_Holder(items=(_Item(3), _Item(4, 5.0)), maybe=_Item()))
    assert from_saved(_Holder, saved) == _Holder(items=(_Item(3), _Item(4, 5.0)), maybe=_Item())
    assert from_saved(_Holder, to_dict(_Holder())) == _Holder()  # a None stays None
    del saved["items"][1]["b"], saved["maybe"]["a"]
    with pytest.raises(ConfigError, match=r"missing field\(s\) \['items\[1\].b', 'maybe.a'\]"):
        from_saved(_Holder, saved)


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
    # a bad frame (NaN) is no reading: the time is the first reading inside the band for good
    assert settling_time(t, np.where(t == 5, np.nan, e), 1.0) == 6.0
    assert settling_time(t, np.r_[np.nan, 0.5, np.nan, 0.2, np.full(6, 0.1)], 1.0) == 1.0
    assert settling_time(t, np.r_[np.full(9, 0.5), np.nan], 1.0) == 0.0  # a trailing bad frame changes nothing
    assert settling_time(t, np.full(10, np.nan), 1.0) is None
    assert tail_mean(t, e, 2.0) == pytest.approx(np.mean([0.2, 0.1]))  # t in (7, 9]


def test_episode_metrics_have_the_required_keys():
    n = 30
    t = np.arange(n) * 0.1
    log = EpisodeLog(t=t, s=np.exp(-t)[:, None] * np.ones((n, 3)), s_goal=np.zeros(3), q=np.zeros((n, 2)),
                     u=np.zeros((n, 2)), gt_error=np.exp(-t) * 0.01,
                     latency_ms={k: np.ones(n) for k in ("perception", "feature", "model", "control")},
                     info={"success_time_s": 1.0, "wall_time_s": 2.0})
    m = episode_metrics(log, 0.1)
    for key in ("success", "failure_reason", "settling_time_s", "steady_state_feature_component_rms",
                "gt_shape_error_m", "sim_time_s", "wall_time_s", "latency_ms", "event_counts"):
        assert key in m
    assert m["success"] and m["latency_ms"]["pipeline"]["p95"] == pytest.approx(4.0)
    assert m["sim_time_s"] == pytest.approx(3.0)


def test_a_tasks_own_measures_never_reach_the_metrics_as_nan():
    """final_metrics and after_success values that are NaN or infinite are None (JSON has no NaN;
    a table's mean would drop them unseen), at any depth; flags, text and counts stay."""
    n = 5
    t = np.arange(n) * 0.1
    log = EpisodeLog(t=t, s=np.zeros((n, 1)), s_goal=np.zeros(1), q=np.zeros((n, 2)), u=np.zeros((n, 2)),
                     gt_error=np.zeros(n), latency_ms={},
                     info={"success_time_s": 0.0, "task_metrics": {"chamfer_m": math.nan, "force_error_n": math.inf,
                                                                   "presses": np.int64(3), "hausdorff_m": 0.002,
                                                                   "held": np.bool_(True)},
                           "after_success": {"ok": True, "path": [1.0, math.nan], "note": "down"}})
    m = episode_metrics(log, 0.1)
    assert m["chamfer_m"] is None and m["force_error_n"] is None
    assert m["presses"] == 3 and type(m["presses"]) is int and m["hausdorff_m"] == 0.002 and m["held"] is True
    assert m["after_success"] == {"ok": True, "path": [1.0, None], "note": "down"}
    json.dumps(m, allow_nan=False)


def test_model_and_control_latency_is_summed_per_tick():
    """The update + command figure adds the two stages tick by tick: a slow update (3 ms at tick 0)
    and a slow command (2 ms at tick 1) never coincide, so the largest tick is 3.5 ms, not 5."""
    n = 20
    model, control = np.ones(n), np.full(n, 0.5)
    model[0], control[1] = 3.0, 2.0
    table = latency_table({"model": model, "control": control})
    assert table["model+control"]["p50"] == pytest.approx(1.5)
    assert table["model+control"]["p95"] == pytest.approx(3.0 + 0.05 * 0.5)  # between the two slow ticks
    assert "pipeline" not in table  # perception and feature were not timed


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
    preset.write_bytes(b"\x89HDF\r\n\x1a\n\xff\xfe")  # a binary file given as the preset
    with pytest.raises(ConfigError, match="cannot read it as YAML"):
        preset_overrides(preset)


def test_shipped_presets_resolve():
    from pathlib import Path

    from shapeservo.config import preset_overrides, preset_task

    for preset in sorted(Path(__file__).parent.parent.joinpath("configs").glob("*.yaml")):
        resolve(preset_task(preset) or "rope-reshape-v0", Method(), 0, preset_overrides(preset))


def _point_log(k: int, offset: float) -> EpisodeLog:
    """A log whose k 3-d points all sit ``offset`` m from their goal along x, at every tick."""
    n = 4
    s = np.tile(np.concatenate([[offset, 0.0, 0.0]] * k), (n, 1))
    return EpisodeLog(t=np.arange(n) * 0.1, s=s, s_goal=np.zeros(3 * k), q=np.zeros((n, 2)), u=np.zeros((n, 2)),
                      gt_error=np.zeros(n), latency_ms={}, feature_point_dim=3, feature_unit="m")


def test_feature_error_is_per_point_whatever_the_number_of_points():
    for k in (8, 16):
        log = _point_log(k, 0.003)
        np.testing.assert_allclose(log.feature_error, 0.003)
        m = episode_metrics(log, 0.1)
        assert m["feature_error"] == "feature_point_rms_m"
        assert m["steady_state_feature_point_rms_m"] == pytest.approx(0.003)
        assert m["initial_feature_point_rms_m"] == pytest.approx(0.003)
    # one point 4 mm off, the other at its goal: RMS per point = sqrt((16 + 0) / 2) mm
    log = EpisodeLog(t=np.zeros(1), s=np.array([[0.004, 0, 0, 0, 0, 0]]), s_goal=np.zeros(6), q=np.zeros((1, 1)),
                     u=np.zeros((1, 1)), gt_error=np.zeros(1), latency_ms={}, feature_point_dim=3, feature_unit="m")
    assert log.feature_error[0] == pytest.approx(np.sqrt(8e-6))
    with pytest.raises(BadInput):
        EpisodeLog(t=np.zeros(1), s=np.zeros((1, 4)), s_goal=np.zeros(4), q=np.zeros((1, 1)), u=np.zeros((1, 1)),
                   gt_error=np.zeros(1), latency_ms={}, feature_point_dim=3)


def test_success_metric_needs_success_at_the_end():
    log = _point_log(8, 0.001)
    failed = EpisodeLog(**{**log.__dict__, "failure_reason": "timeout", "info": {"success_time_s": None}})
    assert episode_metrics(failed, 0.1)["success"] is False
    ok = EpisodeLog(**{**log.__dict__, "info": {"success_time_s": 0.1}})
    assert episode_metrics(ok, 0.1)["success"] is True and episode_metrics(ok, 0.1)["success_time_s"] == 0.1


def test_event_counts_group_by_kind():
    from shapeservo.metrics import event_counts

    events = [(0.0, "bad frame: x"), (0.1, "bad frame (explore): y"), (0.2, "safety: velocity_saturated: z"),
              (0.3, "zero command: singular")]
    assert event_counts(events) == {"bad frame": 2, "safety": 1, "zero command": 1}


def test_yaml_floats_and_tuple_lengths():
    cfg = apply_overrides(RopeReshapeConfig(), ["object.young=1e7", "object.drag=2E-2"])
    assert cfg.object.young == 1e7 and cfg.object.drag == 0.02
    with pytest.raises(ConfigError, match="expected 3 values"):
        apply_overrides(RopeReshapeConfig(), ["camera.position=[0, 1]"])
    with pytest.raises(ConfigError, match="not valid YAML"):
        apply_overrides(RopeReshapeConfig(), ["camera.position=[0, 1"])


def test_importing_figures_leaves_the_pyplot_backend_alone(tmp_path):
    import subprocess
    import sys

    code = ("import matplotlib; matplotlib.use('svg'); import shapeservo.viz.figures as f; "
            "import matplotlib.pyplot as plt; print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "svg", out.stderr
    from shapeservo.viz.figures import plot_errors

    assert plot_errors(_point_log(8, 0.002), tmp_path / "e.png", tolerance=0.01).stat().st_size > 1000


def test_as_array_refuses_complex_ragged_and_overflowing_values():
    from shapeservo.types import as_array

    for bad in ([1 + 2j], [[1, 2], [3]], [10**400], "abc"):
        with pytest.raises(BadInput):
            as_array("x", bad, (None,))
    with pytest.raises(BadInput, match="fx"):
        from shapeservo.types import CameraIntrinsics

        CameraIntrinsics.from_fovy(64, 48, 0.0)  # fx = inf


def test_integer_arrays_take_only_integral_values_in_range():
    """numpy's cast would truncate 1.7, wrap 300 and -1 in uint8 and turn a float image in [0, 1]
    into zeros: each is a BadInput; integral values of any dtype in range convert."""
    from shapeservo.types import CameraIntrinsics, Frame, as_array

    for bad, why in (([1.7], "non-integral"), ([300], "beyond \\[0, 255\\]"), ([-1.0], "beyond"),
                     ([np.nan], "beyond")):
        with pytest.raises(BadInput, match=why):
            as_array("x", bad, (None,), np.uint8)
    assert as_array("x", np.array([3.0, 255.0]), (None,), np.uint8).tolist() == [3, 255]
    for top, dtype in ((2.0**63, np.int64), (np.float32(2.0**31), np.int32)):  # max + 1, which a float max rounds to
        with pytest.raises(BadInput, match="beyond"):
            as_array("x", np.array([top]), (None,), dtype)
    assert as_array("x", np.array([7], np.int64), (None,), np.int32).dtype == np.int32
    intrinsics = CameraIntrinsics(2, 2, 1.0, 1.0, 0.5, 0.5)
    with pytest.raises(BadInput, match="Frame.rgb.*non-integral"):
        Frame(np.ones((2, 2)), intrinsics, np.eye(4), rgb=np.full((2, 2, 3), 0.5))  # a float image in [0, 1]
    for width in (float("nan"), 2.5, "2", 0):
        with pytest.raises(BadInput, match="intrinsics.width must be an integer >= 1"):
            CameraIntrinsics(width, 2, 1.0, 1.0, 0.5, 0.5)
    for stamp in ("x", None, True):  # a NaN stamp is let through: the loop's frame gate refuses it as stale
        with pytest.raises(BadInput, match="Frame.stamp must be a number of seconds"):
            Frame(np.ones((2, 2)), intrinsics, np.eye(4), stamp=stamp)
        with pytest.raises(BadInput, match="PointCloud.stamp must be a number of seconds"):
            PointCloud(np.zeros((1, 3)), stamp=stamp)


def test_a_force_of_a_huge_direction_is_still_a_unit_direction():
    from shapeservo.types import Force

    force = Force([0.0, 0.0, 0.0], [1e308, 1e308, 0.0], 1.0)  # its norm overflows
    np.testing.assert_allclose(force.direction, [2**-0.5, 2**-0.5, 0.0], rtol=1e-15)
    with pytest.raises(BadInput, match="non-zero"):
        Force([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 1.0)


def test_point_set_distances_known_values_and_refusals():
    from shapeservo.distances import chamfer_distance, hausdorff_distance

    a, b = np.zeros((2, 3)), np.ones((1, 3))  # every distance sqrt(3)
    assert chamfer_distance(a, b) == pytest.approx(3**0.5) and hausdorff_distance(a, b) == pytest.approx(3**0.5)
    for bad, why in ((np.array([[1j, 0, 0]]), "complex"), ([["a", 0, 0]], "cannot convert"),
                     (np.zeros((3, 0)), "D >= 1"), (np.full((2, 3), 1e308), "beyond 1e\\+100"),
                     (np.zeros((0, 3)), "non-empty"), ([[np.nan, 0, 0]], "non-finite")):
        with pytest.raises(BadInput, match=why):
            chamfer_distance(bad, a)


def test_as_array_copies_unless_told_and_never_lets_the_caller_s_array_be_written_through_it():
    from shapeservo.types import as_array

    value = np.arange(6.0).reshape(2, 3)
    copied, viewed = as_array("x", value, (None, 3)), as_array("x", value, (None, 3), copy=False)
    value[0, 0] = 7.0
    assert copied[0, 0] == 0.0 and viewed[0, 0] == 7.0  # the view sees the caller's array
    assert not copied.flags.writeable and not viewed.flags.writeable and value.flags.writeable
    assert as_array("x", [[1, 2, 3]], (1, 3), copy=False).dtype == np.float64  # converted when needed
    for bad in ([1 + 2j], [[1, 2], [3]], "abc"):
        with pytest.raises(BadInput):
            as_array("x", bad, (None,), copy=False)


def test_exploration_batch_differences_and_checks():
    from shapeservo.types import ExplorationBatch

    s, q = np.array([[0.0, 1.0], [1.0, 3.0], [4.0, 3.0]]), np.array([[0.0], [0.5], [0.5]])
    batch = ExplorationBatch(s=s, q=q)
    np.testing.assert_array_equal(batch.ds, [[1.0, 2.0], [3.0, 0.0]])
    np.testing.assert_array_equal(batch.du, [[0.5], [0.0]])
    again = ExplorationBatch.from_differences(batch.ds, batch.du)
    np.testing.assert_allclose(again.ds, batch.ds)
    for bad in ({"s": s[:1], "q": q[:1]}, {"s": s, "q": q[:2]}, {"s": s * np.nan, "q": q}):
        with pytest.raises(BadInput):
            ExplorationBatch(**bad)


def test_a_run_names_the_tasks_paper_method_unless_told_otherwise():
    from shapeservo.builder import build

    run = resolve("rope-reshape-v0", Method(), 0)
    assert (run.method.model, run.method.feature, run.method.controller) == ("broyden", "rope-curve", "gain-servo")
    assert resolve("rope-reshape-v0", Method(model="linear"), 0).method.model == "linear"
    assert type(build(run, "model")).__name__ == "BroydenJacobian"
    assert type(build(run, "perception")).__name__ == "DepthPerception"
    with pytest.raises(ConfigError, match="unknown part"):
        build(run, "camera")


def test_envs_do_not_import_the_sweep():
    import subprocess
    import sys

    code = "import shapeservo.envs.servo_env, sys; print('shapeservo.bench.sweep' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_funnel_violations_count_ticks_at_or_past_a_bound():
    """Four ticks of a 2-component error in a funnel (-1, 1): inside, on the upper bound, past the
    lower one, unread (NaN), so 2 violations; no funnel recorded, no such metric."""
    e = np.array([[0.5, -0.5], [1.0, 0.0], [0.0, -1.5], [np.nan, 5.0]])
    goal = np.array([0.2, 0.1])
    funnel = np.tile(np.array([[-1.0, -1.0], [1.0, 1.0]]), (4, 1, 1))
    log = EpisodeLog(t=np.arange(4) * 0.1, s=e + goal, s_goal=goal, q=np.zeros((4, 1)), u=np.zeros((4, 1)),
                     gt_error=np.zeros(4), latency_ms={}, funnel=funnel)
    assert episode_metrics(log, 0.1)["funnel_violations"] == 2
    plain = EpisodeLog(**{**log.__dict__, "funnel": None})
    assert "funnel_violations" not in episode_metrics(plain, 0.1)
    with pytest.raises(BadInput):
        EpisodeLog(**{**log.__dict__, "funnel": funnel[:, :1]})


def test_total_point_error_is_the_norm_of_the_stacked_error():
    """Two keypoints 3 mm and 4 mm off: total 5 mm (the per-point RMS is 5/sqrt(2) mm); a
    dimensionless feature has no such metric."""
    n = 30
    s = np.tile([0.003, 0.0, 0.0, 0.0, 0.004, 0.0], (n, 1))
    log = EpisodeLog(t=np.arange(n) * 0.1, s=s, s_goal=np.zeros(6), q=np.zeros((n, 1)), u=np.zeros((n, 1)),
                     gt_error=np.zeros(n), latency_ms={}, feature_point_dim=3, feature_unit="m")
    m = episode_metrics(log, 0.1)
    assert m["steady_state_total_point_error_m"] == pytest.approx(0.005)
    assert m["steady_state_feature_point_rms_m"] == pytest.approx(0.005 / np.sqrt(2))
    plain = EpisodeLog(**{**log.__dict__, "feature_point_dim": 1, "feature_unit": ""})
    assert "steady_state_total_point_error_m" not in episode_metrics(plain, 0.1)


@pytest.mark.parametrize(("reason", "ticks", "settings"), [
    ("build/task: BadInput: no goal displacement fits", 0, True),
    ("setup/feature: ConfigError: keypoints-learned: a detector trained on another task", 0, True),
    ("build/feature: MissingExtra: feature 'fpfh-pca' needs sklearn", 0, True),
    ("servo/control: StagesMismatch: the command has 3 values", 40, True),
    ("servo/feature: NotFitted: no weights", 0, True),
    ("servo/feature: NotFitted: no weights", 5, False),  # it ran: an episode's failure
    ("servo/control: PlanFailed: no plan", 0, False),
    ("setup/feature: BadInput: too few points", 0, False),
    ("timeout", 600, False),
    ("diverged", 3, False),
    (None, 600, False),
])
def test_a_configuration_failure_is_told_from_an_episodes_failure(reason, ticks, settings):
    """What ``shapeservo run`` exits 2 for and a sweep counts as its settings, not as a result."""
    from shapeservo.bench.runner import configuration_failure

    assert configuration_failure({"failure_reason": reason, "ticks": ticks}) is settings


@pytest.mark.parametrize(("task", "override", "words"), [
    ("rope-reshape-v0", "camera.max_range=0", "camera.max_range"),  # every pixel would read 0
    ("rope-reshape-v0", "camera.position=[.nan,0,0]", "camera.position"),
    ("rope-reshape-v0", "camera.lookat=[0,-1.15,0.72]", "position and lookat coincide"),
    ("rope-reshape-v0", "camera.width=100000", "camera.width"),
    ("rope-reshape-v0", "timestep=1.0e-9", "timestep"),  # 10^8 physics steps a tick
    ("rope-reshape-v0", "loop.rate_hz=7", "not a whole number of 0.002 s physics steps"),
    ("rope-reshape-v0", "object.young=-1.0e7", "object.young"),
    ("rope-reshape-v0", "object.drag=-1", "object.drag"),  # negative damping adds energy
    ("rope-reshape-v0", "object.vertices=100000", "object.vertices"),
    ("sheet-bend-v0", "object.damping=-1", "object.damping"),
    ("sheet-bend-v0", "object.rgba=[1,1,1,0]", "object.rgba\\[3\\]"),
    ("rope-reshape-v0", "height=-1", "height"),  # the grippers would start outside their box
    ("rope-reshape-v0", "grippers.start_separation=1.0", "exceeds the"),
    ("rope-reshape-v0", "goal.max_stretch=0", "goal.max_stretch"),
    ("sheet-bend-v0", "start_settle_s=-1", "start_settle_s"),
    ("sheet-bend-v0", "center=[0,0,.nan]", "center\\[2\\]"),
    ("dough-indent-v0", "teach.azimuths_deg=[.nan]", "teach.azimuths_deg"),
    ("dough-indent-v0", "goal.azimuth_deg=[-.inf,360]", "goal.azimuth_deg\\[0\\]"),
    ("rope-reshape-v0", "perception.num_points=1000000000", "perception.num_points"),
    ("rope-reshape-v0", "loop.explore_samples=1000000000", "loop.explore_samples"),
    ("rope-reshape-v0", "faults.huge_depth=-1", "faults.huge_depth"),
    ("ply-comanip-v0", "stream_keep=1000000000", "stream_keep"),
    ("cloth-occluded-v0", "occluder.coverage=1.0", "occluder.coverage"),  # a band of it all cannot sweep
    ("scarf-dressing-v0", "drape_vertices=1000", "drape_vertices"),  # more than the strip has
    ("dough-indent-v0", "occluder.kind=mask", "no occluder is placed in the dough tasks"),  # it passed unused
    ("dough-square-v0", "occluder.kind=body", "no occluder is placed in the dough tasks"),
    ("ply-comanip-v0", "occluder.kind=mask", "no occluder is placed in the ply task"),
])
def test_resolve_refuses_settings_that_make_no_run(task, override, words):
    """A setting that would crash MuJoCo, hang, fill the memory or make a meaningless run is refused
    before anything is built (a review probed every task's numeric fields)."""
    with pytest.raises(BadInput, match=words):
        resolve(task, Method(), 0, (override,))
