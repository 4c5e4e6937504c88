"""MuJoCo: a rendered plane at a known height, divergence detection, closed-loop rope tasks."""

import ast
import json
import multiprocessing
from pathlib import Path

import mujoco
import numpy as np
import pytest

import shapeservo
from shapeservo.bench.runner import run_one
from shapeservo.builder import Method, resolve
from shapeservo.errors import BadInput, RenderingUnavailable, SimulationDiverged
from shapeservo.perception.backproject import backproject
from shapeservo.sim.camera import CameraConfig, SimCamera, camera_xml
from shapeservo.sim.world import SimWorld
from tests.conftest import SMALL_SIM

pytestmark = pytest.mark.sim


def plane_world(height: float, camera: CameraConfig) -> SimWorld:
    xml = f"""<mujoco><visual><global offwidth="{camera.width}" offheight="{camera.height}"/></visual>
      <worldbody><geom type="box" size="3 3 0.05" pos="0 0 {height - 0.05}"/>{camera_xml(camera)}
      <body><freejoint/><geom type="sphere" size="0.01" pos="0 0 5"/></body></worldbody></mujoco>"""
    return SimWorld(mujoco.MjModel.from_xml_string(xml))


def test_rendered_plane_backprojects_to_its_height():
    cfg = CameraConfig(width=320, height=240, position=(0.3, -0.8, 1.2), lookat=(0.0, 0.2, 0.25))
    camera = SimCamera(plane_world(0.25, cfg), cfg)
    frame = camera.capture()
    camera.close()
    pts = backproject(frame.depth, frame.intrinsics, frame.T_world_cam, np.ones(frame.depth.shape, bool))
    assert len(pts) > 0.9 * frame.depth.size
    assert np.max(np.abs(pts[:, 2] - 0.25)) < 1e-3


def _camera_in_child(queue) -> None:
    cfg = CameraConfig(width=32, height=24)
    try:
        SimCamera(plane_world(0.25, cfg), cfg).capture()
        queue.put("rendered")
    except RenderingUnavailable as exc:
        queue.put(f"refused: {exc}")


def test_a_process_forked_after_rendering_refuses_to_render_instead_of_hanging():
    # gymnasium's AsyncVectorEnv forks by default on Linux; a child forked from a process that had
    # rendered hung in its first render (EGL does not survive fork). spawn is the way, and still works
    cfg = CameraConfig(width=32, height=24)
    camera = SimCamera(plane_world(0.25, cfg), cfg)
    camera.capture()
    camera.close()
    for method, expected in (("fork", "refused: this process"), ("spawn", "rendered")):
        context = multiprocessing.get_context(method)
        queue = context.Queue()
        child = context.Process(target=_camera_in_child, args=(queue,))
        child.start()
        child.join(timeout=120)
        if child.is_alive():
            child.kill()
            pytest.fail(f"the {method}ed child hung")
        answer = queue.get(timeout=5)
        assert answer.startswith(expected), answer
        if method == "fork":
            assert "context='spawn'" in answer


def test_non_finite_state_raises_simulation_diverged():
    cfg = CameraConfig()
    world = plane_world(0.0, cfg)
    world.data.qvel[:] = np.inf
    with pytest.raises(SimulationDiverged):
        world.step(5)


def _run(feature, seed, tmp_path, extra=()):
    run = resolve("rope-reshape-v0", Method("broyden", feature, "gain-servo"), seed, (*SMALL_SIM, *extra))
    return run_one(run, tmp_path)


def test_oracle_servo_reaches_the_goal_within_1mm(tmp_path):
    m = _run("oracle-vertices", 101, tmp_path, ("loop.min_time_s=10.0",))
    assert m["success"] and m["gt_shape_error_m"] < 1e-3


def test_pixel_servo_reaches_the_goal_within_3mm_and_writes_results(tmp_path):
    m = _run("rope-curve", 102, tmp_path)
    assert m["success"] and m["gt_shape_error_m"] < 3e-3
    folder = tmp_path / "rope-reshape-v0" / "broyden+rope-curve+gain-servo" / "seed102"
    for name in ("metrics.json", "config.yaml", "errors.png", "trajectory.npz"):
        assert (folder / name).stat().st_size > 0
    assert json.loads((folder / "metrics.json").read_text())["success"] is True


def test_half_stiffness_rope_with_pixels(tmp_path):
    m = _run("rope-curve", 103, tmp_path, ("object.stiffness_scale=0.5",))
    assert m["success"] and m["gt_shape_error_m"] < 3e-3


def test_same_seed_gives_identical_metrics(tmp_path):
    a = _run("rope-curve", 104, tmp_path / "a", ("loop.min_time_s=2.0", "loop.explore_samples=8"))
    b = _run("rope-curve", 104, tmp_path / "b", ("loop.min_time_s=2.0", "loop.explore_samples=8"))
    drop = {"wall_time_s", "latency_ms"}
    assert {k: v for k, v in a.items() if k not in drop} == {k: v for k, v in b.items() if k not in drop}


def test_colour_and_depth_mask_matches_the_segmentation_render():
    from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
    from shapeservo.tasks.rope_reshape import RopeReshapeTask

    run = resolve("rope-reshape-v0", Method(), 0, (*SMALL_SIM, "camera.rgb=true"))
    task = RopeReshapeTask(run.configs["task"], seed=0)
    frame = task.camera.capture()
    task.close()
    truth = DepthPerception(DepthPerceptionConfig(mask="segmentation")).mask(frame)
    colour = DepthPerception(DepthPerceptionConfig(mask="hsv", depth_range=(0.2, 2.0))).mask(frame)
    iou = (truth & colour).sum() / (truth | colour).sum()
    assert truth.sum() > 200 and iou > 0.8


def test_no_gl_context_is_a_typed_error():
    import os
    import subprocess
    import sys

    code = ("from shapeservo.errors import RenderingUnavailable\n"
            "from shapeservo.tasks.rope_reshape import RopeReshapeTask\n"
            "try:\n    RopeReshapeTask()\n"
            "except RenderingUnavailable as e:\n    print('typed:', 'MUJOCO_GL=egl' in str(e))\n")
    env = {**os.environ, "MUJOCO_GL": "glfw", "DISPLAY": ""}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env).stdout
    assert "typed: True" in out


def test_only_sim_imports_mujoco():
    """sim/__init__ defaults MUJOCO_GL to egl before mujoco's first import; a module elsewhere that
    imports mujoco itself can come first and leave a headless `shapeservo run` without a context."""
    root = Path(shapeservo.__file__).parent
    offenders = []
    for path in root.rglob("*.py"):
        if path.relative_to(root).parts[0] == "sim":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(root)}: {n}" for n in names if n.split(".")[0] == "mujoco"]
    assert offenders == []


def test_a_task_that_cannot_be_built_is_a_recorded_failure(tmp_path):
    m = _run("oracle-vertices", 105, tmp_path, ("goal.displacement_min=0.6", "goal.displacement_max=0.7"))
    assert m["success"] is False and m["failure_reason"].startswith("build/task: BadInput: rope-reshape-v0: no goal")
    folder = tmp_path / "rope-reshape-v0" / "broyden+oracle-vertices+gain-servo" / "seed105"
    assert json.loads((folder / "metrics.json").read_text())["failure_reason"] == m["failure_reason"]


def test_a_tick_that_is_not_whole_physics_steps_is_refused_before_the_run():
    """It used to fail at the exploration's first move, after the build and the goal."""
    with pytest.raises(BadInput, match="duration 0.001 s is not a whole number of 0.002 s physics steps"):
        resolve("rope-reshape-v0", Method(feature="oracle-vertices"), 106, ("loop.rate_hz=1000",))


def test_the_rope_task_hands_its_radius_and_label_to_the_stages():
    from shapeservo.features.rope_curve import RopeCurveFeature
    from shapeservo.tasks.rope_reshape import RopeReshapeTask
    from shapeservo.types import OBJECT_LABEL

    run = resolve("rope-reshape-v0", Method(), 0, (*SMALL_SIM, "object.radius=0.009", "camera.width=64",
                                                   "camera.height=48"))
    task = RopeReshapeTask(run.configs["task"], seed=0)
    try:
        assert task.object_info.radius == 0.009 and task.object_info.label == OBJECT_LABEL
        assert task.robot.command_space.max_separation == pytest.approx(0.72)
    finally:
        task.close()
    with pytest.raises(BadInput, match="spacing"):
        resolve("rope-reshape-v0", Method(), 0, ("object.radius=0.012",))
    feature = RopeCurveFeature()
    feature.reset(task.object_info)
    assert feature.surface_offset == pytest.approx(np.pi / 4 * 0.009)


def test_depth_noise_follows_the_seed_and_the_goals_path_does_not_shift_it():
    """camera.depth_noise: the goal's frame and the first episode's frames draw the same noise
    whether the goal's path was kept; the episodes' stream goes on through a reset and
    restart_noise(EPISODE_NOISE) draws the first episode's again; another seed draws other noise
    (the noise being the frame less a noise-free render of the same instant)."""
    from dataclasses import replace

    from shapeservo.builder import build
    from shapeservo.tasks.sim_task import EPISODE_NOISE

    def noise_of(task, frame):
        clean = SimCamera(task.world, replace(task.config.camera, depth_noise=0.0))
        try:
            depth = clean.capture().depth
        finally:
            clean.close()
        return frame.depth - depth

    noisy = (*SMALL_SIM, "camera.width=64", "camera.height=48", "camera.depth_noise=0.002")
    frames = {}
    for seed, keep in ((0, False), (0, True), (1, False)):
        keep_path = f"goal.keep_path={str(keep).lower()}"
        task = build(resolve("rope-reshape-v0", Method(), seed, (*noisy, keep_path)), "task")
        try:
            assert (len(task.goal.path) > 10) if keep else not task.goal.path
            first = task.camera.capture()
            task.reset()
            assert not np.array_equal(first.depth, task.camera.capture().depth)  # the stream goes on
            task.restart_noise(EPISODE_NOISE)
            assert np.array_equal(first.depth, task.camera.capture().depth)
            frames[seed, keep] = task.goal.frame.depth, first.depth, noise_of(task, first)
        finally:
            task.close()
    for a, b in zip(frames[0, False], frames[0, True]):
        assert np.array_equal(a, b)
    noise0, noise1 = frames[0, False][2], frames[1, False][2]
    returned = (noise0 != 0) & (noise1 != 0)
    assert returned.sum() > 100 and 0.0015 < noise0[returned].std() < 0.0025
    assert np.corrcoef(noise0[returned], noise1[returned])[0, 1] < 0.2
