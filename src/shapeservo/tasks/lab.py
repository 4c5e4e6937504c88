"""lab-v0: the loop on real devices, from a lab file (``configs/lab.example.yaml``; issue 12).

The lab file is a preset of this task's config (``camera``, ``robot``, ``object``, ``goal``,
``success``) and of the stages' (``perception``: the object's colour ranges, ``loop``: the
exploration's amplitude and speed, ...), with ``task: lab-v0`` at its top:

    shapeservo goal capture --config lab.yaml --out goal.npz    # the goal's frame, from the camera
    shapeservo run --config lab.yaml --model broyden --feature fpfh-pca --controller gain-servo

The camera: a RealSense (live by serial, or a ``.db3`` recording) or a ROS bag (``robots/``); the
robot: a UR arm over ur_rtde (``robots/ur.py``), whose velocity and workspace limits are the
command space Safety enforces. The camera's frames are stamped with the robot's clock when they
arrive (a camera's own clock is not the arm's; the loop's frame gate compares stamps with the
arm's clock), so a frame's age in the camera before it arrived is not checked; the cameras refuse
out-of-order frames themselves. A real object has no ground truth: success is never declared and
the servo runs ``success.max_time_s``; the metrics report the feature error. The robot's
``dry_run`` is on unless the lab file turns it off, and ``shapeservo run`` asks before the first
motion (``--yes`` skips the question).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shapeservo.errors import BadInput, CorruptFile
from shapeservo.extras import require
from shapeservo.robots import Camera, Robot
from shapeservo.robots.realsense import RealSenseCamera, RealSenseConfig
from shapeservo.robots.rosbag import RosbagCamera, RosbagCameraConfig
from shapeservo.robots.ur import URConfig, URRobot
from shapeservo.tasks import Goal, SuccessConfig
from shapeservo.types import CameraIntrinsics, Frame, ObjectInfo

CAMERAS = ("realsense", "rosbag")
URSIM_HOST = "192.168.56.101"  # the address docs/hardware.md gives URSim


@dataclass(frozen=True)
class LabCameraConfig:
    """kind: "realsense" or "rosbag", and that camera's settings."""

    kind: str = "realsense"
    realsense: RealSenseConfig = field(default_factory=RealSenseConfig)
    rosbag: RosbagCameraConfig = field(default_factory=RosbagCameraConfig)

    def __post_init__(self) -> None:
        if self.kind not in CAMERAS:
            raise BadInput(f"camera.kind must be one of {CAMERAS}, got {self.kind!r}")


@dataclass(frozen=True)
class LabConfig:
    """camera, robot (dry run unless turned off), object: its kind ("cloth", "rope", ...), goal:
    the goal's file, a frame (``shapeservo goal capture``) or a feature (an .npz holding ``s``, for
    the run's feature), success: the servo's time limit (there is no ground truth to succeed on)."""

    camera: LabCameraConfig = field(default_factory=LabCameraConfig)
    robot: URConfig = field(default_factory=lambda: URConfig(host=URSIM_HOST, dry_run=True))
    object: str = "object"
    goal: str = ""
    success: SuccessConfig = field(default_factory=SuccessConfig)


def eye_in_hand(cfg: LabConfig) -> bool:
    """Whether the lab's camera rides on the arm (a RealSense with ``hand_eye``)."""
    return cfg.camera.kind == "realsense" and cfg.camera.realsense.hand_eye is not None


def lab_camera(cfg: LabConfig, arm: URRobot | None = None) -> Camera:
    """The lab's camera, opened; an eye-in-hand one reads ``arm``'s tool pose at every capture
    (BadInput without an arm)."""
    camera = cfg.camera
    if camera.kind == "rosbag":
        return RosbagCamera(camera.rosbag)
    if not eye_in_hand(cfg):
        return RealSenseCamera(camera.realsense)
    if arm is None:
        raise BadInput("lab-v0: an eye-in-hand camera (camera.realsense.hand_eye) needs the arm's tool pose")
    return RealSenseCamera(camera.realsense, tool_pose=arm.tool_pose)


def capture_goal(cfg: LabConfig) -> Frame:
    """One frame of the lab's camera; an eye-in-hand camera reads the tool pose over a connection
    that sends nothing (a dry run)."""
    arm = URRobot(dataclasses.replace(cfg.robot, dry_run=True)) if eye_in_hand(cfg) else None
    try:
        camera = lab_camera(cfg, arm)
        try:
            return camera.capture()
        finally:
            camera.close()
    finally:
        if arm is not None:
            arm.close()


def save_frame(path: str | Path, frame: Frame) -> Path:
    """``frame`` as an .npz: depth (H, W) m, rgb (H, W, 3) and segmentation (H, W) where it has
    them, intrinsics, T_world_cam, stamp."""
    k = frame.intrinsics
    extra = {name: getattr(frame, name) for name in ("rgb", "segmentation") if getattr(frame, name) is not None}
    path = Path(path)
    np.savez_compressed(path, depth=frame.depth, T_world_cam=frame.T_world_cam, stamp=frame.stamp,
                        intrinsics=np.array([k.width, k.height, k.fx, k.fy, k.cx, k.cy]), **extra)
    return path


def load_goal(path: str | Path) -> Goal:
    """The goal in ``path``: a frame (``save_frame``) or a feature, an .npz holding ``s`` (m,);
    CorruptFile naming the file when it is neither."""
    path = Path(path)
    try:
        with np.load(path) as data:
            if "s" in data:
                return Goal(frame=None, vertices=None, s=np.array(data["s"], dtype=float))
            return Goal(frame=_frame(data), vertices=None)
    except (OSError, KeyError, ValueError, BadInput) as exc:
        raise CorruptFile(f"{path}: not a goal (a frame from shapeservo goal capture, or an .npz holding s): "
                          f"{exc}") from exc


def load_frame(path: str | Path) -> Frame:
    """The frame ``save_frame`` wrote; CorruptFile naming the file when it cannot be read."""
    path = Path(path)
    try:
        with np.load(path) as data:
            return _frame(data)
    except (OSError, KeyError, ValueError, BadInput) as exc:
        raise CorruptFile(f"{path}: not a goal frame (shapeservo goal capture writes one): {exc}") from exc


def _frame(data: Any) -> Frame:
    """The Frame of ``save_frame``'s arrays (an open .npz)."""
    w, h, fx, fy, cx, cy = data["intrinsics"]
    return Frame(depth=data["depth"], intrinsics=CameraIntrinsics(int(w), int(h), fx, fy, cx, cy),
                 T_world_cam=data["T_world_cam"], stamp=float(data["stamp"]),
                 rgb=data["rgb"] if "rgb" in data else None,
                 segmentation=data["segmentation"] if "segmentation" in data else None)


class RobotClockCamera:
    """``camera``'s frames, each stamped with ``robot``'s clock when it arrives."""

    def __init__(self, camera: Camera, robot: Robot) -> None:
        self.camera, self.robot = camera, robot

    def capture(self) -> Frame:
        frame = self.camera.capture()
        return dataclasses.replace(frame, stamp=self.robot.state().stamp)

    def close(self) -> None:
        self.camera.close()


class LabTask:
    """The Task protocol over the lab's devices: ``reset`` leaves the object where it is (the
    start is the scene as found), ``ground_truth`` is None."""

    config_class = LabConfig
    default_method = {"model": "broyden", "feature": "fpfh-pca", "controller": "gain-servo"}
    default_overrides = ("perception.mask=hsv",)
    # a real exploration is short (configs/lab.example.yaml: 20 samples, 21 percepts with the start),
    # which 30 components would not fit on
    stage_overrides = {"fpfh-pca": ("feature.components=10",)}
    name = "lab-v0"
    real = True  # shapeservo run asks before the first motion

    @staticmethod
    def check_ready(config: LabConfig) -> Goal:
        """The lab file's goal, read before any device is opened (``shapeservo run`` asks for it
        before its question): BadInput when the file names none, CorruptFile when it is no goal;
        MissingExtra when ur_rtde or the camera's library is not installed (dry runs need them too)."""
        if not config.goal:
            raise BadInput("lab-v0: goal is empty; capture one (shapeservo goal capture --config LAB --out "
                           "goal.npz) and name it in the lab file")
        goal = load_goal(config.goal)
        require("lab-v0's UR arm", "rtde_control", "rtde_receive")
        camera = config.camera.kind
        require(f"lab-v0's {camera} camera", "pyrealsense2" if camera == "realsense" else "rosbags")
        return goal

    def __init__(self, config: LabConfig, seed: int = 0) -> None:
        self.goal = self.check_ready(config)
        self.config, self.seed = config, seed
        self.success = config.success
        self.object_info = ObjectInfo(kind=config.object)
        self._arm = URRobot(config.robot)
        try:
            camera = lab_camera(config, self._arm)
        except BaseException:
            self._arm.close()
            raise
        self.robot: Robot = self._arm  # a runner may wrap it (LimitAudit); close() closes the arm itself
        self.camera = RobotClockCamera(camera, self._arm)

    def ground_truth(self) -> None:
        return None

    def reset(self) -> None:
        """Nothing to put back: a real episode starts from the scene as it is."""

    def close(self) -> None:
        try:
            self._arm.close()
        finally:
            self.camera.close()
