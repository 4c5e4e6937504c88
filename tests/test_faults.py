"""Fault injection: a camera that drops, freezes, delays and corrupts frames (seeded), timed grasp
and physics faults, and what the loop does with each on the analytic plant and the rope."""

import numpy as np
import pytest

from shapeservo.errors import BadInput, ConfigError, FrameDropped
from shapeservo.faults import FaultConfig, FaultyCamera, FaultyTask, with_faults
from tests.conftest import plane_frame
from tests.test_loop import make_task, run


class ClockCamera:
    """Frames of a plane stamped 0.1 s apart, depth 1 m."""

    def __init__(self):
        self.n = 0

    def capture(self):
        self.n += 1
        return plane_frame(stamp=0.1 * self.n)


def captures(cfg, n=20):
    cam = FaultyCamera(ClockCamera(), cfg)
    out = []
    for _ in range(n):
        try:
            out.append(cam.capture())
        except FrameDropped:
            out.append(None)
    return out, cam


def test_no_fault_asked_leaves_the_task_alone():
    task, _ = make_task()
    assert with_faults(task, FaultConfig(seed=4)) is task
    assert isinstance(with_faults(task, FaultConfig(drop_prob=0.1)), FaultyTask)


def test_dropped_frames_are_seeded():
    a, _ = captures(FaultConfig(drop_prob=0.3, seed=1))
    b, _ = captures(FaultConfig(drop_prob=0.3, seed=1))
    assert [f is None for f in a] == [f is None for f in b]
    assert 0 < sum(f is None for f in a) < 20


def test_one_fault_switched_on_leaves_the_others_draws_alone():
    def dropped(cfg):
        return [f is None for f in captures(cfg, 40)[0]]

    base = dropped(FaultConfig(drop_prob=0.3, seed=1))
    assert dropped(FaultConfig(drop_prob=0.3, depth_noise_std=0.001, hole_fraction=0.1, seed=1)) == base
    assert dropped(FaultConfig(drop_prob=0.3, seed=2)) != base


def test_frozen_camera_repeats_the_previous_frame_with_its_stamp():
    frames, cam = captures(FaultConfig(freeze_prob=0.5, seed=2))
    stamps = [f.stamp for f in frames]
    assert any(s1 == s0 for s0, s1 in zip(stamps, stamps[1:]))
    assert sum("froze" in text for _, text in cam.injected) == sum(s1 == s0 for s0, s1 in zip(stamps, stamps[1:]))


def test_delayed_frames_arrive_late():
    frames, _ = captures(FaultConfig(delay_frames=2))
    assert [round(f.stamp, 6) for f in frames[2:5]] == [0.1, 0.2, 0.3]


def test_huge_depth_every_kth_capture_and_noise_and_holes():
    frames, _ = captures(FaultConfig(huge_depth_every=7, depth_noise_std=0.001, hole_fraction=0.1, seed=3), 14)
    for i, f in enumerate(frames, start=1):
        if i % 7 == 0:
            assert np.all(f.depth == 1e30)
        else:
            holes = f.depth == 0
            assert 0.05 < holes.mean() < 0.15
            assert 0.0005 < np.std(f.depth[~holes]) < 0.002


def test_fault_config_is_validated():
    for bad in ({"drop_prob": 1.5}, {"delay_frames": -1}, {"depth_noise_std": float("nan")},
                {"release_at_s": -1.0}, {"slip_distance": 0.0}):
        with pytest.raises(BadInput):
            FaultConfig(**bad)


def test_a_task_without_grasp_faults_refuses_them():
    task, _ = make_task()
    with pytest.raises(ConfigError, match="cannot inject"):
        with_faults(task, FaultConfig(release_at_s=1.0))


def test_every_seventh_frame_unreadable_on_the_plant_gives_zero_commands_on_those_ticks():
    task, plant = make_task()
    log = run(with_faults(task, FaultConfig(huge_depth_every=7)))
    bad = np.isnan(log.s).any(axis=1)
    assert bad.sum() >= 10 and log.failure_reason is None
    np.testing.assert_array_equal(log.u[bad], 0.0)


def _rope(tmp_path, seed, *faults):
    from shapeservo.bench.runner import run_one
    from shapeservo.builder import Method, resolve
    from tests.conftest import SMALL_SIM

    run = resolve("rope-reshape-v0", Method("broyden", "rope-curve", "gain-servo"), seed, (*SMALL_SIM, *faults))
    metrics = run_one(run, tmp_path)
    folder = tmp_path / "rope-reshape-v0" / "broyden+rope-curve+gain-servo" / f"seed{seed}"
    return metrics, np.load(folder / "trajectory.npz")


@pytest.mark.sim
def test_rope_with_1e30_depth_every_7th_frame_runs_to_its_end(tmp_path):
    m, traj = _rope(tmp_path, 103, "faults.huge_depth_every=7")
    bad = np.isnan(traj["s"]).any(axis=1)
    assert m["success"] and m["gt_shape_error_m"] < 3e-3
    assert bad.sum() >= 5 and m["bad_frames"] >= bad.sum()
    np.testing.assert_array_equal(traj["u"][bad], 0.0)
    assert m["limits"]["within_limits"]


@pytest.mark.sim
@pytest.mark.parametrize("fault, reason", [("faults.release_at_s=0.5", "grasp_lost"),
                                           ("faults.blowup_at_s=0.5", "diverged")])
def test_rope_grasp_release_and_blow_up_stop_safely(tmp_path, fault, reason):
    m, traj = _rope(tmp_path, 104, fault, "loop.explore_samples=8")
    assert m["failure_reason"] == reason and not m["success"]
    assert m["faults_injected"] == 1 and m["limits"]["within_limits"]
    assert traj["t"][-1] < 1.0  # it stopped right after the fault, not at the time limit


@pytest.mark.sim
def test_rope_grasp_slip_is_detected_held_and_recovered(tmp_path):
    import json

    m, traj = _rope(tmp_path, 105, "faults.slip_at_s=1.0")
    folder = tmp_path / "rope-reshape-v0" / "broyden+rope-curve+gain-servo" / "seed105"
    events = json.loads((folder / "events.json").read_text())["events"]
    jumps = [e for e in events if e["text"].startswith("feature jump")]
    assert len(jumps) >= 1 and 1.0 <= jumps[0]["t"] <= 1.2
    held = np.isclose(traj["t"], jumps[0]["t"])
    np.testing.assert_array_equal(traj["u"][held], 0.0)
    assert m["success"] and m["limits"]["within_limits"]
    assert m["limits"]["separation_limit_m"] == pytest.approx(0.68)  # the rope left between the grasps
