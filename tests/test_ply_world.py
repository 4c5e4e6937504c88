"""ply-comanip-v0's world (003): the grid, the tool's twist, the labels, the camera stream, the
hue segmentation on a render, and the dataset's resume and corruption errors."""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from shapeservo.errors import BadInput, ConfigError, CorruptFile
from shapeservo.offline import ply_dataset
from shapeservo.offline.commands import dataset as dataset_command
from shapeservo.offline.ply_dataset import PlyDatasetConfig, PlyGrid, load, record, slice_path, slices
from shapeservo.perception.masks import rgb_to_hsv
from shapeservo.perception.ply_preprocess import PlyPreprocessConfig, ply_mask
from shapeservo.sim.ply import SKIN, PlySceneConfig, SimTool, build, rotation
from shapeservo.tasks.ply_comanip import PLACEMENTS, PlyComanipConfig, PlyComanipTask, guidance_path, hand_targets

# a quick world: the hands walk fast and the ply settles briefly (the physics is the same)
QUICK = ("hand_speed=0.3", "start_settle_s=1.0")


def test_grid_of_003_ranges_in_5_cm_steps():
    grid = PlyGrid()
    assert [len(grid.values(a)) for a in "xyz"] == [7, 8, 7]
    d = grid.displacements()
    assert d.shape == (392, 3)  # 003 says 455: no 0.05 m grid over its ranges has that many (module doc)
    assert len({tuple(np.round(p, 6)) for p in d}) == 392
    np.testing.assert_allclose(d.min(axis=0), [-0.15, 0.5, -0.15])
    np.testing.assert_allclose(d.max(axis=0), [0.15, 0.85, 0.15])
    # position index p = (i_x * n_z + i_z) * n_y + i_y
    np.testing.assert_allclose(d[(2 * 7 + 3) * 8 + 5], [-0.05, 0.75, 0.0], atol=1e-12)


def test_slices_cover_every_displacement_of_every_placement_once_in_a_snake():
    cfg = PlyDatasetConfig()
    work = slices(cfg, len(PLACEMENTS), seed=0)
    assert len(PLACEMENTS) == 9 and len(work) == 9 * 7
    for p in range(9):
        mine = [pos for s in work if s.placement == p for pos in s.positions]
        assert sorted(mine) == list(range(392))
    grid = cfg.grid.displacements()
    path = grid[list(work[0].positions)]
    assert np.max(np.linalg.norm(np.diff(path, axis=0), axis=1)) == pytest.approx(0.05)  # neighbours only
    part = slices(replace(cfg, fraction=0.25), 9, seed=3)
    assert all(len(s.positions) == 14 for s in part)
    assert part == slices(replace(cfg, fraction=0.25), 9, seed=3)


def test_hand_placements_keep_their_separation_and_incline():
    for p, (separation, incline) in enumerate(PLACEMENTS):
        left, right = hand_targets(np.array([0.0, 0.6, 1.0]), p)
        assert np.linalg.norm(right - left) == pytest.approx(separation)
        assert math.atan2(right[2] - left[2], right[0] - left[0]) == pytest.approx(incline)
        np.testing.assert_allclose((left + right) / 2, [0.0, 0.6, 1.0])
    with pytest.raises(BadInput):
        hand_targets(np.zeros(3), 9)


def test_guidance_path_moves_one_axis_at_a_time():
    start = np.zeros((2, 3))
    path, spans = guidance_path(start, (("x", 0.1), ("z", -0.05)), t0=1.0, speed=0.05, pause=2.0)
    assert spans == [(3.0, 5.0), (7.0, 8.0)]
    np.testing.assert_allclose(path(3.0), start)
    np.testing.assert_allclose(path(4.0)[0], [0.05, 0.0, 0.0])
    np.testing.assert_allclose(path(6.0)[1], [0.1, 0.0, 0.0])
    np.testing.assert_allclose(path(99.0)[0], [0.1, 0.0, -0.05])


@pytest.mark.sim
def test_tool_twist_turns_through_the_tool_rotation():
    cfg = PlySceneConfig(yaw=math.pi / 2, timestep=1 / 490)
    world = build(cfg)
    tool = SimTool(world, cfg)
    body = world.model.body("tool").id
    before, q0 = world.data.xpos[body].copy(), tool.state().q
    tool.apply(np.array([0.05, 0.0, 0.0]), 1.0)  # along the tool's x: the world's y at yaw 90 degrees
    world.step(1)  # the body's pose of the last mocap position
    np.testing.assert_allclose(world.data.xpos[body] - before, [0.0, 0.05, 0.0], atol=2e-4)
    np.testing.assert_allclose(tool.state().q - q0, [0.05, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(rotation(math.pi / 2) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    with pytest.raises(BadInput):
        tool.apply(np.array([0.2, 0.0, 0.0]), 0.1)  # beyond the tool's hard limit


@pytest.mark.sim
def test_task_labels_stream_and_segmentation():
    task = PlyComanipTask(PlyComanipConfig(start=(0.05, 0.65, -0.05), hand_speed=0.3, start_settle_s=1.0))
    try:
        np.testing.assert_allclose(task.displacement(), [0.05, 0.65, -0.05], atol=1e-9)
        np.testing.assert_allclose(task.ground_truth(), [[0.05, 0.65, -0.05]], atol=1e-9)
        np.testing.assert_allclose(task.goal.s, [0.0, 0.6, 0.0])
        task.robot.apply(np.array([0.0, 0.05, 0.0]), 2 / 7)  # the tool towards the hands: d shrinks
        np.testing.assert_allclose(task.displacement(), [0.05, 0.65 - 0.1 / 7, -0.05], atol=1e-9)
        frame = task.camera.capture()  # streaming at 30 Hz: the newest and the two before it
        stamps = [frame.stamp] + [f.stamp for f in frame.history]
        assert len(stamps) == 3 and np.allclose(np.diff(stamps), -1 / 30, atol=task.world.timestep)
        assert frame.stamp <= task.world.time < frame.stamp + 1 / 30
        mask = ply_mask(frame, PlyPreprocessConfig())
        hue = rgb_to_hsv(frame.rgb)[..., 0]
        skin = np.abs(hue - rgb_to_hsv(np.array([[np.array(SKIN[:3]) * 255]], np.uint8))[0, 0, 0]) < 8
        assert skin.sum() > 50 and not np.any(mask & skin)  # the hands are in view and masked out
        assert 0.15 < mask.mean() < 0.8
        task.reset()
        np.testing.assert_allclose(task.displacement(), [0.05, 0.65, -0.05], atol=1e-9)
        assert not task.camera.capture().history  # the clock went back: a fresh frame only
    finally:
        task.close()


def _tiny() -> PlyDatasetConfig:
    return PlyDatasetConfig(grid=PlyGrid(x=(0.0, 0.0), y=(0.6, 0.65), z=(0.0, 0.0)), settle_s=0.2)


@pytest.mark.sim
def test_dataset_cut_short_resumes_and_damage_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    out = tmp_path / "ply"
    cfg = _tiny()
    real_write, real_move = ply_dataset._write_slice, ply_dataset.move_to
    writes, moves = [], []

    def killed_after_the_fourth_write(*args, **kwargs):
        real_write(*args, **kwargs)
        writes.append(args[0].name)
        if len(writes) == 4:  # slice 0 whole (2 points + the final file), slice 1's first point
            raise KeyboardInterrupt

    def counted_move(*args, **kwargs):
        moves.append(1)
        return real_move(*args, **kwargs)

    monkeypatch.setattr(ply_dataset, "_write_slice", killed_after_the_fourth_write)
    monkeypatch.setattr(ply_dataset, "move_to", counted_move)
    with pytest.raises(KeyboardInterrupt):
        record(out, cfg, seed=5, overrides=QUICK, progress=False)
    work = slices(cfg, 9, seed=5)
    assert slice_path(out, work[0]).exists() and not slice_path(out, work[1]).exists()
    assert ply_dataset.partial_path(out, work[1]).exists()  # its first point kept
    stamp = slice_path(out, work[0]).stat().st_mtime_ns
    with pytest.raises(CorruptFile, match="missing"):
        load(out)
    monkeypatch.setattr(ply_dataset, "_write_slice", real_write)
    data = record(out, cfg, seed=5, overrides=QUICK, progress=False)
    assert len(moves) == 9 * 2  # every grid point visited once over both runs: nothing recomputed
    assert slice_path(out, work[0]).stat().st_mtime_ns == stamp
    assert not any(p.name.endswith(".partial.h5") for p in out.iterdir())
    assert len(data) == 9 * 2 * 2 and data.images.shape[1:] == (128, 128)
    np.testing.assert_allclose(data.displacement, cfg.grid.displacements()[data.position], atol=1e-9)
    assert data.meta["intrinsics"]["width"] == 256 and data.meta["seed"] == 5
    with h5py.File(slice_path(out, work[3]), "r") as f:  # each file names its grid, camera and preprocessing
        assert json.loads(f.attrs["intrinsics"])["fx"] == pytest.approx(data.meta["intrinsics"]["fx"])
        assert json.loads(f.attrs["grid"])["step"] == 0.05 and json.loads(f.attrs["preprocess"])["size"] == 128
    assert np.all(data.images.max(axis=(1, 2)) > 0)
    shots = data.images.reshape(-1, 2, 128, 128)
    assert 1e-4 < float(np.abs(shots[:, 0] - shots[:, 1]).mean()) < 5e-3  # the camera's noise differs
    with pytest.raises(BadInput, match="another ply dataset"):
        record(out, cfg, seed=6, overrides=QUICK, progress=False)
    victim = slice_path(out, work[4])
    shutil.copyfile(slice_path(out, work[0]), victim)  # another placement's slice under this name
    with pytest.raises(CorruptFile, match="holds placement 0"):
        load(out)
    victim.write_bytes(victim.read_bytes()[:200])  # truncated
    with pytest.raises(CorruptFile, match=victim.name):
        load(out)
    with h5py.File(victim, "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(CorruptFile, match="not a slice"):
        load(out)
    with pytest.raises(CorruptFile, match="not a slice"):
        record(out, cfg, seed=5, overrides=QUICK, progress=False)  # never overwritten blindly
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["config"]["preprocess"]["size"]  # a nested setting missing: no default stands in for it
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CorruptFile, match=r"missing field\(s\) \['config.preprocess.size'\]"):
        load(out)
    (out / "manifest.json").write_text("{")
    with pytest.raises(CorruptFile, match="manifest"):
        load(out)


def test_a_bad_override_or_seed_is_refused_before_the_manifest_is_written(tmp_path: Path):
    """A typo in --set or a negative --seed leaves nothing behind: the rerun with it fixed is not
    told the folder holds another dataset."""
    out = tmp_path / "ply"
    with pytest.raises(ConfigError, match="bogus"):
        record(out, overrides=("bogus=1",), progress=False)
    with pytest.raises(BadInput, match="seed must be an integer >= 0, got -1"):
        record(out, seed=-1, progress=False)
    for args, error in ((["--set", "bogus=1"], ConfigError), (["--seed", "-1"], BadInput)):
        result = CliRunner().invoke(dataset_command, ["ply", "--out", str(out), *args])
        assert isinstance(result.exception, error), result.output
    assert not out.exists()


def test_a_fraction_keeps_every_tool_target_inside_the_workspace():
    """The hands take the placement at the slice's first grid point, whatever the fraction keeps."""
    cfg = PlyDatasetConfig(fraction=0.2)
    grid, scene = cfg.grid.displacements(), PlySceneConfig()
    for s in slices(cfg, 9, seed=0):
        targets = np.array([0.0, 0.0, scene.height]) + grid[s.origin] - grid[list(s.positions)]
        assert np.all(targets >= np.array(scene.workspace_lower) + 0.02)
        assert np.all(targets <= np.array(scene.workspace_upper) - 0.02)
