"""lab-v0: the loop on "real" devices from a lab file, here a ROS bag of rendered frames as the
camera and the ur_rtde fake as the arm: goal capture, the question before the first motion, dry
run by default, limits from the file, the end of the recording as bad frames."""

import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from shapeservo.builder import Method, build, resolve
from shapeservo.cli import cli
from shapeservo.errors import BadInput, CorruptFile, MissingExtra
from shapeservo.robots.rosbag import SEGMENTATION_TOPIC, BagWriter
from shapeservo.robots.safety import Safety
from shapeservo.tasks.lab import LabConfig, LabTask, load_frame, save_frame
from tests.conftest import SMALL_SIM
from tests.fake_rtde import FakeController, fake_modules

pytestmark = pytest.mark.sim

FRAMES = 18
SPEED = 0.02  # m/s, the file's tool speed limit
BOX = ([-0.5, -0.8, 0.0, -3.2, -3.2, -3.2], [0.5, 0.2, 0.8, 3.2, 3.2, 3.2])


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    """A ROS 2 bag of a simulated rope swung by its grippers, with the frames' labels."""
    path = tmp_path_factory.mktemp("lab") / "camera"
    run = resolve("rope-reshape-v0", Method("broyden", "rope-curve", "gain-servo"), 0, SMALL_SIM)
    task = build(run, "task")
    robot = Safety(task.robot)
    try:
        with BagWriter(path) as writer:
            for k in range(FRAMES):
                writer.write_frame(task.camera.capture())
                robot.apply(0.02 * np.sin(0.5 * k + np.arange(6)), 0.1)
    finally:
        task.close()
    return path


def _lab(tmp_path: Path, bag: Path, **robot) -> Path:
    lab = {"task": "lab-v0",
           "camera": {"kind": "rosbag", "rosbag": {"path": str(bag), "color_topic": None,
                                                   "segmentation_topic": SEGMENTATION_TOPIC}},
           "robot": {"host": "192.0.2.1", "kind": "tool_twist", "velocity_limit": [SPEED] * 3 + [0.1] * 3,
                     "position_lower": BOX[0], "position_upper": BOX[1], **robot},
           "object": "rope", "goal": str(tmp_path / "goal.npz"),
           "success": {"max_time_s": 3.0, "hold_s": 1.0},
           "perception": {"mask": "segmentation"},  # a recording of a simulated camera carries labels
           "feature": {"components": 2, "pose": False},
           "loop": {"explore_samples": 7, "explore_amplitude": 0.01, "max_bad_frames": 3}}
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(lab))
    return path


def _run(lab: Path, out: Path, *extra: str, stdin: str | None = None):
    return CliRunner().invoke(cli, ["run", "--config", str(lab), "--model", "broyden", "--feature", "fpfh-pca",
                                    "--controller", "gain-servo", "--out", str(out), *extra], input=stdin)


@pytest.fixture
def arm(monkeypatch) -> FakeController:
    controller = FakeController()
    for name, module in fake_modules(controller).items():
        monkeypatch.setitem(sys.modules, name, module)
    return controller


def test_goal_capture_then_a_run_within_the_files_limits(bag, tmp_path, arm):
    lab = _lab(tmp_path, bag, dry_run=False)
    captured = CliRunner().invoke(cli, ["goal", "capture", "--config", str(lab), "--out", str(tmp_path / "goal.npz")])
    assert captured.exit_code == 0, captured.output
    assert load_frame(tmp_path / "goal.npz").depth.shape == (240, 320)
    result = _run(lab, tmp_path / "out", "--yes")
    assert result.exit_code == 0, result.output
    metrics = yaml.safe_load(next((tmp_path / "out").rglob("metrics.json")).read_text())
    # the recording ends during the servo: its end is bad frames, and the episode says so
    assert metrics["failure_reason"] == "bad_frames" and not metrics["success"]
    sent = [np.array(call.args[0]) for call in arm.calls_to("speedL")]
    assert len(sent) > 100  # the exploration's moves and the servo's ticks, at the RTDE rate
    assert max(np.abs(v[:3]).max() for v in sent) <= SPEED + 1e-12
    assert arm.calls_to("speedStop")  # stopped at the end
    assert not arm.calls_to("speedJ")


def test_the_run_asks_before_the_first_motion_and_a_no_moves_nothing(bag, tmp_path, arm):
    save_frame(tmp_path / "goal.npz", _first_frame(bag))
    result = _run(_lab(tmp_path, bag, dry_run=False), tmp_path / "out", stdin="n\n")
    assert result.exit_code != 0 and "go on?" in result.output and "192.0.2.1" in result.output
    assert not arm.calls_to("speedL", "speedJ")


def test_the_robot_is_a_dry_run_unless_the_file_says_otherwise(bag, tmp_path, arm):
    save_frame(tmp_path / "goal.npz", _first_frame(bag))
    assert LabConfig().robot.dry_run
    result = _run(_lab(tmp_path, bag), tmp_path / "out", "--yes")
    assert result.exit_code == 0, result.output
    assert not arm.calls_to("speedL", "speedJ", "speedStop")  # a dry run opens no control interface


def test_a_lab_without_ur_rtde_is_refused_before_its_question_and_its_folders(bag, tmp_path, monkeypatch):
    """ur_rtde (the hardware extra) is asked for before the run asks to move the arm, dry runs too."""
    save_frame(tmp_path / "goal.npz", _first_frame(bag))
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # blocked, as where it is not installed
    result = _run(_lab(tmp_path, bag), tmp_path / "out", stdin="y\n")
    assert isinstance(result.exception, MissingExtra) and "go on?" not in result.output
    message = str(result.exception)
    assert "lab-v0's UR arm needs rtde_control" in message and "shapeservo[hardware]" in message
    assert not (tmp_path / "out").exists()


def test_a_lab_without_a_goal_or_with_a_broken_one_says_so(tmp_path):
    with pytest.raises(BadInput, match="goal capture"):
        LabTask(LabConfig())
    (tmp_path / "goal.npz").write_bytes(b"not a frame")
    with pytest.raises(CorruptFile, match="goal.npz"):
        load_frame(tmp_path / "goal.npz")
    result = CliRunner().invoke(cli, ["run", "--model", "broyden"])
    assert result.exit_code != 0 and "name a TASK" in result.output


def _first_frame(bag: Path):
    from shapeservo.robots.rosbag import RosbagCamera, RosbagCameraConfig

    camera = RosbagCamera(RosbagCameraConfig(str(bag), color_topic=None, segmentation_topic=SEGMENTATION_TOPIC))
    try:
        return camera.capture()
    finally:
        camera.close()


def test_the_example_lab_file_resolves_to_a_dry_run_within_its_limits():
    from shapeservo.config import preset_overrides, preset_task

    path = Path(__file__).parents[1] / "configs" / "lab.example.yaml"
    run = resolve(preset_task(path), Method(), 0, preset_overrides(path))
    lab = run.configs["task"]
    assert run.task == "lab-v0" and lab.robot.dry_run and lab.camera.kind == "realsense"
    space = lab.robot.command_space()
    assert space.kind == "tool_twist" and np.all(space.velocity_limit[:3] <= 0.02)
    assert run.configs["perception"].mask == "hsv" and run.configs["perception"].hue_range == (330.0, 20.0)


def test_lab_tasks_run_one_episode_at_a_time_and_a_failed_setup_is_an_error(bag, tmp_path, arm):
    lab = _lab(tmp_path, bag, dry_run=False)  # its goal file does not exist
    for command in (["bench", "--task", "lab-v0", "--config", str(lab)], ["perf", "--task", "lab-v0"]):
        result = CliRunner().invoke(cli, command)
        assert result.exit_code != 0 and "runs on real devices" in result.output
    result = _run(lab, tmp_path / "out", "--yes", "--record", str(tmp_path / "rec"))  # refused before the devices
    assert isinstance(result.exception, CorruptFile) and "not a goal" in str(result.exception)
    assert not (tmp_path / "out").exists() and not (tmp_path / "rec").exists() and not arm.calls_to("speedL")
    capture = CliRunner().invoke(cli, ["goal", "capture", "--config", str(lab), "--out", str(tmp_path / "goal")])
    assert capture.exit_code != 0 and ".npz" in capture.output
    capture = CliRunner().invoke(cli, ["goal", "capture", "--config", str(lab), "--out", str(tmp_path / "goal.npz"),
                                       "--set", "model.step=0.2"])  # a stage setting the capture would ignore
    assert capture.exit_code != 0 and "builds no model stage" in capture.output
    assert not (tmp_path / "goal.npz").exists()
    np.savez(tmp_path / "goal.npz", s=[0.5, -0.5])  # a goal, and a camera whose bag is not there: the devices fail
    gone = _lab(tmp_path, tmp_path / "no-bag", dry_run=False)
    result = _run(gone, tmp_path / "out", "--yes", "--record", str(tmp_path / "rec"))
    assert result.exit_code != 0 and "the devices could not be set up" in result.output
    assert "session recorded" not in result.output and not arm.calls_to("speedL")


def test_a_goal_given_as_a_feature_is_the_servos_goal_and_replays(bag, tmp_path, arm):
    lab = _lab(tmp_path, bag, dry_run=False)
    np.savez(tmp_path / "goal.npz", s=[0.5, -0.5])  # fpfh-pca with 2 components and no pose block
    result = _run(lab, tmp_path / "out", "--yes", "--record", str(tmp_path / "rec"))
    assert result.exit_code == 0, result.output
    live = np.load(tmp_path / "rec" / "trajectory.npz")
    np.testing.assert_array_equal(live["s_goal"], [0.5, -0.5])
    from shapeservo.recording import SESSION
    from shapeservo.replay import max_abs_difference, replay

    replayed = replay(tmp_path / "rec" / SESSION)
    assert replayed.s_goal.tolist() == [0.5, -0.5]
    assert max_abs_difference(replayed, tmp_path / "rec" / "trajectory.npz") == 0.0


def test_a_goal_feature_of_another_size_stops_the_episode_saying_so(bag, tmp_path, arm):
    np.savez(tmp_path / "goal.npz", s=[0.5, -0.5, 1.0])  # the run's feature has 2 components
    result = _run(_lab(tmp_path, bag, dry_run=False), tmp_path / "out", "--yes")
    assert result.exit_code == 0, result.output
    metrics = yaml.safe_load(next((tmp_path / "out").rglob("metrics.json")).read_text())
    assert "2 components" in metrics["failure_reason"]
