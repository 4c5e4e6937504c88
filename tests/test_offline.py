"""Offline datasets and the offline model comparison (000 VII-B, Table I, Fig. 9): a short recording
on the rope task, the file's round trip and its typed errors, and the scores on analytic plants
whose answers are known."""

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from shapeservo.errors import BadInput, CorruptFile
from shapeservo.loop import LoopConfig
from shapeservo.offline import evaluate
from shapeservo.offline.commands import dataset as dataset_command
from shapeservo.offline.commands import eval_models
from shapeservo.offline.dataset import FORMAT_VERSION, OfflineDataset, collect, load, record, save
from shapeservo.offline.evaluate import evaluate_models, plot_activation_mae, result_names, table_markdown
from shapeservo.types import PointCloud
from tests.conftest import SMALL_SIM, LinearPlant, PlaneCamera, PlantTask

LABELS = ("left_x", "left_y", "left_z", "right_x", "right_y", "right_z")
RATE = 10.0
SIGMA = 0.002  # the recorded velocity's noise (m/s) on the linear plant
SIM_SET = tuple(o for o in SMALL_SIM if not o.startswith("loop."))


def plant_dataset(ds, du, task="plant"):
    """The OfflineDataset of feature velocities ds (P, m) and gripper velocities du (P, 6) at RATE."""
    s = np.vstack([np.zeros(ds.shape[1]), np.cumsum(ds / RATE, axis=0)])
    q = np.vstack([np.zeros(6), np.cumsum(du / RATE, axis=0)])
    return OfflineDataset(task=task, feature="plant-feature", seed=0, rate_hz=RATE, s=s, q=q,
                          t=np.arange(len(s)) / RATE, ds=ds, du=du, command_labels=LABELS)


def linear_plant(rng, pairs=240):
    """ds = J du_true (J (24, 6)); the recorded du is du_true plus N(0, SIGMA) noise."""
    du_true = rng.uniform(-0.05, 0.05, (pairs, 6))
    return plant_dataset(du_true @ rng.normal(size=(24, 6)).T, du_true + rng.normal(0.0, SIGMA, du_true.shape))


def even_plant(rng, pairs=240):
    """du = 0.05 tanh(W ds)^2 of symmetric ds: even in ds, so no linear map of ds predicts it."""
    ds = rng.normal(size=(pairs, 6)) @ rng.normal(size=(6, 24))
    return plant_dataset(ds, 0.05 * np.tanh(ds @ rng.normal(size=(6, 24)).T / 24) ** 2)


@pytest.fixture(scope="module")
def linear_results():
    return evaluate_models(linear_plant(np.random.default_rng(7)), seed=0)


@pytest.fixture(scope="module")
def rope_file(tmp_path_factory):
    """30 frames of random motion on rope-reshape-v0 (its default feature, rope-curve)."""
    path = tmp_path_factory.mktemp("rope") / "rope.h5"
    return path, collect("rope-reshape-v0", 30, path, seed=0, overrides=SIM_SET, progress=False)


@pytest.mark.sim
def test_collect_records_random_motion_around_the_start(rope_file):
    path, data = rope_file
    assert [p.name for p in path.parent.iterdir()] == ["rope.h5"]  # no temporary file left
    assert data.task == "rope-reshape-v0" and data.feature == "rope-curve" and data.feature_unit == "m"
    assert data.s.shape == (30, 24) and data.q.shape == (30, 6) and data.ds.shape == (29, 24)
    assert data.du.shape == (29, 6) and data.command_labels == LABELS
    np.testing.assert_allclose(np.diff(data.t), 1 / RATE, atol=1e-9)  # one frame per control tick
    np.testing.assert_allclose(data.ds, np.diff(data.s, axis=0) * RATE)
    assert np.abs(data.du).max() <= 0.05 + 1e-12  # loop.explore_speed
    assert np.abs(data.q - data.q[0]).max() < 0.015  # offsets of up to loop.explore_amplitude = 1 cm
    moved = np.abs(data.du).max(axis=1) > 0.01
    assert moved.mean() > 0.3  # most ticks move the grippers
    assert np.median(np.linalg.norm(data.ds[moved], axis=1)) > 1e-3  # the rope follows the grippers
    assert data.config["task"] == "rope-reshape-v0" and data.config["seed"] == 0


@pytest.mark.sim
def test_load_round_trip(rope_file):
    path, data = rope_file
    back = load(path)
    for name in ("s", "q", "t", "ds", "du"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name))
    assert (back.task, back.feature, back.seed, back.rate_hz, back.command_labels, back.feature_unit) == \
        (data.task, data.feature, data.seed, data.rate_hz, data.command_labels, data.feature_unit)
    assert back.config == json.loads(json.dumps(data.config))
    with h5py.File(path, "r") as f:
        assert f.attrs["format_version"] == FORMAT_VERSION and f.attrs["shapeservo_version"] == data.version
    assert data.fit_frames == back.fit_frames == 0  # rope-curve fits nothing


def test_a_files_fit_frames_round_trip_and_an_older_file_is_taken_as_fitted_as_collect_fits(tmp_path):
    """fit_frames is saved and read back; a file written before it (no attribute) is taken as fitted
    on its first min(F, 100) frames, as collect always fitted a learned feature."""
    data = linear_plant(np.random.default_rng(0), pairs=80)
    path = save(OfflineDataset(**{**dataclasses.asdict(data), "fit_frames": 30}), tmp_path / "a.h5")
    assert load(path).fit_frames == 30
    with h5py.File(path, "a") as f:
        del f.attrs["fit_frames"]
    assert load(path).fit_frames == 81  # "plant-feature" is no feature this shapeservo knows: taken as learned
    with h5py.File(path, "a") as f:
        f.attrs["feature"] = "rope-curve"  # a feature that fits nothing
    assert load(path).fit_frames == 0


@pytest.mark.sim
def test_collect_command_same_seed_same_dataset(rope_file, tmp_path):
    """The CLI records the same frames for the same seed."""
    out = tmp_path / "sub" / "again.h5"
    args = ["collect", "rope-reshape-v0", "--frames", "30", "--out", str(out), "--seed", "0"]
    result = CliRunner().invoke(dataset_command, [*args, *(a for o in SIM_SET for a in ("--set", o))])
    assert result.exit_code == 0, result.output
    assert "30 frames of rope-reshape-v0 (rope-curve), 29 velocity pairs" in result.output
    again = load(out)
    np.testing.assert_array_equal(again.du, rope_file[1].du)
    np.testing.assert_array_equal(again.s, rope_file[1].s)


class PlanePerception:
    """A cloud of the frame's first pixel; BadInput for a frame without depth."""

    def reset(self, info):
        pass

    def __call__(self, frame):
        if not np.all(np.isfinite(frame.depth)):
            raise BadInput("no depth")
        return PointCloud(np.zeros((1, 3)))


class VertexFeature:
    """s = the percept's ground-truth vertices, stacked; counts the percepts it is fitted on."""

    point_dim, unit = 3, "m"

    def __init__(self, dim):
        self.dim = dim
        self.fitted_on = []

    def reset(self, info):
        pass

    def fit(self, percepts):
        self.fitted_on.append(len(percepts))

    def __call__(self, percept):
        return percept.gt_vertices.reshape(-1)


def plant_recording(frames, bad=lambda i: False, seed=0):
    """``record`` on the analytic plant whose vertices are J q (J (12, 6)): (J, feature, arrays)."""
    J = np.random.default_rng(5).normal(size=(12, 6))
    plant = LinearPlant(J, np.zeros(6))
    feature = VertexFeature(12)
    task = PlantTask(plant, np.zeros(6), PlaneCamera(bad=bad))
    return J, feature, record(task, PlanePerception(), feature, LoopConfig(seed=seed), frames)


def test_record_on_an_analytic_plant():
    """The plant integrates q += u dt exactly, so the feature velocity (s[k+1] - s[k]) rate_hz is
    J du of the command sent between the frames; q stays within explore_amplitude of the start;
    the feature is fitted once, on the first 100 percepts, and reads all 120 frames."""
    J, feature, (s, q, t, du) = plant_recording(120)
    assert s.shape == (120, 12) and q.shape == (120, 6) and t.shape == (120,) and du.shape == (119, 6)
    np.testing.assert_allclose(np.diff(s, axis=0) * RATE, du @ J.T, atol=1e-12)
    np.testing.assert_allclose(np.diff(t), 1 / RATE)
    np.testing.assert_allclose(np.diff(q, axis=0), du / RATE, atol=1e-15)
    assert np.abs(q).max() <= 0.01 + 1e-12 and np.abs(du).max() <= 0.05 + 1e-12
    assert feature.fitted_on == [100]
    again = plant_recording(120)[2]
    np.testing.assert_array_equal(again[3], du)  # same seed, same motions
    assert not np.array_equal(plant_recording(120, seed=1)[2][3], du)


def test_record_names_a_bad_frame():
    with pytest.raises(BadInput, match="collect: frame 7 .*no depth"):
        plant_recording(20, bad=lambda i: i == 7)


def test_collect_refuses_bad_arguments(tmp_path):
    with pytest.raises(BadInput, match="frames"):
        collect("rope-reshape-v0", 1, tmp_path / "x.h5")
    assert not any(tmp_path.iterdir())
    (tmp_path / "file").write_text("")
    # an output it cannot write is refused before the task is even built (a bad task name passes)
    with pytest.raises(BadInput, match="cannot write into"):
        collect("no-such-task", 10, tmp_path / "file" / "x.h5")
    with pytest.raises(BadInput, match="is a folder"):
        collect("no-such-task", 10, tmp_path)


def test_save_onto_a_folder_is_refused_before_writing(tmp_path):
    (tmp_path / "d.h5").mkdir()
    with pytest.raises(BadInput, match="is a folder"):
        save(linear_plant(np.random.default_rng(0), pairs=10), tmp_path / "d.h5")
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"] and not any((tmp_path / "d.h5").iterdir())


def test_saved_files_get_the_umask_permissions(tmp_path):
    """mkstemp's 0600 would keep a dataset from the group; a saved file gets 0666 less the umask."""
    import os

    mask = os.umask(0o027)
    try:
        save(linear_plant(np.random.default_rng(0), pairs=10), tmp_path / "d.h5")
    finally:
        os.umask(mask)
    assert (tmp_path / "d.h5").stat().st_mode & 0o777 == 0o640


def test_save_is_atomic(tmp_path, monkeypatch):
    """A write that fails leaves the previous file as it was and no temporary file."""
    path = tmp_path / "d.h5"
    first = linear_plant(np.random.default_rng(0), pairs=10)
    save(first, path)

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(h5py.Group, "create_dataset", broken)
    with pytest.raises(OSError, match="disk full"):
        save(linear_plant(np.random.default_rng(1), pairs=10), path)
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["d.h5"]
    np.testing.assert_array_equal(load(path).du, first.du)


def test_load_refuses_what_is_not_a_dataset(tmp_path):
    good = tmp_path / "good.h5"
    save(linear_plant(np.random.default_rng(0), pairs=50), good)
    raw = good.read_bytes()
    (tmp_path / "truncated.h5").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "text.h5").write_text("not hdf5")
    with h5py.File(tmp_path / "foreign.h5", "w") as f:
        f.create_dataset("x", data=np.arange(3))
    cases = {"missing.h5": "no such dataset file", "truncated.h5": "cannot read", "text.h5": "cannot read",
             "foreign.h5": "not a shapeservo offline dataset"}
    for name, message in cases.items():
        with pytest.raises(CorruptFile, match=message):
            load(tmp_path / name)


@pytest.mark.parametrize("edit, message", [
    (lambda f: f.attrs.__setitem__("format_version", 99), "format version 99"),
    (lambda f: f.__delitem__("du"), "no dataset du"),
    (lambda f: (f.__delitem__("du"), f.create_dataset("du", data=np.zeros((49, 5)))), "dataset.du: expected shape"),
    (lambda f: f["s"].__setitem__((3, 2), np.nan), "dataset.s: contains non-finite"),
    (lambda f: f["t"].__setitem__(5, 0.0), "dataset.t"),
    (lambda f: f.attrs.__setitem__("command_labels", "[1, 2"), "JSONDecodeError"),
    (lambda f: f.attrs.__delitem__("rate_hz"), "KeyError"),
    (lambda f: f.attrs.__setitem__("format_version", "1"), "format version '1'"),  # text, not the number 1
    (lambda f: f.attrs.__setitem__("seed", 1.7), "dataset.seed must be an integer"),  # not truncated to 1
    (lambda f: f.attrs.__setitem__("rate_hz", "10"), "dataset.rate_hz must be a finite number"),
])
def test_load_refuses_a_damaged_dataset(tmp_path, edit, message):
    path = tmp_path / "d.h5"
    save(linear_plant(np.random.default_rng(0), pairs=50), path)
    with h5py.File(path, "r+") as f:
        edit(f)
    with pytest.raises(CorruptFile, match=message):
        load(path)


def test_dataset_validates_its_arrays():
    good = linear_plant(np.random.default_rng(0), pairs=5)
    fields = dict(task="t", feature="f", seed=0, rate_hz=RATE, s=good.s, q=good.q, t=good.t, ds=good.ds, du=good.du,
                  command_labels=LABELS)
    for change in ({"du": good.du[:-1]}, {"t": good.t[::-1]}, {"command_labels": LABELS[:5]}, {"rate_hz": 0.0},
                   {"s": good.s[:1], "q": good.q[:1], "t": good.t[:1], "ds": good.ds[:0], "du": good.du[:0]},
                   {"task": None}, {"q": np.full_like(good.q, np.inf)}):
        with pytest.raises(BadInput):
            OfflineDataset(**{**fields, **change})


def test_the_scores_are_the_mean_and_population_std_of_every_absolute_error_pooled():
    """|errors| 1, 3, 5, 7 over two pairs and two components: MAE 4, std sqrt(5) (ddof 0; 2.58 with
    ddof 1)."""
    assert evaluate._score(np.array([[1.0, 3.0], [5.0, 7.0]])) == {"mae": 4.0, "std": pytest.approx(np.sqrt(5.0))}


def test_linear_plant_lm_error_is_the_noise(linear_results):
    """ds = J du_true, du recorded with N(0, sigma) noise: the LM recovers du_true, so its absolute
    error is the noise's, mean sigma sqrt(2/pi) and std sigma sqrt(1 - 2/pi) (within 15 %, 240
    samples); the linear DNN represents the same map (measured 1.07x the LM's MAE)."""
    r = linear_results
    assert (r["n_train"], r["n_test"]) == (180, 60)
    assert r["components"] == ["left_x", "left_z", "right_x", "right_z"] and r["unit"] == "m/s"
    lm = r["models"]["LM"]
    assert lm["mae"] == pytest.approx(SIGMA * np.sqrt(2 / np.pi), rel=0.15)
    assert lm["std"] == pytest.approx(SIGMA * np.sqrt(1 - 2 / np.pi), rel=0.15)
    assert r["models"]["DNN"]["mae"] < 1.5 * lm["mae"]
    assert r["activation_mae"]["linear"] == r["models"]["DNN"]["mae"]
    test = linear_plant(np.random.default_rng(7)).du[180:][:, [0, 2, 3, 5]]
    assert r["models"]["zero"] == {"mae": pytest.approx(np.abs(test).mean()), "std": pytest.approx(np.abs(test).std())}
    assert lm["mae"] < 0.2 * r["models"]["zero"]["mae"]  # motions of up to 5 cm/s against 2 mm/s of noise


def test_even_plant_needs_the_nonlinear_network():
    """du even in symmetric ds: a linear (LM) or affine (linear-activation DNN) map of ds does no
    better than a constant, whose best MAE is the median's; a ReLU network can fit it (measured
    0.2x the linear DNN's MAE, asserted below 0.5x)."""
    data = even_plant(np.random.default_rng(3))
    r = evaluate_models(data, seed=0)
    test = data.du[180:][:, [0, 2, 3, 5]]
    constant = np.abs(test - np.median(data.du[:180][:, [0, 2, 3, 5]], axis=0)).mean()
    assert r["models"]["LM"]["mae"] > 0.8 * constant
    assert r["models"]["DNN"]["mae"] > 0.8 * constant
    assert r["activation_mae"]["relu"] < 0.5 * r["activation_mae"]["linear"]


def test_same_seed_same_numbers(linear_results):
    data = linear_plant(np.random.default_rng(7))
    assert evaluate_models(data, seed=0) == linear_results
    other = evaluate_models(data, seed=1)
    assert other["models"]["LM"] == linear_results["models"]["LM"]  # no randomness in least squares
    assert other["models"]["DNN"] != linear_results["models"]["DNN"]


def test_evaluate_refuses_bad_input():
    data = linear_plant(np.random.default_rng(0), pairs=80)
    for fraction in (0.0, 0.05, 0.9, 1.0, 1.5, float("nan")):  # 4 and 8 pairs on one side: fewer than 10
        with pytest.raises(BadInput, match="train_fraction"):
            evaluate_models(data, train_fraction=fraction)
    with pytest.raises(BadInput, match="seed"):
        evaluate_models(data, seed=2**63)
    # a feature fitted on the first 100 frames of 81: 60 training pairs hold frames 0-60 only
    leaky = OfflineDataset(**{**dataclasses.asdict(data), "fit_frames": 81})
    with pytest.raises(BadInput, match="fitted on the first 81 frames, but the test pairs start at frame 60") as why:
        evaluate_models(leaky)
    assert "train_fraction >= 1)" in str(why.value)  # all 80 pairs: no test pair left, so more frames
    shorter = OfflineDataset(**{**dataclasses.asdict(data), "fit_frames": 55})  # 54 of 80 pairs: 0.675 -> 0.68
    with pytest.raises(BadInput, match=r"train_fraction >= 0.68\)"):
        evaluate_models(shorter, train_fraction=0.6)
    evaluate_models(shorter, train_fraction=0.68)
    evaluate_models(OfflineDataset(**{**dataclasses.asdict(data), "fit_frames": 61}))  # frames 0-60: all training
    with pytest.raises(BadInput, match="OfflineDataset"):
        evaluate_models({"ds": data.ds})
    joints = OfflineDataset(task="t", feature="f", seed=0, rate_hz=RATE, s=data.s, q=data.q, t=data.t, ds=data.ds,
                            du=data.du, command_labels=tuple(f"joint{i}" for i in range(6)))
    with pytest.raises(BadInput, match="along"):
        evaluate_models(joints)


def test_table_and_figure(linear_results, tmp_path):
    other = {**linear_results, "train_fraction": 0.75}
    table = table_markdown({"towel-bend-v0": linear_results, "sponge-v0": other})
    lines = table.splitlines()
    assert lines[0] == "| Model | Mean Absolute Error (m/s) | Standard Deviation (m/s) |"
    lm = linear_results["models"]["LM"]
    assert f"| towel-bend-v0-LM | {lm['mae']:.3g} | {lm['std']:.3g} |" in lines
    assert [line.split(" | ")[0] for line in lines[2:8]] == [
        "| towel-bend-v0-DNN", "| towel-bend-v0-LM", "| towel-bend-v0-zero (du = 0)",
        "| sponge-v0-DNN", "| sponge-v0-LM", "| sponge-v0-zero (du = 0)"]
    assert any("first 75 %" in line for line in lines)
    act = linear_results["activation_mae"]
    assert f"| sponge-v0 | {act['linear']:.3g} | {act['relu']:.3g} |" in lines
    png = plot_activation_mae({"towel-bend-v0": linear_results}, tmp_path / "fig.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_models_command(tmp_path):
    files = []
    for i, task in enumerate(("towel-bend-v0", "sponge-v0")):
        data = linear_plant(np.random.default_rng(i), pairs=80)
        files.append(str(save(plant_dataset(data.ds, data.du, task=task), tmp_path / f"{task}.h5")))
    out = tmp_path / "eval"
    result = CliRunner().invoke(eval_models, [*files, "--out", str(out), "--seed", "0"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["activation_mae.png", "results.json", "table.md"]
    results = json.loads((out / "results.json").read_text())
    assert list(results) == ["towel-bend-v0", "sponge-v0"] and results["sponge-v0"]["n_test"] == 20
    assert (out / "table.md").read_text() == table_markdown(results) and "| sponge-v0-LM |" in result.output
    bad = CliRunner().invoke(eval_models, [files[0], str(tmp_path / "missing.h5"), "--out", str(out)])
    assert isinstance(bad.exception, CorruptFile)
    twice = CliRunner().invoke(eval_models, [files[0], str(tmp_path / "." / "towel-bend-v0.h5"), "--out", str(out)])
    assert isinstance(twice.exception, BadInput) and "more than once" in str(twice.exception)
    blocked = CliRunner().invoke(eval_models, [files[0], "--out", str(tmp_path / "towel-bend-v0.h5" / "eval")])
    assert isinstance(blocked.exception, BadInput) and "cannot write into" in str(blocked.exception)
    still = linear_plant(np.random.default_rng(5), pairs=80)  # no feature motion at all: nothing to fit du to
    still = save(plant_dataset(np.zeros_like(still.ds), still.du), tmp_path / "still.h5")
    failed = CliRunner().invoke(eval_models, [files[0], str(still), "--out", str(tmp_path / "eval2")])
    assert isinstance(failed.exception, BadInput) and str(failed.exception).startswith(f"eval-models: {still}: ")


def test_eval_models_checks_every_file_before_any_training(tmp_path, monkeypatch):
    """A second file too short to split, or without commands along x and z, is refused, naming it,
    before the first one trains and before --out is made."""
    def trained(*args, **kwargs):
        raise AssertionError("a model was trained before every file was checked")

    monkeypatch.setattr(evaluate, "evaluate_models", trained)
    good = save(linear_plant(np.random.default_rng(0), pairs=80), tmp_path / "good.h5")
    short = save(linear_plant(np.random.default_rng(1), pairs=1), tmp_path / "short.h5")
    data = linear_plant(np.random.default_rng(2), pairs=80)
    joints = save(OfflineDataset(task="t", feature="f", seed=0, rate_hz=RATE, s=data.s, q=data.q, t=data.t,
                                 ds=data.ds, du=data.du, command_labels=tuple(f"joint{i}" for i in range(6))),
                  tmp_path / "joints.h5")
    out = tmp_path / "eval"
    for bad, why in ((short, "0.75 of 1 pairs leaves 0 to train and 1 to test; each needs at least 10"),
                     (joints, "along ('x', 'z')")):
        result = CliRunner().invoke(eval_models, [str(good), str(bad), "--out", str(out)])
        assert isinstance(result.exception, BadInput), result.output
        assert str(result.exception).startswith(f"evaluate: {bad}: ") and why in str(result.exception)
    assert not out.exists()


def test_result_names_are_unique():
    """One task per file: its name; a task in two files: the file names; equal file names: the paths."""
    assert result_names([Path("a.h5"), Path("b.h5")], ["t1", "t2"]) == ["t1", "t2"]
    assert result_names([Path("a.h5"), Path("b.h5")], ["t", "t"]) == ["t (a.h5)", "t (b.h5)"]
    names = result_names([Path("x/a.h5"), Path("y/a.h5"), Path("b.h5")], ["t", "t", "t"])
    assert names[2] == "t (b.h5)" and names[0] == f"t ({Path('x/a.h5').resolve()})" and len(set(names)) == 3
    with pytest.raises(BadInput, match="more than once"):
        result_names([Path("a.h5"), Path("./a.h5")], ["t", "t"])
