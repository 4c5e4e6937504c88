"""Paper 001's rope-docking and scarf-dressing tasks: each builds a settled start and a reachable goal
its camera sees, the green rope waits at the red rope's free end and colour perception drops it,
an oracle-keypoint Broyden + PPC servo reaches each goal, and the scarf's descent lays it on the
mannequin's shoulder."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from shapeservo.errors import BadInput
from shapeservo.loop import LoopConfig, run_episode
from shapeservo.metrics import episode_metrics
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.registry import CONTROLLERS, MODELS
from shapeservo.robots.motion import hold, move_to
from shapeservo.robots.safety import Safety
from shapeservo.sim.arm import dh_forward
from shapeservo.sim.camera import CameraConfig
from shapeservo.tasks import SuccessConfig
from shapeservo.tasks.arm_task import DEFAULT_001_OVERRIDES
from shapeservo.tasks.rope_docking import DOCK, RopeDockingConfig, RopeDockingTask
from shapeservo.tasks.scarf_dressing import ScarfDressingConfig, ScarfDressingTask
from shapeservo.types import OBJECT_LABEL, ObjectInfo, Percept

pytestmark = pytest.mark.sim

# the closed loops: a short servo (success held 1 s within 20 s) after 30 exploration samples; seed 0
# measured: rope within 5 mm from 7.6 s, 2.7 mm at the end; scarf within 7.5 mm from 8.9 s, 3.4 mm
LOOP_SUCCESS = SuccessConfig(tolerance=0.005, hold_s=1.0, max_time_s=20.0)
LOOP = LoopConfig(explore_samples=30, explore_amplitude=0.02, explore_speed=0.04, min_time_s=0.0, seed=0)


def _small(camera: CameraConfig) -> CameraConfig:
    """Half the pixels each way: the renders cost a quarter."""
    return replace(camera, width=320, height=240)


@pytest.fixture(scope="module")
def rope() -> Iterator[RopeDockingTask]:
    cfg = RopeDockingConfig()
    task = RopeDockingTask(replace(cfg, camera=_small(cfg.camera), success=LOOP_SUCCESS), seed=0)
    yield task
    task.close()


@pytest.fixture(scope="module")
def scarf() -> Iterator[ScarfDressingTask]:
    cfg = ScarfDressingConfig()
    task = ScarfDressingTask(replace(cfg, camera=_small(cfg.camera),
                                     success=replace(LOOP_SUCCESS, tolerance=cfg.success.tolerance)), seed=0)
    yield task
    task.close()


class OracleKeypoints:
    """The task's keypoint vertices, read from ground truth (12,)."""

    dim, point_dim, unit, learned = 12, 3, "m", False

    def reset(self, info: ObjectInfo) -> None:
        self.index = list(info.keypoints)

    def fit(self, percepts: list[Percept]) -> None:
        pass

    def __call__(self, percept: Percept) -> np.ndarray:
        return np.asarray(percept.gt_vertices)[self.index].ravel()


def _goal_and_start(task: RopeDockingTask | ScarfDressingTask) -> tuple[float, float]:
    """The goal's mean vertex distance from the start (m) and its tool's distance from the start's."""
    task.reset()
    shape = float(np.linalg.norm(task.goal.vertices - task.ground_truth(), axis=1).mean())
    return shape, float(np.linalg.norm(task.tool_point(task.goal.q) - task.tool_point(task.start_q)))


@pytest.mark.parametrize("name", ["rope", "scarf"])
def test_each_goal_is_a_tool_move_of_2_to_6_cm_away_and_a_distinct_shape(name, request):
    task = request.getfixturevalue(name)
    shape, tool = _goal_and_start(task)
    assert 0.02 - 1e-3 <= tool <= 0.06 + 1e-3  # JointGoalConfig's tool_move range, measured at the settled goal
    assert 0.02 < shape < 0.12
    assert task.goal.vertices.shape == task.ground_truth().shape


def test_the_goal_draw_is_seeded(rope):
    a, b = (rope.goal_target(np.random.default_rng(7)) for _ in range(2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, rope.goal_target(np.random.default_rng(8)))


def test_rope_keypoints_are_red_rope_vertices_ending_at_the_free_end(rope):
    n = rope.config.object.vertices
    keypoints = rope.object_info.keypoints
    assert len(keypoints) == 4 and keypoints[-1] == n - 1 and all(rope.config.held <= k < n for k in keypoints)
    lower, upper = (np.asarray(b) for b in rope.object_info.roi)
    for vertices in (rope.goal.vertices, rope.ground_truth()):
        assert np.all(vertices[list(keypoints)] > lower) and np.all(vertices[list(keypoints)] < upper)


def test_scarf_keypoints_are_vertices_off_the_held_edge(scarf):
    nx, ny = scarf.config.object.count
    held = set(scarf.tool_vertices(scarf.rest_points()))
    keypoints = scarf.object_info.keypoints
    assert len(keypoints) == 4 and all(0 <= k < nx * ny and k not in held for k in keypoints)
    lower, upper = (np.asarray(b) for b in scarf.object_info.roi)
    assert np.all(scarf.goal.vertices[list(keypoints)] > lower) and np.all(scarf.goal.vertices[list(keypoints)] < upper)


def test_each_camera_sees_its_object(rope, scarf):
    assert (rope.goal.frame.segmentation == OBJECT_LABEL).sum() > 300  # 320 x 240 pixels
    assert (scarf.goal.frame.segmentation == OBJECT_LABEL).sum() > 1500
    hsv = DepthPerception(DepthPerceptionConfig(mask="hsv"))
    assert hsv.mask(rope.goal.frame).sum() > 300


def test_the_green_rope_waits_on_the_red_ropes_end_tangent_two_radii_and_the_gap_beyond(rope):
    tip = rope.goal.vertices[-1]
    tangent = tip - rope.goal.vertices[-3]
    tangent /= np.linalg.norm(tangent)
    r, gap = rope.config.object.radius, rope.config.dock_gap
    np.testing.assert_allclose(rope.dock_end(), tip + (2 * r + gap) * tangent, atol=1e-9)
    axis = rope.world.data.xmat[rope.world.model.body(DOCK).id].reshape(3, 3)[:, 0]
    np.testing.assert_allclose(axis, tangent, atol=1e-9)  # the green rope continues the red one
    rope.reset()  # placed in the model, not the state: the start shows it too
    np.testing.assert_allclose(rope.dock_end(), tip + (2 * r + gap) * tangent, atol=1e-9)


def _distance_to_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    t = np.clip((points - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1)


def _distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    return np.min([_distance_to_segment(points, a, b) for a, b in zip(line[:-1], line[1:])], axis=0)


def test_hsv_perception_keeps_the_red_rope_and_drops_the_green_one(rope):
    assert "perception.mask=hsv" in rope.default_overrides
    assert rope.default_overrides[:len(DEFAULT_001_OVERRIDES)] == DEFAULT_001_OVERRIDES
    frame, r = rope.goal.frame, rope.config.object.radius
    start = rope.dock_end()
    end = start + rope.config.dock_length * rope.world.data.xmat[rope.world.model.body(DOCK).id].reshape(3, 3)[:, 0]
    red = DepthPerception(DepthPerceptionConfig(mask="hsv", num_points=512))(frame).points
    near_red = _distance_to_polyline(red, rope.goal.vertices) < r + 0.004
    assert near_red.mean() > 0.98  # 4 mm: voxel grid and surface rendering
    assert _distance_to_segment(red, start, end).min() > r + 0.004
    green = DepthPerception(DepthPerceptionConfig(mask="hsv", hue_range=(90.0, 150.0), num_points=512))(frame).points
    assert np.median(_distance_to_segment(green, start, end)) < r + 0.002  # the green rope is in view


def test_the_red_ropes_twist_hinges_are_damped(rope):
    m = rope.world.model
    twist = [m.jnt_dofadr[j] for j in range(m.njnt) if m.joint(j).name.startswith("rope_twist")]
    assert len(twist) == rope.config.object.vertices - 1
    np.testing.assert_array_equal(m.dof_damping[twist], rope.config.object.twist_damping)


def test_feasibility_keeps_the_rope_off_the_floor_and_the_scarf_over_the_shoulder(rope, scarf):
    assert rope.feasible(rope.start_q) and rope.feasible(rope.goal.q)
    lifted = rope.tool_point(rope.start_q)[2] - rope.config.object.length
    rope.config = replace(rope.config, floor_clearance=lifted + 0.01)
    try:
        assert not rope.feasible(rope.start_q)
    finally:
        rope.config = replace(rope.config, floor_clearance=RopeDockingConfig().floor_clearance)
    assert scarf.feasible(scarf.start_q) and scarf.feasible(scarf.goal.q)
    assert not scarf.feasible(scarf.start_q + np.array([0.3, 0, 0, 0, 0, 0]))  # the base turned: off the shoulder


def test_bad_config_values_are_typed_errors():
    with pytest.raises(BadInput):
        RopeDockingConfig(held=1)
    with pytest.raises(BadInput):
        RopeDockingConfig(dock_gap=-0.001)
    with pytest.raises(BadInput):
        ScarfDressingConfig(shoulder_offset=0.1)  # beyond the radius: the strip would miss the shoulder
    with pytest.raises(BadInput):
        ScarfDressingConfig(descent=0.0)


@pytest.mark.parametrize("name", ["rope", "scarf"])
def test_each_task_simulates_faster_than_real_time(name, request):
    task = request.getfixturevalue(name)
    task.reset()
    start = time.perf_counter()
    for _ in range(20):
        task.robot.apply(np.zeros(6), 0.1)
    assert 2.0 / (time.perf_counter() - start) > 1.0  # measured 12-23x (rope), 5-14x (scarf)


@pytest.mark.parametrize("name, mask", [("rope", "hsv"), ("scarf", "segmentation")])
def test_an_oracle_broyden_ppc_servo_reaches_each_goal(name, mask, request):
    task = request.getfixturevalue(name)
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(mask=mask, num_points=512)), OracleKeypoints(),
                      MODELS.factory("broyden")(), CONTROLLERS.factory("ppc")(), LOOP)
    m = episode_metrics(log, 1.0 / LOOP.rate_hz)
    assert m["success"], m["failure_reason"]
    assert m["final_gt_error_m"] < task.success.tolerance
    assert m["success_time_s"] < 12.0
    assert m["funnel_violations"] == 0


def test_the_descent_lays_the_scarf_on_the_shoulder(scarf):
    scarf.reset()
    safe = Safety(scarf.robot)
    move_to(safe, scarf.goal.q, scarf.config.goal.speed)
    hold(safe, 2.0)
    assert np.linalg.norm(scarf.ground_truth() - scarf.goal.vertices, axis=1).mean() < scarf.config.success.tolerance
    assert scarf.clearance().min() > scarf.config.contact_margin  # hanging clear of it before
    facts = scarf.after_success(safe)
    assert facts["draped"]
    assert 0.0 < facts["min_clearance_m"] < scarf.config.contact_margin
    assert facts["contact_vertices"] >= scarf.config.drape_vertices
    assert facts["descent_m"] == pytest.approx(scarf.config.descent, abs=0.003) and facts["orientation_kept"]


def test_the_descents_joint_target_lowers_the_flange_and_keeps_its_orientation(scarf):
    q = scarf.goal.q
    T0, T1 = (dh_forward(x, scarf.sim_robot.cfg.base_pose) for x in (q, scarf.lowered(q, 0.1)))
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3] - [0, 0, 0.1], atol=1e-8)
    np.testing.assert_allclose(T1[:3, :3], T0[:3, :3], atol=1e-8)
    # the position alone, by the least joint motion: lowered as far, the joints moved less
    free = scarf.lowered(q, 0.1, keep_orientation=False)
    np.testing.assert_allclose(dh_forward(free, scarf.sim_robot.cfg.base_pose)[:3, 3], T1[:3, 3], atol=1e-8)
    assert np.linalg.norm(free - q) <= np.linalg.norm(scarf.lowered(q, 0.1) - q) + 1e-9
