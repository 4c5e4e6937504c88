"""The keypoint network's dataset, training, files and feature (001 IV-A, V-C) on small synthetic
sequences (a bending strip of known shape) and one tiny simulated recording."""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from shapeservo.builder import Method, resolve
from shapeservo.errors import BadInput, ConfigError, CorruptFile, NotFitted
from shapeservo.features.keypoint_net import KeypointNetConfig
from shapeservo.features.keypoints_learned import Detector, LearnedKeypointsConfig, LearnedKeypointsFeature
from shapeservo.offline import keypoint_dataset as kd
from shapeservo.offline.commands import dataset as dataset_command
from shapeservo.offline.commands import eval_keypoints
from shapeservo.offline.commands import train as train_command
from shapeservo.offline.geodesic import anchor_geodesics
from shapeservo.offline.keypoint_eval import collapsed, detector_for, evaluate
from shapeservo.offline.keypoint_training import (
    CHECKPOINT,
    DETECTOR,
    KeypointTrainConfig,
    differences,
    epoch_batches,
    train,
)
from shapeservo.types import ObjectInfo, Percept, PointCloud

POINTS = 256
NET = KeypointNetConfig(num_keypoints=6, counts=(64, 16, 4), radii=(0.2, 0.4, 0.8),
                        neighbours=8, channels=(16, 32, 64))


def strip(bend: float, rng: np.random.Generator, n: int = POINTS) -> tuple[np.ndarray, np.ndarray]:
    """A 20 x 4 cm strip bent by ``bend`` (rad over its length): n random surface points and its
    5 x 3 grid of 'mesh vertices', both through the same analytic bending map."""
    def bent(uv: np.ndarray) -> np.ndarray:
        u, v = uv[:, 0], uv[:, 1]
        if abs(bend) < 1e-9:
            return np.stack([u, v, np.zeros_like(u)], axis=1)
        r = 0.2 / bend
        return np.stack([r * np.sin(u / r), v, r * (1 - np.cos(u / r))], axis=1)
    uv = np.column_stack([rng.uniform(0, 0.2, n), rng.uniform(-0.02, 0.02, n)])
    grid = np.array([(u, v) for u in np.linspace(0, 0.2, 5) for v in (-0.02, 0.0, 0.02)])
    return bent(uv), bent(grid)


def write_dataset(out: Path, sequences: int = 3, frames: int = 8, seed: int = 0) -> kd.KeypointDataset:
    """A dataset folder of ``sequences`` bending sequences written with the recorder's own writer."""
    rng = np.random.default_rng(seed)
    cfg = kd.KeypointDatasetConfig(clouds=sequences * frames, sequences=sequences, anchors=32, geodesic_k=8)
    manifest = {"format": kd.FORMAT, "format_version": kd.FORMAT_VERSION, "task": "synthetic-strip", "seed": seed,
                "config": cfg.__dict__, "overrides": [], "roi": [[-1, -1, -1], [1, 1, 1]]}
    out.mkdir(parents=True, exist_ok=True)
    (out / kd.MANIFEST).write_text(json.dumps(manifest))
    for j in range(sequences):
        goal = 0.5 + 0.5 * j
        bends = [goal * min(k / (frames // 2), 1.0) for k in range(frames)]
        clouds, verts = zip(*(strip(b, rng) for b in bends))
        rest = strip(0.0, rng)[1]
        kd._write_sequence(kd.sequence_path(out, j), j, seed + j, np.asarray(clouds),
                           np.arange(frames) >= frames // 2, np.zeros((frames, 6)),
                           [anchor_geodesics(c, anchors=32, k=8) for c in clouds], np.asarray(verts), rest)
    return kd.load(out)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> kd.KeypointDataset:
    return write_dataset(tmp_path_factory.mktemp("strip"))


def edited_copy(data: kd.KeypointDataset, out: Path, edit) -> Path:
    """A copy of ``data``'s folder at ``out`` with ``edit(manifest)`` applied to its manifest."""
    shutil.copytree(data.path, out)
    manifest = json.loads((out / kd.MANIFEST).read_text())
    edit(manifest)
    (out / kd.MANIFEST).write_text(json.dumps(manifest))
    return out


def small(epochs: int = 2, **kw: object) -> KeypointTrainConfig:
    return KeypointTrainConfig(net=NET, epochs=epochs, groups=2, frames=4, selected=2, **kw)


def test_split_gives_every_cloud_and_a_third_static() -> None:
    cfg = kd.KeypointDatasetConfig(clouds=600, sequences=10)
    splits = [cfg.split(j) for j in range(10)]
    assert sum(m + s for m, s in splits) == 600 and sum(s for _, s in splits) == 200
    odd = kd.KeypointDatasetConfig(clouds=7, sequences=2, static_fraction=1.0)
    assert [sum(odd.split(j)) for j in range(2)] == [4, 3] and all(m >= 1 for m, _ in map(odd.split, range(2)))
    with pytest.raises(BadInput):
        kd.KeypointDatasetConfig(clouds=3, sequences=2)


def test_epoch_batches_cover_every_frame_and_depend_on_seed_and_epoch_only() -> None:
    sizes = [8, 6, 5]
    batches = epoch_batches(sizes, groups=2, frames=4, seed=3, epoch=1)
    seen = {(g[0], f) for b in batches for g in b for f in g[1:]}
    assert seen == {(s, f) for s, n in enumerate(sizes) for f in range(n)}
    assert all(len(g) == 5 for b in batches for g in b)
    assert batches == epoch_batches(sizes, 2, 4, 3, 1) and batches != epoch_batches(sizes, 2, 4, 3, 2)


def test_a_tiny_run_lowers_the_loss_and_writes_its_files(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    metrics = train(dataset, tmp_path, small(epochs=4), progress=False)
    assert metrics["epochs_done"] == 4 and len(metrics["loss"]) == 4 and metrics["wall_time_s"] > 0
    assert metrics["loss"][-1] < metrics["loss"][0]
    for name in (CHECKPOINT, DETECTOR, "metrics.json", "loss.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert json.loads((tmp_path / "metrics.json").read_text())["loss"] == metrics["loss"]
    assert len(metrics["selected"]) == 2


def test_resume_continues_with_identical_state(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    whole = train(dataset, tmp_path / "whole", small(epochs=3), progress=False)
    part = train(dataset, tmp_path / "cut", small(epochs=3), progress=False, stop_after=1)
    assert part["epochs_done"] == 1 and not (tmp_path / "cut" / DETECTOR).exists()
    resumed = train(dataset, tmp_path / "cut", small(epochs=3), resume=True, progress=False)
    assert resumed["loss"] == whole["loss"]
    a = torch.load(tmp_path / "whole" / DETECTOR, weights_only=True)["model"]
    b = torch.load(tmp_path / "cut" / DETECTOR, weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    # a finished run resumed with more epochs goes on as the longer run would have (as train ply's)
    assert train(dataset, tmp_path / "more", small(epochs=1), progress=False)["epochs_done"] == 1
    more = train(dataset, tmp_path / "more", small(epochs=3), resume=True, progress=False)
    assert more["loss"] == whole["loss"] and more["epochs"] == 3
    c = torch.load(tmp_path / "more" / DETECTOR, weights_only=True)["model"]
    assert all(torch.equal(a[k], c[k]) for k in a)
    # other settings are named, the epochs (which may grow) not among them
    with pytest.raises(BadInput, match=re.escape("trained with other settings or data (train.lr 0.1, now 0.5); "
                                                 "train into a new folder")):
        train(dataset, tmp_path / "cut", small(epochs=4, lr=0.5), resume=True, progress=False)
    with pytest.raises(BadInput, match="a run of epochs = 3, resumed with epochs = 2; resume with epochs >= 3"):
        train(dataset, tmp_path / "cut", small(epochs=2), resume=True, progress=False)
    # a killed run is not finished early by resuming it with fewer epochs (the CLI's default, say)
    train(dataset, tmp_path / "killed", small(epochs=3), progress=False, stop_after=1)
    with pytest.raises(BadInput, match="a run of epochs = 3, resumed with epochs = 2"):
        train(dataset, tmp_path / "killed", small(epochs=2), resume=True, progress=False)
    assert not (tmp_path / "killed" / DETECTOR).exists()
    # a finished run trained further leaves no detector of its shorter self until it ends
    train(dataset, tmp_path / "extended", small(epochs=1), progress=False)
    assert (tmp_path / "extended" / DETECTOR).exists()
    train(dataset, tmp_path / "extended", small(epochs=3), resume=True, progress=False, stop_after=1)
    assert not (tmp_path / "extended" / DETECTOR).exists()


def test_differences_name_the_dotted_keys_that_differ() -> None:
    old = {"train": {"lr": 0.1, "net": {"grid": 8}}, "dataset": {"task": "a"}}
    new = {"train": {"lr": 0.1, "net": {"grid": 4}, "seed": 1}, "dataset": {"task": "a"}}
    assert differences(old, new) == {"train.net.grid": (8, 4), "train.seed": (None, 1)}
    assert differences(old, old) == {} and differences(None, new) == {"settings": (None, new)}


def test_same_seed_same_weights_and_another_seed_others(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    runs = [train(dataset, tmp_path / f"r{i}", small(epochs=1, seed=s), progress=False)
            for i, s in enumerate((0, 0, 1))]
    assert runs[0]["loss"] == runs[1]["loss"] != runs[2]["loss"]


def test_training_leaves_the_callers_torch_generator_as_it_was(dataset: kd.KeypointDataset,
                                                               tmp_path: Path) -> None:
    torch.manual_seed(1234)
    before = torch.get_rng_state()
    train(dataset, tmp_path, small(epochs=1, seed=3), progress=False)
    assert torch.equal(torch.get_rng_state(), before)


def test_a_corrupt_or_foreign_checkpoint_is_a_clear_error(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    train(dataset, tmp_path, small(epochs=1), progress=False)
    good = tmp_path / DETECTOR
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:300])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    wrong = tmp_path / "wrong.pt"
    state = torch.load(good, weights_only=True)
    state["model"] = {k: v[..., :1] if v.ndim else v for k, v in state["model"].items()}
    torch.save(state, wrong)
    unsized = tmp_path / "unsized.pt"  # its network config lacks a field: no default stands in for it
    state = torch.load(good, weights_only=True)
    del state["net"]["grid"]
    torch.save(state, unsized)
    untasked = tmp_path / "untasked.pt"
    state = torch.load(good, weights_only=True)
    state["task"] = 7
    torch.save(state, untasked)
    for path, why in ((truncated, "cannot read"), (foreign, "not a shapeservo"), (wrong, "do not fit"),
                      (unsized, r"no valid network config.*missing field\(s\) \['net.grid'\]"),
                      (untasked, "no valid task name \\(task 7\\)"),
                      (tmp_path / "missing.pt", "no such file")):
        with pytest.raises(CorruptFile, match=why):
            Detector(path)
    with pytest.raises(CorruptFile):
        train(dataset, tmp_path / "elsewhere", small(epochs=1), resume=True, progress=False)
    checkpoint = tmp_path / CHECKPOINT  # the run's own, its weights cut to another shape
    state = torch.load(checkpoint, weights_only=True)
    state["model"] = {k: v[..., :1] if v.ndim else v for k, v in state["model"].items()}
    torch.save(state, checkpoint)
    with pytest.raises(CorruptFile, match="not a valid keypoint checkpoint \\(RuntimeError"):
        train(dataset, tmp_path, small(epochs=2), resume=True, progress=False)


def test_feature_reads_the_chosen_keypoints_and_refuses_bad_clouds(dataset: kd.KeypointDataset,
                                                                    tmp_path: Path) -> None:
    train(dataset, tmp_path, small(epochs=1), progress=False)
    detector = Detector(tmp_path / DETECTOR)
    feature = LearnedKeypointsFeature(LearnedKeypointsConfig(weights=str(tmp_path / DETECTOR), count=2))
    points = dataset.sequences[0].points[0]
    s = feature(Percept(frame=None, cloud=PointCloud(points=points)))
    keypoints, reconstruction = detector(points)
    assert s.shape == (6,) and np.allclose(s, keypoints[list(detector.selected)].ravel())
    assert np.all(keypoints >= points.min(axis=0) - 1e-6) and np.all(keypoints <= points.max(axis=0) + 1e-6)  # float32
    assert reconstruction.shape == (NET.counts[0], 3)
    chosen = LearnedKeypointsFeature(LearnedKeypointsConfig(weights=str(tmp_path / DETECTOR), count=2,
                                                            keypoint_ids=(5, 0)))
    assert np.allclose(chosen(Percept(frame=None, cloud=PointCloud(points=points))), keypoints[[5, 0]].ravel())
    with pytest.raises(BadInput, match="cloud"):
        feature(Percept(frame=None, cloud=PointCloud(points=points[:-1])))
    nan = points.copy()
    nan[3, 1] = np.nan
    with pytest.raises(BadInput, match="finite"):
        detector(nan)
    with pytest.raises(BadInput, match="chose 2 keypoints"):
        LearnedKeypointsFeature(LearnedKeypointsConfig(weights=str(tmp_path / DETECTOR), count=3))
    with pytest.raises(NotFitted, match="feature.weights"):
        LearnedKeypointsFeature()(Percept(frame=None, cloud=PointCloud(points=points)))


def test_the_feature_refuses_the_object_of_another_task(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    """A detector trained on one task's sequences is refused at reset on another task's object (its
    keypoints would be garbage with no error); the same task, or an object no task vouches for (a
    lab file's), is taken."""
    train(dataset, tmp_path, small(epochs=1), progress=False)
    feature = LearnedKeypointsFeature(LearnedKeypointsConfig(weights=str(tmp_path / DETECTOR), count=2))
    feature.reset(ObjectInfo(task="synthetic-strip"))
    feature.reset(ObjectInfo())
    with pytest.raises(ConfigError, match=re.escape(f"{tmp_path / DETECTOR} is a detector trained on synthetic-strip, "
                                                 "and this is rope-docking-v0; train one on rope-docking-v0")):
        feature.reset(ObjectInfo(task="rope-docking-v0"))
    for bad in ("", 7):
        with pytest.raises(BadInput, match="ObjectInfo.task must be a task's name or None"):
            ObjectInfo(task=bad)


def test_evaluation_on_a_known_case(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    assert collapsed(np.array([[0.0, 0, 0], [0.004, 0, 0], [0.1, 0, 0]])) == 2
    assert collapsed(np.array([[0.0, 0, 0], [0.006, 0, 0]])) == 0
    train(dataset, tmp_path, small(epochs=1), progress=False)
    results = evaluate(detector_for(tmp_path / DETECTOR, dataset), dataset)
    assert results["clouds"] == dataset.num_clouds and len(results["drift_per_keypoint_m"]) == NET.num_keypoints
    assert 0 <= results["drift_m"] <= results["drift_max_m"] < 0.2 and results["inference_ms"] > 0
    assert 0 <= results["goal_shift_selected_m"] <= results["goal_shift_selected_max_m"] < 0.2
    assert 0 < results["chamfer_m"] < 0.2 and 0 <= results["collapsed"] <= NET.num_keypoints


def test_evaluation_refuses_a_detector_of_another_task(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    """A detector trained on one task is not scored on another task's sequences, also by
    ``shapeservo eval-keypoints`` (no results written); the checkpoint knows its task too."""
    train(dataset, tmp_path, small(epochs=1), progress=False)
    assert Detector(tmp_path / DETECTOR).task == Detector(tmp_path / CHECKPOINT).task == "synthetic-strip"
    rope = kd.load(edited_copy(dataset, tmp_path / "rope", lambda m: m.update(task="rope-reshape-v0")))
    named = (f"{tmp_path / DETECTOR}: a detector trained on synthetic-strip, and {rope.path} holds sequences of "
             "rope-reshape-v0; score it on sequences of synthetic-strip")
    with pytest.raises(BadInput, match=re.escape(named)):
        detector_for(tmp_path / DETECTOR, rope)
    result = CliRunner().invoke(eval_keypoints, ["--weights", str(tmp_path / DETECTOR), "--data", str(rope.path),
                                                 "--out", str(tmp_path / "scores")])
    assert isinstance(result.exception, BadInput) and str(result.exception) == named
    assert not (tmp_path / "scores").exists()  # refused before its --out is made
    blocker = tmp_path / "afile"  # an --out that cannot be made: refused before the evaluation
    blocker.write_text("in the way\n")
    result = CliRunner().invoke(eval_keypoints, ["--weights", str(tmp_path / DETECTOR), "--data", str(dataset.path),
                                                 "--out", str(blocker / "sub")])
    assert isinstance(result.exception, BadInput) and "eval-keypoints --out: cannot write into" in str(result.exception)


def test_a_damaged_dataset_is_a_clear_error(dataset: kd.KeypointDataset, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(dataset.path, copy)
    seq = kd.sequence_path(copy, 1)
    seq.write_bytes(seq.read_bytes()[:1000])
    with pytest.raises(CorruptFile, match="seq_0001"):
        kd.load(copy)
    (copy / kd.MANIFEST).write_text("{not json")
    with pytest.raises(CorruptFile, match="manifest"):
        kd.load(copy)
    with pytest.raises(CorruptFile):
        kd.load(tmp_path / "nothing")


@pytest.mark.parametrize("name, value, named", [
    ("geodesic/assignment", np.zeros((8, 10), np.int32),
     "geodesic/assignment of shape (8, 10), expected (F=8, N=256)"),
    ("geodesic/assignment", np.full((8, POINTS), 32, np.int32),
     "cannot read the sequence (BadInput: AnchorGeodesics.assignment must index the 32 anchors, got values 32 to 32)"),
    ("geodesic/distances", np.zeros((8, 32, 31), np.float16),
     "geodesic/distances of shape (8, 32, 31), expected (F=8, M=32, M=32)"),
    ("points", np.float32(1.0), "points of shape (), expected (F, N, 3)"),
    ("points", np.zeros((0, POINTS, 3), np.float32), "points of shape (0, 256, 3): no frames or no points"),
    ("rest_vertices", np.zeros((14, 3)), "rest_vertices of shape (14, 3), expected (V=15, 3)"),
], ids=["assignment-short", "assignment-range", "distances", "points-0d", "no-frames", "rest-vertices"])
def test_a_sequence_of_inconsistent_arrays_is_a_clear_error(dataset: kd.KeypointDataset, tmp_path: Path,
                                                            name: str, value: np.ndarray, named: str) -> None:
    """A sequence file whose arrays do not fit each other (8 clouds of 256 points, 32 anchors, 15
    vertices) is a CorruptFile naming the array when the dataset is loaded, before any training."""
    copy = edited_copy(dataset, tmp_path / "copy", lambda m: None)
    with h5py.File(kd.sequence_path(copy, 1), "r+") as f:
        del f[name]
        f.create_dataset(name, data=value)
    with pytest.raises(CorruptFile, match=re.escape(f"seq_0001.h5: {named}")):
        kd.load(copy)


@pytest.mark.parametrize("edit, named", [
    (lambda m: m["config"].update(sequences=0), "sequences must be an integer >= 1, got 0"),
    (lambda m: m.pop("task"), "no task name"),
    (lambda m: m.update(task=7), "no task name"),
    (lambda m: m["config"].update(colour="red"), "colour"),
    (lambda m: m["config"].pop("geodesic_k"), "missing field(s) ['config.geodesic_k']"),
    (lambda m: m.update(roi="abc"), "no valid region of interest (\"roi\": 'abc': roi: cannot convert"),
    (lambda m: m.update(roi=[[0, 0], [1]]), "no valid region of interest (\"roi\": [[0, 0], [1]]"),
    (lambda m: m.update(roi=[[0, 0, 0], [1, 1]]), "no valid region of interest (\"roi\": [[0, 0, 0], [1, 1]]"),
    (lambda m: m.update(roi=[[0, 0, 1], [1, 1, 1]]), "lower [0.0, 0.0, 1.0] must lie below upper [1.0, 1.0, 1.0]"),
], ids=["no-sequences", "no-task", "task-not-text", "unknown-setting", "setting-missing", "roi-text",
        "roi-ragged", "roi-short", "roi-empty"])
def test_a_manifest_without_a_task_or_sequences_is_a_clear_error(dataset: kd.KeypointDataset, tmp_path: Path,
                                                                 edit, named: str) -> None:
    """A manifest of the right format and version whose task, recording settings or region of
    interest are missing or wrong is a CorruptFile naming them, also for ``shapeservo train
    keypoints`` (before any epoch)."""
    copy = edited_copy(dataset, tmp_path / "copy", edit)
    with pytest.raises(CorruptFile, match=re.escape(named)):
        kd.load(copy)
    result = CliRunner().invoke(train_command, ["keypoints", "--data", str(copy), "--out", str(tmp_path / "out")])
    assert isinstance(result.exception, CorruptFile) and named in str(result.exception)


def test_the_dataset_reads_its_region_of_interest(dataset: kd.KeypointDataset) -> None:
    assert dataset.roi == ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


@pytest.mark.parametrize("task", ["ply-comanip-v0", "dough-indent-v0", "dough-square-v0"])
def test_the_recorder_refuses_a_task_without_robot_goal_coordinates(task: str, tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """003's ply and 002's dough have no goal of robot coordinates to move to: refused before the
    task is built or a manifest claims the folder, also by ``shapeservo dataset keypoints``."""
    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("built a task")

    monkeypatch.setattr(kd, "build", never)
    recordable = kd.recordable_tasks()
    assert {"sponge-shape-v0", "rope-docking-v0", "rope-reshape-v0"} <= set(recordable) and task not in recordable
    named = f"{task}: a keypoint dataset moves the robot to the goal's coordinates, which this task has not; " \
            f"record one of {', '.join(recordable)}"
    with pytest.raises(BadInput, match=re.escape(named)):
        kd.record(task, tmp_path / "out", kd.KeypointDatasetConfig(clouds=2, sequences=1), progress=False)
    result = CliRunner().invoke(dataset_command, ["keypoints", task, "--out", str(tmp_path / "cli"), "--clouds", "2",
                                                  "--sequences", "1"])
    assert isinstance(result.exception, BadInput) and str(result.exception) == named
    assert not (tmp_path / "out").exists() and not (tmp_path / "cli").exists()


def test_the_recorder_resamples_as_001_whatever_the_loop_uses() -> None:
    """sponge-shape-v0's loop resamples by stride; its dataset is recorded with random resampling
    unless an override asks otherwise."""
    assert resolve("sponge-shape-v0", Method(), 0).configs["perception"].sampling == "stride"
    assert kd.recording_run("sponge-shape-v0", 0, ()).configs["perception"].sampling == "random"
    stride = kd.recording_run("sponge-shape-v0", 0, ("perception.sampling=stride",))
    assert stride.configs["perception"].sampling == "stride"


@pytest.mark.sim
def test_recording_resumes_without_recomputing_a_finished_sequence(tmp_path: Path) -> None:
    """sponge-shape-v0, 2 sequences of 3 clouds: a killed run (its last sequence missing) resumes
    with that sequence alone, identical to the one recorded the first time."""
    cfg = kd.KeypointDatasetConfig(clouds=6, sequences=2, anchors=64)
    data = kd.record("sponge-shape-v0", tmp_path, cfg, seed=4, progress=False)
    assert data.num_clouds == 6 and [int(s.static.sum()) for s in data.sequences] == [1, 1]
    assert data.sequences[0].points.shape == (3, 2048, 3) and data.roi is not None
    # resampled as 001 V-C, though the sponge's loop samples by stride: its few hundred points
    # filled up to 2048 by duplicates moved by noise, none repeated exactly (a stride resampling
    # of a cloud this small repeats points; of one with 2048 points or more it would not)
    cloud = data.sequences[0].points[0]
    assert len(np.unique(cloud, axis=0)) == len(cloud)
    first, second = kd.sequence_path(tmp_path, 0), kd.sequence_path(tmp_path, 1)
    stamp, original = first.stat().st_mtime_ns, kd._read_sequence(second)
    second.unlink()
    again = kd.record("sponge-shape-v0", tmp_path, cfg, seed=4, progress=False)
    assert first.stat().st_mtime_ns == stamp
    assert np.array_equal(again.sequences[1].points, original.points)
    assert not np.allclose(again.sequences[1].vertices[-1], again.sequences[0].vertices[-1])  # two goals
    with pytest.raises(BadInput, match="another keypoint dataset"):
        kd.record("sponge-shape-v0", tmp_path, replace(cfg, clouds=8), seed=4, progress=False)
    # a dataset recorded before the task's camera moved is another dataset, though the arguments match
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["setup"]["task"]["camera"]["position"] = [0.05, -0.4, 0.85]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BadInput, match="another keypoint dataset"):
        kd.record("sponge-shape-v0", tmp_path, cfg, seed=4, progress=False)
