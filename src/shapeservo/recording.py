"""A session in one ROS 2 bag (mcap, zstd chunks): every frame an episode captured, its goal, and every servo
tick's robot state and command (``shapeservo run ... --record DIR``; issue 12).

Topics (a robotics user opens the bag in Foxglove, rosbags or ``ros2 bag``):

- ``/camera/...`` (``robots/rosbag.py``'s defaults): each captured frame's depth (64FC1), colour
  (rgb8), labels (32SC1, simulated frames), CameraInfo and camera pose;
- ``/shapeservo/goal/camera/...``: the goal's frame, the same way, after the frames of its path
  when the task kept them (``Goal.path``; a goal given as a feature has none);
- ``/shapeservo/frames`` (std_msgs/String, JSON): one entry per capture, in order: its stamp,
  its role in the loop ("explore"; "follow", a frame a tracker followed between the exploration's
  readings; "servo start", "servo"), the robot coordinate q the loop
  paired it with, the robot's clock when the loop asked for it (a servo frame's is its tick's),
  its stamp and camera pose exactly (the bag's stamps are nanoseconds, its poses quaternions),
  ``refused``: why the loop's frame gate refused it (null: accepted), and ``repeat`` when the
  camera gave the previous frame again (a frozen camera; not stored twice);
- ``/shapeservo/state``, ``/shapeservo/command`` (sensor_msgs/JointState): every servo tick's q
  and the command u Safety sent, named by the command space's labels;
- ``/shapeservo/run`` (std_msgs/String, JSON): the run (task, stages, seed, every config), the
  object's facts the stages were reset with, the command labels, the goal frame's exact stamp and
  pose and its path's (or the goal feature s).

``read_session`` reads it back for ``shapeservo replay``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shapeservo.errors import BadInput, CorruptFile
from shapeservo.robots.rosbag import (
    COLOR_TOPIC,
    DEPTH_TOPIC,
    INFO_TOPIC,
    POSE_TOPIC,
    SEGMENTATION_TOPIC,
    BagWriter,
    RosbagCameraConfig,
    bag_topics,
    read_joint_states,
    read_texts,
)
from shapeservo.tasks import Goal
from shapeservo.types import Frame, ObjectInfo

RUN_TOPIC = "/shapeservo/run"
FRAMES_TOPIC = "/shapeservo/frames"
STATE_TOPIC = "/shapeservo/state"
COMMAND_TOPIC = "/shapeservo/command"
GOAL_PREFIX = "/shapeservo/goal"
SESSION = "session"  # the bag's folder in a --record folder
FORMAT = 2  # the layout above; read_session also reads 1 (a goal path listed or not: _listed_path)
READS = (1, FORMAT)
ROLES = ("explore", "follow", "servo start", "servo")


class SessionRecorder:
    """The loop's Observer (``loop.Observer``) writing a new bag at ``path``: ``run`` is the
    resolved run as a dict (``ResolvedRun.as_dict()``), ``info`` the object's facts, ``goal`` the
    task's goal (its frame, or its feature), ``labels`` the command space's. ``close()`` finishes
    the bag. A write that fails is a CorruptFile naming the bag (the episode then
    stops: a recording with holes would replay something else)."""

    def __init__(self, path: str | Path, run: dict[str, Any], info: ObjectInfo, goal: Goal,
                 labels: tuple[str, ...]) -> None:
        self.path = Path(path)
        self.labels = tuple(labels)
        self._bag = BagWriter(self.path, storage="mcap", depth_encoding="64FC1", compress=True)
        self._last: Frame | None = None  # the last frame stored
        self._logged = -1.0  # the last entry's log time (s): entries must be logged in order
        given = ({"s": np.asarray(goal.s, dtype=float).tolist()} if goal.frame is None else
                 {**_exact(goal.frame), "path": [_exact(f) for f in goal.path]})
        header = {"format": FORMAT, "run": run, "object_info": dataclasses.asdict(info), "labels": list(self.labels),
                  "goal": given}
        self._write(lambda: self._bag.write_text(RUN_TOPIC, 0.0, json.dumps(header)))
        for frame in (*goal.path, goal.frame) if goal.frame is not None else ():
            self._write(lambda frame=frame: self._bag.write_frame(frame, prefix=GOAL_PREFIX))

    def _write(self, write: Callable[[], object]) -> None:
        try:
            write()
        except BadInput as exc:
            raise CorruptFile(f"{self.path}: the session cannot be recorded ({exc})") from exc

    def frame(self, role: str, frame: Frame, q: np.ndarray, clock: float, refused: str | None) -> None:
        last = self._last
        repeat = last is not None and frame.stamp <= last.stamp
        if repeat and not (np.array_equal(frame.depth, last.depth) and np.array_equal(frame.T_world_cam,
                                                                                      last.T_world_cam)):
            raise CorruptFile(f"{self.path}: a frame stamped {frame.stamp} s, older than the last one recorded "
                              f"({last.stamp} s) and not the same frame, cannot be recorded in order")
        self._logged = max(frame.stamp, self._logged + 1e-9)
        entry = {**_exact(frame), "role": role, "q": np.asarray(q, dtype=float).tolist(), "clock": clock,
                 "refused": refused, "repeat": repeat}
        if not repeat:
            self._write(lambda: self._bag.write_frame(frame))
            self._last = frame
        self._write(lambda: self._bag.write_text(FRAMES_TOPIC, self._logged, json.dumps(entry)))

    def tick(self, stamp: float, q: np.ndarray, u: np.ndarray) -> None:
        self._write(lambda: (self._bag.write_joint_state(STATE_TOPIC, stamp, q, self.labels),
                             self._bag.write_joint_state(COMMAND_TOPIC, stamp, u, self.labels)))

    def close(self) -> None:
        self._bag.close()


def _exact(frame: Frame) -> dict[str, Any]:
    """A frame's stamp and pose as JSON numbers (Python writes a float's shortest exact repr)."""
    return {"stamp": frame.stamp, "pose": frame.T_world_cam.tolist()}


def exactly(frame: Frame, stamp: float, pose: np.ndarray) -> Frame:
    """``frame`` (read from the bag) with its exact ``stamp`` (s) and ``pose`` (4, 4), as recorded
    beside it (the bag's own are nanoseconds and a quaternion)."""
    return dataclasses.replace(frame, stamp=float(stamp), T_world_cam=np.asarray(pose, dtype=float))


@dataclass(frozen=True)
class FrameEntry:
    """One capture of the session: its frame's stamp and pose (4, 4), its role, the q (n,) the
    loop paired it with, the robot's clock then, why the frame gate refused it (None: accepted),
    and whether it repeats the previous frame (then no frame of its own lies in the bag)."""

    stamp: float
    pose: np.ndarray
    role: str
    q: np.ndarray
    clock: float
    refused: str | None
    repeat: bool


@dataclass(frozen=True)
class Session:
    """A recorded session: ``run`` (the resolved run's dict), ``object_info``, ``labels``, the
    goal's and the episode's camera streams (``RosbagCameraConfig``; no goal stream for a goal
    given as its feature), ``goal`` the goal frame's exact stamp and pose and its ``path`` (the
    same for each frame of ``Goal.path``, oldest first; empty in a format-1 bag, recorded before
    paths were kept), or its feature s, ``frames`` the captures in order, and the servo ticks: ``tick_t``
    (T,) robot clock, ``tick_q`` (T, n), ``tick_u`` (T, n)."""

    path: Path
    run: dict[str, Any]
    object_info: ObjectInfo
    labels: tuple[str, ...]
    goal_camera: RosbagCameraConfig | None
    camera: RosbagCameraConfig
    goal: dict[str, Any]
    frames: tuple[FrameEntry, ...]
    tick_t: np.ndarray
    tick_q: np.ndarray
    tick_u: np.ndarray


def _camera(path: Path, prefix: str, topics: dict[str, str]) -> RosbagCameraConfig:
    """The stream of topics led by ``prefix``; colour and labels where the bag has them."""
    def present(topic: str) -> str | None:
        return prefix + topic if prefix + topic in topics else None

    return RosbagCameraConfig(str(path), depth_topic=prefix + DEPTH_TOPIC, color_topic=present(COLOR_TOPIC),
                              info_topic=prefix + INFO_TOPIC, pose_topic=prefix + POSE_TOPIC, pair_tolerance=0.0,
                              segmentation_topic=present(SEGMENTATION_TOPIC))


def _json(path: Path, topic: str, text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CorruptFile(f"{path}: topic {topic}: not JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise CorruptFile(f"{path}: topic {topic}: expected a JSON object, got {type(value).__name__}")
    return value


def _entry(path: Path, item: dict[str, Any], n: int) -> FrameEntry:
    """One /shapeservo/frames entry of a session whose robot has n coordinates."""
    bad = f"{path}: topic {FRAMES_TOPIC}: a malformed entry {item!r}"
    try:
        refused = item["refused"]
        entry = FrameEntry(float(item["stamp"]), np.asarray(item["pose"], dtype=float).reshape(4, 4),
                           str(item["role"]), np.asarray(item["q"], dtype=float), float(item["clock"]),
                           None if refused is None else str(refused), bool(item["repeat"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CorruptFile(f"{bad} ({exc})") from exc
    if entry.role not in ROLES:
        raise CorruptFile(f"{path}: topic {FRAMES_TOPIC}: unknown role {entry.role!r}, expected one of {ROLES}")
    if entry.q.shape != (n,) or not (np.all(np.isfinite(entry.q)) and np.all(np.isfinite(entry.pose))):
        raise CorruptFile(f"{bad}: q must be {n} finite numbers and the pose a finite 4 x 4")
    return entry


def _listed_path(given: dict[str, Any], version: int) -> list[dict[str, Any]]:
    """The goal's path as the run description lists it: required from format 2 on; in format 1
    absent (none kept) or, in bags written while paths were new, present."""
    return given["path"] if version > 1 else given.get("path", [])


def _stamped(given: dict[str, Any]) -> dict[str, Any]:
    """A recorded frame's exact stamp (s) and pose (4, 4) from its JSON."""
    return {"stamp": float(given["stamp"]), "pose": np.asarray(given["pose"], dtype=float).reshape(4, 4)}


def read_session(path: str | Path) -> Session:
    """The session recorded at ``path`` by SessionRecorder; CorruptFile when it cannot be read or
    is not one, BadInput naming the topic when one is missing."""
    path = Path(path)
    runs = read_texts(path, RUN_TOPIC)
    if len(runs) != 1:
        raise CorruptFile(f"{path}: topic {RUN_TOPIC}: expected one run description, got {len(runs)}")
    header = _json(path, RUN_TOPIC, runs[0])
    if type(header.get("format")) is not int or header["format"] not in READS:
        raise CorruptFile(f"{path}: recording format {header.get('format')!r}, this version reads {READS}")
    try:
        info = ObjectInfo(**header["object_info"])
        labels = tuple(str(label) for label in header["labels"])
        run = dict(header["run"])
        given = header["goal"]
        goal = ({"s": np.asarray(given["s"], dtype=float)} if "s" in given else
                {**_stamped(given), "path": [_stamped(f) for f in _listed_path(given, header["format"])]})
    except (KeyError, TypeError, ValueError, BadInput) as exc:
        raise CorruptFile(f"{path}: topic {RUN_TOPIC}: an incomplete run description ({exc})") from exc
    n = len(labels)
    frames = tuple(_entry(path, _json(path, FRAMES_TOPIC, text), n) for text in read_texts(path, FRAMES_TOPIC))
    topics = bag_topics(path)
    (t, q), (t_u, u) = (read_joint_states(path, topic) if topic in topics else (np.zeros(0), np.zeros((0, n)))
                        for topic in (STATE_TOPIC, COMMAND_TOPIC))
    q, u = (v.reshape(0, n) if not len(v) else v for v in (q, u))  # a topic without messages
    if not np.array_equal(t, t_u) or q.shape != (len(t), n) or u.shape != (len(t), n):
        raise CorruptFile(f"{path}: {STATE_TOPIC} and {COMMAND_TOPIC} must hold one {n}-vector per tick, stamped "
                          f"alike; got {q.shape} and {u.shape}")
    goal_camera = None if "s" in goal else _camera(path, GOAL_PREFIX, topics)
    return Session(path, run, info, labels, goal_camera, _camera(path, "", topics), goal, frames, t, q, u)
