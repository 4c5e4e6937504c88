"""Paper 000's five dual-arm tasks: the shared object builders give known meshes, every task builds a
settled start and a distinct reachable goal, passes Gymnasium's env checker, and an oracle servo
reaches its goal within the task's tolerance."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shapeservo.envs  # noqa: F401  (registers the ids)
from shapeservo.bench.runner import run_one
from shapeservo.builder import Method, build, resolve
from shapeservo.envs import ENV_TASKS
from shapeservo.errors import BadInput
from shapeservo.sim.objects import BlockConfig, SheetConfig, block_xml, nearest_vertices
from tests.conftest import SMALL_SIM

TASKS_000 = ("towel-bend-v0", "fabric-peg-v0", "sheet-bend-v0", "towel-fold-v0", "sponge-v0")


def test_a_sheet_mesh_has_its_grid_and_the_hole_cuts_the_middle_vertex_and_its_six_triangles():
    points, tris = SheetConfig(count=(5, 3), spacing=0.1, vertical=False).mesh()
    assert points.shape == (15, 3) and tris.shape == (2 * 4 * 2, 3)
    np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=1e-12)  # centred
    np.testing.assert_allclose(np.ptp(points, axis=0), [0.4, 0.2, 0.0], atol=1e-12)
    holed, holed_tris = SheetConfig(count=(5, 3), spacing=0.1, vertical=False, hole_radius=0.05).mesh()
    assert len(holed) == 14 and len(holed_tris) == 16 - 6
    assert np.linalg.norm(holed[:, :2], axis=1).min() == pytest.approx(0.1)
    assert holed_tris.max() == 13 and holed_tris.min() == 0


def test_a_bowed_sheet_bulges_by_its_bow_in_the_middle_and_not_at_the_ends():
    points, _ = SheetConfig(count=(5, 2), spacing=0.1, bow=0.02).mesh()  # vertical: bows towards -y
    assert points[:, 1].min() == pytest.approx(-0.02) and points[np.isclose(np.abs(points[:, 0]), 0.2), 1].max() == 0


def test_block_rest_positions_are_mujocos_vertex_order():
    block = BlockConfig(count=(4, 3, 2), spacing=0.03)
    xml = f"<mujoco><option integrator='discrete'/><worldbody>{block_xml('b', block, (0.1, 0.2, 0.5))}" \
          "</worldbody></mujoco>"
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.flexvert_xpos, block.rest_positions() + [0.1, 0.2, 0.5], atol=1e-9)
    assert nearest_vertices(block.rest_positions(), [[-0.045, -0.03, -0.015]]) == [0]


def test_bad_object_parameters_are_typed_errors():
    for kwargs in ({"count": (1, 5)}, {"spacing": 0.0}, {"selfcollide": "always"}, {"poisson": 0.5},
                   {"hole_radius": 0.5}):
        with pytest.raises(BadInput):
            SheetConfig(**kwargs)
    with pytest.raises(BadInput):
        BlockConfig(count=(3, 3))


SMALL = (*SMALL_SIM, "success.max_time_s=20.0")


@pytest.mark.sim
@pytest.mark.parametrize("task_name", TASKS_000)
def test_each_task_builds_a_grasped_start_and_a_distinct_goal_and_names_paper_000s_method(task_name):
    run = resolve(task_name, Method(), 3, SMALL, explores=False)  # the task alone: no exploration to fit on
    assert run.method.name == "dnn+fpfh-pca+gain-servo"
    assert run.configs["perception"].sampling == "stride"  # the task's default setting
    task = build(run, "task")
    try:
        start = task.ground_truth()
        assert np.isfinite(start).all() and start.shape == task.goal.vertices.shape
        gap = np.mean(np.linalg.norm(start - task.goal.vertices, axis=1))
        assert gap > 1.5 * task.success.tolerance  # the goal is not already reached at the start
        assert task.robot.state().grasped == (True, True)
        space = task.robot.command_space
        q = task.robot.state().q
        assert np.all(q >= space.position_lower) and np.all(q <= space.position_upper)
        frame = task.camera.capture()
        assert (frame.segmentation == task.object_info.label).sum() > 500  # the camera sees the object
        assert task.object_info.task == task_name  # a stage trained on another task's data can refuse it
        task.reset()
        np.testing.assert_allclose(task.ground_truth(), start, atol=1e-12)  # reset = the same start
    finally:
        task.close()


@pytest.mark.sim
@pytest.mark.parametrize("task_name", TASKS_000)
def test_an_oracle_servo_reaches_each_tasks_goal(task_name, tmp_path):
    run = resolve(task_name, Method("broyden", "oracle-vertices"), 11, SMALL)
    m = run_one(run, tmp_path)
    assert m["success"], m["failure_reason"]
    assert m["gt_shape_error_m"] < run.configs["task"].success.tolerance
    assert (tmp_path / task_name / "broyden+oracle-vertices+gain-servo" / "seed11" / "shape.png").stat().st_size > 0


@pytest.mark.sim
@pytest.mark.parametrize("env_id", [e for e, t in ENV_TASKS.items() if t in TASKS_000])
def test_each_task_env_passes_the_checker(env_id):
    overrides = (*SMALL_SIM, "perception.num_points=512", "success.max_time_s=0.3", "success.hold_s=0.1",
                 "loop.rate_hz=10")
    env = gym.make(env_id, feature="oracle-vertices", overrides=overrides)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=2)
    assert obs["cloud"].shape == (512, 3) and info["gt_error"] > 0
    env.close()


def test_a_tasks_default_settings_come_before_the_users_overrides():
    assert resolve("sheet-bend-v0", Method(), 0, ()).configs["loop"].explore_samples == 100
    run = resolve("sheet-bend-v0", Method(), 0, ("loop.explore_samples=12", "feature.components=10",
                                                  "perception.sampling=random"))
    assert run.configs["loop"].explore_samples == 12 and run.configs["perception"].sampling == "random"
    assert resolve("rope-reshape-v0", Method(), 0, ()).configs["perception"].sampling == "random"


@pytest.mark.sim
def test_a_pad_grasp_releases_whole_and_a_slip_moves_its_vertices_away_from_the_other_gripper():
    task = build(resolve("sponge-v0", Method(), 0, SMALL, explores=False), "task")
    try:
        from shapeservo.sim.grippers import pad_equalities

        m = task.world.model
        left = pad_equalities(m, "left")
        assert len(left) == 4 and len(pad_equalities(m, "right")) == 4  # the 4 vertices of each top edge
        before = m.eq_data[left, 0:3].copy()
        task.slip_grasp(0, 0.01)
        q = task.robot.state().q
        away = (q[:3] - q[3:]) / np.linalg.norm(q[:3] - q[3:])
        np.testing.assert_allclose(m.eq_data[left, 0:3] - before, np.tile(0.01 * away, (4, 1)), atol=1e-12)
        task.reset()
        np.testing.assert_allclose(m.eq_data[left, 0:3], before)  # a reset puts the grasp back
        task.release_grasp(1)
        assert task.robot.state().grasped == (True, False)
    finally:
        task.close()


@pytest.mark.sim
def test_an_env_fits_a_learned_feature_on_the_exploration_before_reading_the_goal():
    overrides = (*SMALL_SIM, "perception.num_points=512", "success.max_time_s=0.3", "success.hold_s=0.1",
                 "loop.explore_samples=8", "loop.explore_settle_s=0.2", "feature.components=5")
    env = gym.make("shapeservo/SheetBend-v0", overrides=overrides)  # the task's feature: fpfh-pca
    obs, info = env.reset(seed=4)
    assert obs["feature"].shape == (5 + 9,) and np.isfinite(obs["goal_feature"]).all()
    assert np.linalg.norm(obs["feature"] - obs["goal_feature"]) > 0  # the start is not the goal
    start = env.unwrapped._task.ground_truth()
    env.reset()  # the same seed: no new exploration, the same start
    np.testing.assert_allclose(env.unwrapped._task.ground_truth(), start, atol=1e-12)
    env.close()


@pytest.mark.sim
def test_a_task_goal_rule_that_leaves_the_workspace_is_a_typed_error():
    run = resolve("towel-fold-v0", Method(), 0, (*SMALL, "goal.height_min=0.5", "goal.height_max=0.6"), explores=False)
    with pytest.raises(BadInput, match="towel-fold-v0: goal target .* leaves the workspace"):
        build(run, "task")  # held 0.5 m up, above the 0.4 m box: refused before any motion
