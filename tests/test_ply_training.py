"""003 III-C's ensemble training on synthetic ply images whose displacement is drawn into them:
splits by grid position, augmentation, a tiny run, bit-exact resume, Optuna resume and the CLI; the
checks of tuned settings, and of the dataset's grid and slice files it is trained on."""

from __future__ import annotations

import json
import sys
import types
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from shapeservo.config import to_dict
from shapeservo.errors import BadInput, CorruptFile
from shapeservo.features.ply_cnn import load_ensemble
from shapeservo.offline import ply_dataset, ply_training
from shapeservo.offline.commands import train as train_command
from shapeservo.offline.files import write_manifest
from shapeservo.offline.ply_data import PlySamples
from shapeservo.offline.ply_dataset import PlyDatasetConfig, PlyGrid, slice_path, slices
from shapeservo.offline.ply_training import (
    ENSEMBLE,
    HYPER,
    METRICS,
    PlyTrainConfig,
    augment,
    member_seed,
    member_split,
    split_positions,
    train_ensemble,
    translate,
    tune,
)
from shapeservo.perception.ply_preprocess import PlyPreprocessConfig

SIZE = 64  # the smallest side variant b's four blocks take


def synthetic_samples(seed: int = 0) -> PlySamples:
    """4 x 3 x 4 grid positions (003 IV-A's ranges), 2 hand placements, 2 shots: 192 images of a ply
    plate at depth 0.5 + 0.4 (d_y - 0.5) m, tilted in proportion to (d_x, d_z), with a 3 cm bump whose
    pixel position is linear in (d_x, d_z); the placement tilts the plate a little more, a shot adds
    1 mm noise."""
    rng = np.random.default_rng(seed)
    grid = [(x, y, z) for x in np.linspace(-0.15, 0.15, 4) for y in np.linspace(0.5, 0.85, 3)
            for z in np.linspace(-0.15, 0.15, 4)]
    rows, cols = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    images, labels, placement, position, shot = [], [], [], [], []
    for p in range(2):
        for k, (x, y, z) in enumerate(grid):
            for s in range(2):
                r0, c0 = SIZE / 2 + 80 * x, SIZE / 2 + 80 * z
                bump = 0.03 * np.exp(-((rows - r0) ** 2 + (cols - c0) ** 2) / 18.0)
                tilt = 0.5 * (x * (rows - SIZE / 2) + z * (cols - SIZE / 2)) + 0.002 * p * (cols - SIZE / 2)
                depth = 0.5 + 0.4 * (y - 0.5) + tilt / SIZE - bump
                depth = depth + rng.normal(0, 0.001, depth.shape)
                depth[:4], depth[-4:] = 0.0, 0.0  # masked rows, as the preprocessing leaves them
                images.append(depth.astype(np.float32))
                labels.append((x, y, z))
                placement.append(p)
                position.append(k)
                shot.append(s)
    return PlySamples(np.asarray(images), np.asarray(labels), np.asarray(placement), np.asarray(position),
                      np.asarray(shot), meta={"preprocessing": {"size": SIZE}, "seed": seed})


@pytest.fixture(scope="module")
def samples() -> PlySamples:
    return synthetic_samples()


@pytest.fixture
def data_folder(samples: PlySamples, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder ``train ply --data`` reads ``samples`` from (its loader replaced)."""
    loader = types.ModuleType("shapeservo.offline.ply_dataset")
    loader.load = lambda folder: samples  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "shapeservo.offline.ply_dataset", loader)
    data = tmp_path / "data"
    data.mkdir()
    return data


def quick(epochs: int = 3, **kw: object) -> PlyTrainConfig:
    return PlyTrainConfig(**({"epochs": epochs, "batch": 16, "lr": 1e-3, "shift_px": 1} | kw))


def test_held_out_positions_never_reach_the_training_side(samples: PlySamples) -> None:
    train, test = split_positions(samples, 0.2, seed=3)
    assert np.array_equal(np.sort(np.concatenate([train, test])), np.arange(len(samples)))
    held = set(samples.position[test].tolist())
    assert not held & set(samples.position[train].tolist())
    assert len(held) == round(0.2 * 48) and len(test) == len(held) * 2 * 2  # every placement and shot
    again, other = split_positions(samples, 0.2, seed=3)[1], split_positions(samples, 0.2, seed=4)[1]
    assert np.array_equal(again, test) and not np.array_equal(other, test)
    splits = [member_split(samples, train, 0.2, member_seed(0, n)) for n in "abc"]
    groups = samples.groups()
    for fit, val in splits:
        assert not set(groups[fit].tolist()) & set(groups[val].tolist())
        assert np.array_equal(np.sort(np.concatenate([fit, val])), train)
    assert len({tuple(val.tolist()) for _, val in splits}) == 3  # a different subset per net
    with pytest.raises(BadInput, match="distinct"):
        split_positions(samples.subset(samples.position == 0), 0.2, seed=0)


def test_translation_moves_a_blob_by_whole_pixels() -> None:
    image = np.zeros((1, 16, 16), dtype=np.float32)
    image[0, 5:7, 8:10] = 0.7
    moved = translate(image, np.array([[3, -2]]))
    assert np.array_equal(np.argwhere(moved[0]), np.argwhere(image[0]) + [3, -2])
    assert moved.sum() == pytest.approx(image.sum())
    assert not translate(image, np.array([[0, 9]])).any()  # pushed out of the frame: zero fill


def test_augmentation_is_seeded_and_does_what_it_says(samples: PlySamples) -> None:
    images = samples.images[:4]
    cfg = PlyTrainConfig(pepper=0.05, noise_m=0.003, shift_px=2)
    first = augment(images, cfg, 0.9, np.random.default_rng(5))
    assert np.array_equal(first, augment(images, cfg, 0.9, np.random.default_rng(5)))
    assert not np.array_equal(first, augment(images, cfg, 0.9, np.random.default_rng(6)))
    noise = augment(images, replace(cfg, pepper=0.0, shift_px=0), 0.9, np.random.default_rng(0))
    assert np.array_equal(noise == 0, images == 0)  # noise on the ply only, the mask stays
    assert np.std(noise - images) == pytest.approx(0.003 * np.sqrt((images > 0).mean()), rel=0.05)
    pepper = augment(images, replace(cfg, pepper=1.0, noise_m=0.0, shift_px=0), 0.9, np.random.default_rng(0))
    assert set(np.unique(pepper).tolist()) == {0.0, np.float32(0.9)}
    assert np.mean(pepper == np.float32(0.9)) == pytest.approx(0.5, abs=0.02)


def test_a_tiny_run_lowers_the_validation_loss_and_writes_its_files(samples: PlySamples, tmp_path: Path) -> None:
    metrics = train_ensemble(samples, tmp_path, quick(epochs=5, lr_decay=0.9), progress=False)
    rest, test = split_positions(samples, 0.2, 0)
    for name in ("a", "b", "c"):
        m = metrics["members"][name]
        _, val = member_split(samples, rest, 0.2, member_seed(0, name))
        guess = np.square(samples.displacement[val] - samples.displacement[rest].mean(axis=0)).sum(axis=1).mean()
        assert m["epochs_done"] == 5 and len(m["validation_loss"]) == 5 and m["wall_time_s"] > 0
        assert m["best_validation_loss"] == min(m["validation_loss"]) < 0.5 * guess < m["validation_loss"][0]
        assert m["params"] == {"lr": 1e-3, "batch": 16, "weight_decay": 1e-5, "dropout": 0.25}
    for name in ("checkpoint_a.pt", ENSEMBLE, METRICS, "loss.png"):
        assert (tmp_path / name).stat().st_size > 0
    last = torch.load(tmp_path / "checkpoint_a.pt", weights_only=True)["optimizer"]["param_groups"][0]["lr"]
    assert last == pytest.approx(1e-3 * 0.9 ** 4)  # epoch e trains at lr * lr_decay^e
    assert json.loads((tmp_path / METRICS).read_text()) == metrics
    ensemble = load_ensemble(tmp_path / ENSEMBLE)
    truth = samples.displacement[test]
    error = np.linalg.norm(ensemble.predict(samples.images[test]) - truth, axis=1).mean()
    scores = metrics["test"]
    assert scores["ensemble"]["mean_error_m"] == pytest.approx(error, rel=1e-6)
    assert scores["samples"] == len(test) and scores["positions"] == 10
    assert error <= np.mean([scores[n]["mean_error_m"] for n in "abc"])  # the norm is convex
    assert error < 0.8 * np.linalg.norm(truth - samples.displacement[rest].mean(axis=0), axis=1).mean()
    assert ensemble.meta["preprocessing"] == {"size": SIZE}
    assert ensemble.meta["training"]["member_seeds"]["a"] == member_seed(0, "a")


def test_a_resumed_run_ends_bit_identical_to_an_uninterrupted_one(samples: PlySamples, tmp_path: Path) -> None:
    whole = train_ensemble(samples, tmp_path / "whole", quick(epochs=3), progress=False, members=("a", "c"))
    train_ensemble(samples, tmp_path / "cut", quick(epochs=1), progress=False, members=("a", "c"))
    resumed = train_ensemble(samples, tmp_path / "cut", quick(epochs=3), resume=True, progress=False,
                             members=("a", "c"))
    for name in ("a", "c"):
        for key in ("train_loss", "validation_loss", "best_epoch"):
            assert resumed["members"][name][key] == whole["members"][name][key]
        a, b = (torch.load(tmp_path / run / f"checkpoint_{name}.pt", weights_only=True) for run in ("whole", "cut"))
        for part in ("model", "best_model"):
            assert all(torch.equal(a[part][k], b[part][k]) for k in a[part])
        assert torch.equal(a["torch_rng"], b["torch_rng"]) and a["numpy_rng"] == b["numpy_rng"]
    assert resumed["test"] == whole["test"]
    with pytest.raises(BadInput, match="other settings"):
        train_ensemble(samples, tmp_path / "cut", quick(epochs=3, lr=1e-2), resume=True, progress=False,
                       members=("a", "c"))
    checkpoint = tmp_path / "cut" / "checkpoint_a.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:400])
    with pytest.raises(CorruptFile, match="checkpoint_a.pt"):
        train_ensemble(samples, tmp_path / "cut", quick(epochs=3), resume=True, progress=False, members=("a", "c"))


def test_the_reference_net_trains_with_the_paper_codes_settings(samples: PlySamples, tmp_path: Path) -> None:
    train_ensemble(samples, tmp_path, quick(epochs=1, reference_epochs=1), progress=False, members=("c",),
                   reference=True)
    metrics = train_ensemble(samples, tmp_path, quick(epochs=1, reference_epochs=2), progress=False, members=("c",),
                             reference=True, resume=True)
    ref = metrics["members"]["reference"]
    assert ref["kind"] == "reference" and ref["epochs_done"] == 2
    state = torch.load(tmp_path / "checkpoint_reference.pt", weights_only=True)
    assert state["optimizer"]["param_groups"][0]["lr"] == 4.6e-5  # no decay: the paper code's constant lr
    assert ref["params"] == {"lr": 4.6e-5, "batch": 64, "weight_decay": 1e-5, "dropout": 0.25}
    reference = load_ensemble(tmp_path / "reference.pt")
    assert reference.names == ("reference",) and load_ensemble(tmp_path / ENSEMBLE).names == ("c",)
    _, test = split_positions(samples, 0.2, 0)
    error = np.linalg.norm(reference.predict(samples.images[test]) - samples.displacement[test], axis=1).mean()
    assert metrics["test"]["reference"]["mean_error_m"] == pytest.approx(error, rel=1e-6)


def test_a_killed_study_resumes_without_rerunning_its_trials(samples: PlySamples, tmp_path: Path) -> None:
    kw = {"folds": 2, "epochs": 1, "subsample": 80, "cfg": quick(), "progress": False}
    tune(samples, tmp_path, "c", trials=2, **kw)
    first = json.loads((tmp_path / "optuna_c.json").read_text())["trials"]
    best = tune(samples, tmp_path, "c", trials=3, **kw)
    record = json.loads((tmp_path / "optuna_c.json").read_text())
    assert [t["number"] for t in record["trials"]] == [0, 1, 2]
    assert record["trials"][:2] == first  # the same trials, not run again
    assert all(t["state"] == "COMPLETE" and len(t["fold_losses"]) == 2 for t in record["trials"])
    assert record["best"]["value"] == min(t["value"] for t in record["trials"])
    assert set(best) == set(HYPER) and best == record["best"]["params"]
    assert 1e-4 <= best["lr"] <= 1e-2 and best["batch"] in (32, 64)
    assert (tmp_path / "optuna.db").exists()
    assert tune(samples, tmp_path, "c", trials=3, **kw) == best  # nothing left to run
    tune(samples, tmp_path / "whole", "c", trials=3, **kw)
    whole = json.loads((tmp_path / "whole" / "optuna_c.json").read_text())["trials"]
    assert [t["params"] for t in whole] == [t["params"] for t in record["trials"]]  # as if never killed


def test_training_and_tuning_leave_the_callers_torch_generator_as_it_was(samples: PlySamples,
                                                                         tmp_path: Path) -> None:
    torch.manual_seed(1234)
    before = torch.get_rng_state()
    train_ensemble(samples, tmp_path, quick(epochs=1), progress=False, members=("c",))
    assert torch.equal(torch.get_rng_state(), before)
    tune(samples, tmp_path, "c", trials=1, folds=2, epochs=1, subsample=80, cfg=quick(), progress=False)
    assert torch.equal(torch.get_rng_state(), before)


def test_the_cli_refuses_an_unknown_member_before_tuning_any(data_folder: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    def tuned(*args: object, **kwargs: object) -> None:
        raise AssertionError("a member was tuned before the members were checked")

    monkeypatch.setattr(ply_training, "tune", tuned)
    out = tmp_path / "out"
    result = CliRunner().invoke(train_command, ["ply", "--data", str(data_folder), "--out", str(out),
                                                "--members", "a,zz"])
    assert isinstance(result.exception, BadInput) and "['a', 'zz']" in str(result.exception)
    assert not out.exists()


def test_the_cli_trains_tunes_and_writes_its_files(samples: PlySamples, data_folder: Path, tmp_path: Path) -> None:
    from shapeservo.cli import cli

    data, out = data_folder, tmp_path / "out"
    result = CliRunner().invoke(cli, ["train", "ply", "--data", str(data), "--out", str(out), "--epochs", "2",
                                      "--trials", "1", "--set", "shift_px=1", "--set", "batch=32"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / METRICS).read_text())
    assert (out / ENSEMBLE).exists() and metrics["settings"]["train"]["shift_px"] == 1
    for name in ("a", "b", "c"):
        tuned = json.loads((out / f"optuna_{name}.json").read_text())["best"]["params"]
        assert metrics["members"][name]["params"] == tuned and metrics["members"][name]["epochs_done"] == 2
    assert f"ensemble {100 * metrics['test']['ensemble']['mean_error_m']:.2f} cm" in result.output


@pytest.mark.parametrize("params, why", [
    ({"batch": 0}, "batch"), ({"batch": 2.7}, "batch"), ({"lr": float("nan")}, "lr"), ({"lr": "x"}, "lr"),
    ({"weight_decay": -1.0}, "weight_decay"), ({"dropout": "x"}, "dropout"), ({"dropout": 1.5}, "dropout"),
    ({"momentum": 0.9}, "unknown"),
])
def test_tuned_params_out_of_the_configs_rules_are_refused_before_training(samples: PlySamples, tmp_path: Path,
                                                                           params: dict, why: str) -> None:
    with pytest.raises(BadInput, match=f"params of ply member c: .*{why}"):
        train_ensemble(samples, tmp_path / "out", quick(), progress=False, members=("c",), params={"c": params})
    assert not (tmp_path / "out").exists()


def test_tuned_params_within_the_rules_set_the_member() -> None:
    member, = ply_training._members(quick(), ["c"], False, {"c": {"batch": np.int64(32), "lr": 2e-3, "dropout": 0}})
    assert (member.batch, member.lr, member.config.dropout) == (32, 2e-3, 0.0)
    assert type(member.batch) is int and type(member.config.dropout) is float


def test_a_bad_subsample_or_split_fraction_is_refused_by_name(samples: PlySamples, tmp_path: Path) -> None:
    for subsample in (-1, 0, 2.5, True, "80"):
        with pytest.raises(BadInput, match="subsample"):
            tune(samples, tmp_path / "t", "c", trials=1, folds=2, epochs=1, subsample=subsample, progress=False)
    assert not (tmp_path / "t").exists()
    for fraction in (float("nan"), -1, 0, 1.5, "0.2", None):
        with pytest.raises(BadInput, match="fraction"):
            split_positions(samples, fraction, seed=0)
    kept, held = split_positions(samples, 1, seed=0)  # all but one position held out: never all
    assert len(np.unique(samples.position[kept])) == 1 and len(held) == len(samples) - len(kept)


# ----------------------------------------------------------------------------- the dataset's grid and files


def test_a_grid_of_too_many_displacements_is_refused_by_its_count() -> None:
    with pytest.raises(BadInput, match=r"e\+13 displacements"):
        PlyGrid(step=1e-5)
    with pytest.raises(BadInput, match="inf displacements"):
        PlyGrid(x=(0.0, 1e300), step=1e-300)
    with pytest.raises(BadInput, match="inf displacements"):
        PlyGrid(x=(-1e308, 1e308), step=1.0)
    big = PlyGrid(x=(0.0, 0.99), y=(0.0, 0.99), z=(0.0, 0.99), step=0.01)  # 100^3, the limit itself
    assert [len(big.values(a)) for a in "xyz"] == [100] * 3
    assert len(PlyGrid().displacements()) == 392


TINY = PlyDatasetConfig(grid=PlyGrid(x=(0.0, 0.0), y=(0.6, 0.65), z=(0.0, 0.0)), shots=1,
                        preprocess=PlyPreprocessConfig(size=8))


def slice_rows(s: ply_dataset.Slice, side: int = 8, width: int = 3) -> dict[str, list]:
    """The rows of a recorded slice ``s``: one shot per grid point, ``side``-pixel images, ``width``-wide labels."""
    n = len(s.positions)
    return {"images": [np.full((side, side), 0.5, np.float32)] * n, "displacement": [np.zeros(width)] * n,
            "position": list(s.positions), "shot": [0] * n, "tool": [np.zeros(3)] * n, "hands": [np.zeros((2, 3))] * n}


def tiny_dataset(out: Path) -> list[ply_dataset.Slice]:
    """A dataset folder of ``TINY`` as ``record`` leaves it, without a simulation; its slices."""
    from shapeservo.tasks.ply_comanip import PLACEMENTS

    out.mkdir()
    write_manifest(out, {"format": ply_dataset.FORMAT, "format_version": ply_dataset.FORMAT_VERSION, "seed": 0,
                         "config": to_dict(TINY)})
    work = slices(TINY, len(PLACEMENTS), 0)
    facts = {"grid": to_dict(TINY.grid), "preprocess": TINY.preprocess.to_dict(), "intrinsics": {}}
    for s in work:
        ply_dataset._write_slice(slice_path(out, s), s, 0, slice_rows(s), facts, compress=False)
    return work


def test_a_slice_of_other_shapes_or_types_is_a_corrupt_file_naming_it(tmp_path: Path) -> None:
    out = tmp_path / "data"
    work = tiny_dataset(out)
    assert ply_dataset.load(out).images.shape == (len(work) * 2, 8, 8)
    facts = {"grid": to_dict(TINY.grid), "preprocess": TINY.preprocess.to_dict(), "intrinsics": {}}
    last = work[-1]
    for change, why in (({"images": slice_rows(last, side=16)["images"]}, r"images: expected shape \(2, 8, 8\)"),
                        ({"displacement": slice_rows(last, width=4)["displacement"]}, r"displacement: .*\(2, 3\)"),
                        ({"hands": [np.zeros(3)] * 2}, r"hands: .*\(2, 2, 3\)"),
                        ({"position": [float(p) for p in last.positions]}, "position must hold integers"),
                        ({"shot": [0.0, 0.0]}, "shot must hold integers"),
                        ({"tool": [np.full(3, np.nan)] * 2}, "tool: contains non-finite")):
        ply_dataset._write_slice(slice_path(out, last), last, 0, slice_rows(last) | change, facts, compress=False)
        with pytest.raises(CorruptFile, match=why) as info:
            ply_dataset.load(out)
        assert str(slice_path(out, last)) in str(info.value)
    ply_dataset._write_slice(slice_path(out, last), last, 0, slice_rows(last), facts, compress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["config"]["preprocess"]["size"] = 128  # 8-pixel slices under a manifest of 128-pixel images
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CorruptFile, match=r"expected shape \(2, 128, 128\), got \(2, 8, 8\).*128 x 128") as info:
        ply_dataset.load(out)
    assert str(slice_path(out, work[0])) in str(info.value)
