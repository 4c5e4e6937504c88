"""Paper 001's arm tasks: the arm is where its DH model says, sponge-shape-v0 builds a pinned bar
held by the arm's pad with a distinct reachable goal, passes Gymnasium's env checker, and the
paper's method (fuzzy + keypoints-oracle + ppc) reaches the goal inside its funnels."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shapeservo.envs  # noqa: F401  (registers the ids)
from shapeservo.bench.runner import run_one
from shapeservo.builder import Method, build, resolve
from shapeservo.envs import ENV_TASKS
from shapeservo.perception.backproject import project
from shapeservo.sim.arm import ARM_NAME
from shapeservo.sim.camera import ROBOT_LABEL
from shapeservo.sim.grippers import pad_equalities
from tests.conftest import SMALL_SIM

SMALL = (*SMALL_SIM, "success.max_time_s=20.0", "loop.explore_samples=30")
TASKS_001 = ("sponge-shape-v0", "rope-docking-v0", "scarf-dressing-v0")


@pytest.fixture(scope="module")
def sponge_shape():
    task = build(resolve("sponge-shape-v0", Method(), 4, SMALL), "task")
    yield task
    task.close()


@pytest.mark.sim
def test_the_bar_is_pinned_at_the_clamp_held_at_the_tool_and_its_goal_is_reachable(sponge_shape):
    task = sponge_shape
    rest = task.rest_points()
    clamp = task._face(0)
    np.testing.assert_allclose(task.ground_truth()[clamp], rest[clamp], atol=1e-9)  # pinned vertices stay put
    np.testing.assert_allclose(task.goal.vertices[clamp], rest[clamp], atol=1e-9)
    held = task.tool_vertices(rest)
    assert len(pad_equalities(task.world.model, ARM_NAME)) == len(held) == 9
    # the tool centre at the start sits on the held face's centroid (the arm was placed there)
    np.testing.assert_allclose(task.tool_point(task.start_q), rest[held].mean(axis=0), atol=1e-9)
    move = np.linalg.norm(task.tool_point(task.goal.q) - task.tool_point(task.start_q))
    assert 0.02 - 1e-3 <= move <= 0.06 + 1e-3
    error = np.mean(np.linalg.norm(task.ground_truth() - task.goal.vertices, axis=1))
    assert error > task.success.tolerance  # the goal is not the start
    assert task.object_info.keypoints is not None and len(task.object_info.keypoints) == 4
    assert max(task.object_info.keypoints) < len(rest)
    frame = task.camera.capture()
    assert np.count_nonzero(frame.segmentation == task.object_info.label) > 1000


def hidden_by_the_arm(frame, points: np.ndarray) -> np.ndarray:
    """(N,) whether the arm lies in front of each world point (N, 3) where it projects in ``frame``."""
    uf, vf, z = project(points, frame.intrinsics, frame.T_world_cam)
    u, v, k = np.rint(uf).astype(int), np.rint(vf).astype(int), frame.intrinsics
    assert np.all((z > 0) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)), "the bar leaves the image"
    return (frame.segmentation[v, u] == ROBOT_LABEL) & (frame.depth[v, u] < z - 3e-3)


def clamped_half_hidden(seed: int, overrides: tuple[str, ...] = ()) -> tuple[int, bool]:
    """(how many of the clamped half's front and top vertices the arm hides at the start and the
    goal of ``seed``, whether the arm hides any top vertex of the held end at the goal)."""
    task = build(resolve("sponge-shape-v0", Method(), seed, (*SMALL, *overrides)), "task")
    try:
        nx, ny, nz = task.config.object.count
        seen = sorted({task._grid(ix, iy, iz) for ix in range(nx // 2) for iy in range(ny) for iz in range(nz)
                       if iy == 0 or iz == nz - 1})  # the front (-y, towards the camera) and top faces
        hidden = sum(int(hidden_by_the_arm(frame, vertices[seen]).sum()) for frame, vertices in
                     ((task.camera.capture(), task.ground_truth()), (task.goal.frame, task.goal.vertices)))
        held_top = [task._grid(nx - 1, iy, nz - 1) for iy in range(ny)]
        return hidden, bool(hidden_by_the_arm(task.goal.frame, task.goal.vertices[held_top]).any())
    finally:
        task.close()


@pytest.mark.sim
def test_the_arm_hides_no_part_of_the_clamped_half_from_the_camera():
    """001 Remark 2: camera and arm are placed so the arm does not occlude the object; only the tool
    may hide the held end. Seeds 0, 1, 5 and 7, whose goals the first camera (0.85 m up, across the
    forearm) saw with 2-7 of the clamped half's front and top vertices hidden."""
    found = [clamped_half_hidden(seed) for seed in (0, 1, 5, 7)]
    assert [hidden for hidden, _ in found] == [0, 0, 0, 0]
    assert any(tool for _, tool in found)  # the check sees the tool where it hides the held end
    assert clamped_half_hidden(1, ("camera.position=[0.05, -0.4, 0.85]",))[0] > 0  # and the first camera's forearm


@pytest.mark.sim
def test_the_papers_method_reaches_the_goal_inside_its_funnels(tmp_path):
    run = resolve("sponge-shape-v0", Method(), 5, SMALL)
    assert run.method == Method("fuzzy", "keypoints-oracle", "ppc")
    m = run_one(run, tmp_path)
    assert m["success"], m["failure_reason"]
    assert m["gt_shape_error_m"] < 0.005 and m["steady_state_total_point_error_m"] < 0.005
    assert m["funnel_violations"] == 0
    assert m["limits"]["within_limits"] and m["limits"]["max_velocity_ratio"] <= 1.0 + 1e-9
    folder = tmp_path / "sponge-shape-v0" / "fuzzy+keypoints-oracle+ppc" / "seed5"
    assert (folder / "funnel.png").stat().st_size > 0 and (folder / "keypoints.png").stat().st_size > 0


@pytest.mark.sim
@pytest.mark.parametrize("env_id", [e for e, t in ENV_TASKS.items() if t in TASKS_001])
def test_each_arm_task_env_passes_the_checker(env_id):
    overrides = (*SMALL, "perception.num_points=512", "success.max_time_s=0.3", "success.hold_s=0.1")
    env = gym.make(env_id, overrides=overrides)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=2)
    assert obs["cloud"].shape == (512, 3) and info["gt_error"] > 0
    env.close()


def test_each_task_runs_ppc_with_its_funnels_from_001_and_other_controllers_untouched():
    rope = resolve("rope-docking-v0", Method(), 0, ()).configs["controller"]
    assert rope.rho_inf == (0.012, 0.015, 0.012) and rope.tau == (0.03, 0.03, 0.03)
    scarf = resolve("scarf-dressing-v0", Method(), 0, ("controller.tau=[1, 1, 1]",)).configs["controller"]
    assert scarf.rho_inf == (0.02, 0.02, 0.02) and scarf.tau == (1.0, 1.0, 1.0)  # the user's word is last
    sponge = resolve("sponge-shape-v0", Method(), 0, ()).configs["controller"]
    assert sponge.rho_inf == (0.01, 0.01, 0.01) and sponge.tau == (0.05, 0.07, 0.07)
    gain = resolve("rope-docking-v0", Method("broyden", "keypoints-oracle", "gain-servo"), 0, ())
    assert not hasattr(gain.configs["controller"], "tau")
