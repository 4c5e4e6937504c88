"""Occlusion in simulation (sim/occluder.py): the band's sweep, the mask and the body hide the same
part of the object, the goal's frame is clean unless asked, and cloth-occluded-v0 builds with it."""

import numpy as np
import pytest

from shapeservo.builder import Method, build, resolve
from shapeservo.errors import BadInput
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.sim.occluder import OccludedCamera, OccluderConfig
from shapeservo.tasks import mean_vertex_error
from shapeservo.tasks.cloth_occluded import CarryGoalConfig
from shapeservo.types import OBJECT_LABEL

SMALL = ("camera.width=320", "camera.height=240", "start_settle_s=1.0", "goal.settle_s=1.0")


def object_columns(frame):
    return np.flatnonzero((frame.segmentation == OBJECT_LABEL).any(axis=0))


def test_carried_goals_refuse_nonsense():
    for bad in ({"turn_min": -0.1}, {"turn_min": 0.4, "turn_max": 0.3}, {"turn_max": 2.0},
                {"turn_max": float("nan")}, {"axis_scale": (1.0, 1.0, 0.0, 1.0, 1.0, 1.0)}):
        with pytest.raises(BadInput, match="goal"):
            CarryGoalConfig(**bad)


def test_occluder_config_rejects_nonsense():
    for bad in ({"kind": "curtain"}, {"coverage": 0.0}, {"coverage": 1.5}, {"period_s": 0.0},
                {"phase": -0.1}, {"depth_fraction": 1.0}, {"goal": "no"}, {"goal": 1}):  # "no" is truthy
        with pytest.raises(BadInput):
            OccluderConfig(**bad)


@pytest.fixture(scope="module")
def tasks():
    built = {kind: build(resolve("sheet-bend-v0", Method(), 0, (*SMALL, f"occluder.kind={kind}")), "task")
             for kind in ("none", "mask", "body")}
    yield built
    for task in built.values():
        task.close()


@pytest.mark.sim
def test_the_mask_and_the_body_hide_the_same_band_of_the_object(tasks):
    clean = tasks["none"].camera.capture()
    seen = (clean.segmentation == OBJECT_LABEL)
    hidden = {}
    for kind in ("mask", "body"):
        camera = tasks[kind].camera
        assert isinstance(camera, OccludedCamera)
        frame = camera.capture()
        assert frame.stamp == clean.stamp
        hidden[kind] = seen & (frame.segmentation != OBJECT_LABEL)
        band = camera.occluder.band
        centre = camera.occluder.centre(frame.stamp)
        cols = np.flatnonzero(hidden[kind].any(axis=0))
        # the hidden columns are the band's: centred where the sweep says, its width coverage x the object's
        assert abs(cols.mean() - centre) < 2.0
        assert abs(len(cols) - band.width) <= 3
    share = hidden["mask"].sum() / seen.sum()
    assert 0.15 < share < 0.45  # about the 30 % coverage (the band spans the object's full width share)
    overlap = (hidden["mask"] & hidden["body"]).sum() / (hidden["mask"] | hidden["body"]).sum()
    assert overlap > 0.9


@pytest.mark.sim
def test_the_band_sweeps_across_the_object_over_a_period(tasks):
    occluder = tasks["mask"].camera.occluder
    period = occluder.cfg.period_s
    t = np.linspace(0, period, 41)
    centres = np.array([occluder.centre(x) for x in t])
    band = occluder.band
    assert centres.max() == pytest.approx(band.u_mid + band.u_amplitude, abs=1e-6)
    assert centres.min() == pytest.approx(band.u_mid - band.u_amplitude, abs=1e-6)
    assert occluder.centre(0.0) == pytest.approx(occluder.centre(period))
    # from one edge of the object to the other: the band's outer edges are the object's extreme columns
    cols = object_columns(tasks["none"].camera.capture())  # the start (the tasks are at their reset)
    assert band.u_mid - band.u_amplitude - band.width / 2 == pytest.approx(cols.min(), abs=3)
    assert band.u_mid + band.u_amplitude + band.width / 2 == pytest.approx(cols.max(), abs=3)


@pytest.mark.sim
def test_the_goal_frame_is_clean_unless_asked(tasks):
    clean_goal = tasks["none"].goal.frame
    for kind in ("mask", "body"):
        np.testing.assert_array_equal(tasks[kind].goal.frame.segmentation, clean_goal.segmentation)
    occluded = build(resolve("sheet-bend-v0", Method(), 0, (*SMALL, "occluder.kind=mask", "occluder.goal=true")),
                     "task")
    try:
        assert (occluded.goal.frame.segmentation == OBJECT_LABEL).sum() < 0.85 * (
            clean_goal.segmentation == OBJECT_LABEL).sum()
    finally:
        occluded.close()


@pytest.mark.sim
def test_cloth_occluded_builds_occluded_with_a_clean_goal():
    task = build(resolve("cloth-occluded-v0", Method(), 0, SMALL), "task")
    try:
        assert isinstance(task.camera, OccludedCamera) and task.camera.occluder.cfg.kind == "body"
        live = (task.camera.capture().segmentation == OBJECT_LABEL).sum()
        goal = (task.goal.frame.segmentation == OBJECT_LABEL).sum()
        assert live < 0.85 * goal
        default = resolve("cloth-occluded-v0", Method(), 0)
        assert default.method.name == "broyden+fpfh-pca+gain-servo"
        assert default.configs["feature"].components == 10  # the task's setting of fpfh-pca (stage_overrides)
        assert resolve("sheet-bend-v0", Method(), 0).configs["feature"].components == 30
    finally:
        task.close()


@pytest.mark.sim
def test_cloth_occluded_goals_carry_the_held_edge_rigidly_and_are_reached_by_any_path():
    """The goal moves the pair of grippers as one rigid body (their distance kept, the midpoint
    shifted 2-5 cm per axis, yaw and roll of 0.1-0.3 rad), so the cloth's top edge stays taut and
    its shape is a function of the grippers' positions: a detour reaches the same shape."""
    clear = (*SMALL[:3], "occluder.kind=none")  # the goal settles its full 3 s
    task = build(resolve("cloth-occluded-v0", Method(), 3, clear), "task")
    try:
        left, right = task.start_q[:3], task.start_q[3:]
        half = (right - left) / 2
        assert abs(half[1]) < 1e-9 and abs(half[2]) < 1e-9  # the start holds the top edge level, along x
        for seed in range(20):
            target = task.goal_target(np.random.default_rng(seed))
            turned = (target[3:] - target[:3]) / 2
            assert np.linalg.norm(turned) == pytest.approx(np.linalg.norm(half), abs=1e-12)
            shift = np.abs((target[:3] + target[3:]) / 2 - (left + right) / 2)
            assert np.all((shift >= 0.02 - 1e-12) & (shift <= 0.05 + 1e-12))
            yaw = np.arctan2(turned[1], turned[0]) - np.arctan2(half[1], half[0])
            roll = np.arcsin(-turned[2] / np.linalg.norm(turned))
            for angle in (yaw, roll):
                assert 0.1 - 1e-9 <= abs(angle) <= 0.3 + 1e-9
        robot = Safety(task.robot)
        edge = (task.goal.q[3:] - task.goal.q[:3]) / np.linalg.norm(task.goal.q[3:] - task.goal.q[:3])
        squeeze = np.concatenate([edge, -edge]) * 0.02  # each gripper 2 cm inwards along the goal's edge
        detour = task.goal.q + np.tile([0.02, -0.02, 0.015], 2) + squeeze
        move_to(robot, task.reachable_target(detour), 0.03)
        move_to(robot, task.goal.q, 0.03)
        hold(robot, 3.0)
        assert mean_vertex_error(task.ground_truth(), task.goal.vertices) < 0.005
    finally:
        task.close()
