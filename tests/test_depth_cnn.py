"""003's depth-cnn feature and the loop on ply-comanip-v0: an ensemble of known output read through
the recorded preprocessing, and the twist servo closing the loop to within 1 cm."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from shapeservo.builder import Method, build, resolve
from shapeservo.errors import BadInput, CorruptFile, NotFitted
from shapeservo.features.depth_cnn import DepthCnnConfig, DepthCnnFeature
from shapeservo.features.ply_cnn import VARIANTS, PlyEnsemble, Scaling, build_net, save_ensemble
from shapeservo.loop import run_episode
from shapeservo.perception.ply_preprocess import PlyPreprocessConfig, PlyPreprocessor
from shapeservo.types import CameraIntrinsics, Frame, Percept, PointCloud

QUICK = ("hand_speed=0.3", "start_settle_s=1.0")


def constant_ensemble(path: Path, d: tuple[float, float, float], meta: dict) -> None:
    """An ensemble whose every member outputs 0, so it answers the scaling's mean: d."""
    nets = []
    for cfg in VARIANTS.values():
        net = build_net(cfg, 128)
        with torch.no_grad():
            for p in net.parameters():
                p.zero_()
        nets.append(net)
    save_ensemble(path, PlyEnsemble(list(VARIANTS), list(VARIANTS.values()), nets, Scaling(1.0, d, (1.0, 1.0, 1.0)),
                                    128, meta))


def ply_percept(depths: tuple[float, ...]) -> Percept:
    """A frame (and its history) whose middle is blue ply at the given depths, newest first."""
    intrinsics = CameraIntrinsics.from_fovy(64, 64, 60.0)

    def frame(depth: float, stamp: float) -> Frame:
        image = np.full((64, 64), 3.0)
        image[16:48, 16:48] = depth
        rgb = np.full((64, 64, 3), 128, np.uint8)
        rgb[16:48, 16:48] = (30, 40, 200)
        return Frame(depth=image, intrinsics=intrinsics, T_world_cam=np.eye(4), stamp=stamp, rgb=rgb)

    first, *rest = (frame(d, -k / 30) for k, d in enumerate(depths))
    first = dataclasses.replace(first, history=tuple(rest))
    return Percept(frame=first, cloud=PointCloud(points=np.zeros((1, 3))))


def test_depth_cnn_reads_the_frame_through_the_recorded_preprocessing(tmp_path: Path):
    with pytest.raises(NotFitted, match="train ply"):
        DepthCnnFeature()(ply_percept((0.5,)))
    preprocess = PlyPreprocessConfig(crop=(0.25, 0.75, 0.25, 0.75), average=2)
    constant_ensemble(tmp_path / "e.pt", (0.01, 0.6, -0.02), {"config": {"preprocess": preprocess.to_dict()}})
    feature = DepthCnnFeature(DepthCnnConfig(weights=str(tmp_path / "e.pt")))
    percept = ply_percept((0.5, 0.7, 2.0))
    np.testing.assert_allclose(feature(percept), [0.01, 0.6, -0.02], atol=1e-6)
    image = feature.image(percept)  # the crop is the ply: the mean of the newest two frames, 0.5 and 0.7 m
    assert image.shape == (128, 128)
    np.testing.assert_allclose(image, 0.6, atol=1e-6)

    class MeanDepth:  # an "ensemble" whose d is the image's mean depth on every axis
        def predict(self, images: np.ndarray) -> np.ndarray:
            return np.repeat(images.mean(axis=(1, 2))[:, None], 3, axis=1)

    feature._stages = (PlyPreprocessor(preprocess), MeanDepth())
    np.testing.assert_allclose(feature(ply_percept((0.4, 0.8))), [0.6, 0.6, 0.6], atol=1e-6)
    np.testing.assert_allclose(feature(ply_percept((0.4,))), [0.4, 0.4, 0.4], atol=1e-6)  # no history yet
    with pytest.raises(BadInput, match="frame"):
        feature(Percept(frame=None, cloud=None))
    other = dataclasses.asdict(CameraIntrinsics.from_fovy(64, 64, 70.0))  # another lens than the frames'
    constant_ensemble(tmp_path / "other.pt", (0.0, 0.6, 0.0),
                      {"config": {"preprocess": preprocess.to_dict()}, "intrinsics": other})
    with pytest.raises(BadInput, match="camera"):
        DepthCnnFeature(DepthCnnConfig(weights=str(tmp_path / "other.pt")))(percept)
    constant_ensemble(tmp_path / "bare.pt", (0.0, 0.6, 0.0), {})
    with pytest.raises(CorruptFile, match="preprocessing"):
        DepthCnnFeature(DepthCnnConfig(weights=str(tmp_path / "bare.pt")))


@pytest.mark.sim
def test_twist_servo_on_the_true_displacement_settles_a_step_within_1_cm():
    """The controller alone (oracle-displacement): a 6 cm / 5 cm / 5 cm step back to rest at 7 Hz."""
    run = resolve("ply-comanip-v0", Method(feature="oracle-displacement"), 0,
                  (*QUICK, "start=[0.06,0.65,-0.05]", "success.max_time_s=8", "success.hold_s=1"))
    task = build(run, "task")
    try:
        log = run_episode(task, build(run, "perception"), build(run, "feature"), build(run, "model"),
                          build(run, "controller"), run.configs["loop"])
    finally:
        task.close()
    assert log.failure_reason is None, log.events
    assert np.all(np.abs(log.u) <= 0.05 + 1e-12)  # 003 III-D's saturation
    assert np.max(np.abs(log.u)) == pytest.approx(0.05)  # a 6 cm error at gain 1 saturates
    np.testing.assert_allclose(np.diff(log.t), 1 / 7, atol=1e-9)
    assert log.gt_error[0] == pytest.approx(np.linalg.norm([0.06, 0.05, -0.05]), abs=1e-6)
    assert log.gt_error[-1] < 0.01


@pytest.mark.parametrize("intrinsics", [
    [64, 64, 55.4, 55.4, 31.5, 31.5],  # a list, not a mapping
    {"width": 64, "height": 64, "fx": 55.4, "fy": 55.4, "cx": 31.5, "cy": 31.5, "skew": 0.0},  # an unknown key
    {"width": 64, "height": 64, "fx": 55.4, "fy": 55.4, "cx": 31.5},  # cy missing
    {"width": 64, "height": 64, "fx": "55.4", "fy": 55.4, "cx": 31.5, "cy": 31.5},  # text
    {"width": 64, "height": 64, "fx": float("nan"), "fy": 55.4, "cx": 31.5, "cy": 31.5},
    {"width": 64.5, "height": 64, "fx": 55.4, "fy": 55.4, "cx": 31.5, "cy": 31.5},  # a fraction of a pixel
    {"width": 64, "height": 64, "fx": -55.4, "fy": 55.4, "cx": 31.5, "cy": 31.5},  # CameraIntrinsics' own rule
])
def test_an_ensemble_of_malformed_intrinsics_is_a_corrupt_file_at_construction(tmp_path: Path, intrinsics: object):
    preprocess = PlyPreprocessConfig(crop=(0.25, 0.75, 0.25, 0.75))
    good = tmp_path / "good.pt"
    constant_ensemble(good, (0.0, 0.6, 0.0), {"config": {"preprocess": preprocess.to_dict()}})
    state = torch.load(good, weights_only=True)
    state["meta"]["intrinsics"] = intrinsics  # torch.save keeps a NaN that save_ensemble's JSON check refuses
    bad = tmp_path / "bad.pt"
    torch.save(state, bad)
    with pytest.raises(CorruptFile, match="intrinsics") as info:
        DepthCnnFeature(DepthCnnConfig(weights=str(bad)))
    assert str(bad) in str(info.value)
    state["meta"]["intrinsics"] = dataclasses.asdict(CameraIntrinsics.from_fovy(64, 64, 60.0))  # the frames' own
    torch.save(state, bad)
    assert DepthCnnFeature(DepthCnnConfig(weights=str(bad)))(ply_percept((0.5,))).shape == (3,)
