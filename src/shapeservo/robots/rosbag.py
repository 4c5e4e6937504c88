"""RGB-D recordings in ROS 1 and ROS 2 bags, read and written without a ROS installation.

``RosbagCamera`` replays a bag as a Camera: sensor_msgs/Image depth (16UC1 millimetres, 32FC1
or 64FC1 metres), optional rgb8/bgr8 colour paired to each depth image by header stamp, intrinsics from the
first sensor_msgs/CameraInfo, and the camera pose either fixed in the config or from a recorded
geometry_msgs/PoseStamped topic. ``BagWriter`` records Frames and sensor_msgs/JointState (robot
state q, commands u) into a new bag; ``read_joint_states`` reads those back.

The bags are read and written by rosbags (``pip install 'shapeservo[hardware]'``), imported only
when a bag is opened. A path ending in ``.bag`` is a ROS 1 bag; anything else a ROS 2 bag folder
(mcap or sqlite3 storage). Stamps are header stamps kept to the nanosecond; the writer logs each
message at its header stamp.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput, CorruptFile, FrameDropped, StaleFrame
from shapeservo.extras import require
from shapeservo.types import CameraIntrinsics, Frame, as_array, check_number

DEPTH_TOPIC = "/camera/depth/image_raw"
COLOR_TOPIC = "/camera/color/image_raw"
INFO_TOPIC = "/camera/color/camera_info"
POSE_TOPIC = "/camera/pose"
SEGMENTATION_TOPIC = "/camera/segmentation/image_raw"  # simulated frames' object labels (32SC1)
# REP 118: 16UC1 in millimetres, 32FC1 in metres; 64FC1 (metres, a float64 depth kept bit for bit) for sessions
DEPTH_ENCODINGS = ("16UC1", "32FC1", "64FC1")
COLOR_ENCODINGS = ("rgb8", "bgr8")
STORAGES = ("mcap", "sqlite3")

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"

_PIXELS = {"16UC1": ("uint16", 1), "32FC1": ("float32", 1), "64FC1": ("float64", 1), "rgb8": ("uint8", 3),
           "bgr8": ("uint8", 3), "32SC1": ("int32", 1)}
_MM = 1e-3  # metres per 16UC1 unit
_NS = 1_000_000_000  # nanoseconds per second
_IDENTITY = tuple(tuple(float(v) for v in row) for row in np.eye(4))


def _typestore(ros1: bool) -> Any:
    """The message definitions rosbags serialises with: ROS 1 Noetic or ROS 2 Humble."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _is_ros1(path: Path) -> bool:
    return path.suffix == ".bag"  # the rule rosbags' AnyReader decides by


MAX_STAMP = 9.2e9  # s: a bag's nanosecond stamps are int64 (about 292 years)


def to_ns(stamp: float) -> int:
    """A stamp (s) as the bag's nanoseconds."""
    return int(round(stamp * _NS))


def _header_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * _NS + int(msg.header.stamp.nanosec)


def _check_newer(path: Path, topic: str, ns: int, last: int | None) -> int:
    """``ns``, or StaleFrame naming the topic when it is not newer than ``last``."""
    if last is not None and ns <= last:
        raise StaleFrame(f"{path}: topic {topic}: stamp {ns / _NS:.9f} s is not newer than the previous one "
                         f"{last / _NS:.9f} s (frames out of order)")
    return ns


def pose_matrix(position: Sequence[float], quaternion_xyzw: Sequence[float]) -> np.ndarray:
    """(4, 4) transform from a position (3,) and a unit quaternion (x, y, z, w) as in geometry_msgs/Pose."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    T[:3, 3] = position
    return T


# ---------------------------------------------------------------------------------------------- reading


def _pixels(msg: Any, topic: str, dtype: str, channels: int) -> np.ndarray:
    """(H, W, channels) array of ``dtype`` from an Image's rows of ``step`` bytes (padding dropped)."""
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dt.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < step * h:
        raise BadInput(f"topic {topic}: {data.size} bytes with step {step} do not hold a {w}x{h} "
                       f"{msg.encoding} image")
    rows = np.ascontiguousarray(data[: step * h].reshape(h, step)[:, :row])
    return rows.view(dt).reshape(h, w, channels)


def decode_depth(msg: Any, topic: str, encodings: Sequence[str] = DEPTH_ENCODINGS) -> np.ndarray:
    """(H, W) float64 metres from a 16UC1 (mm), 32FC1 or 64FC1 (m) Image; non-finite or negative -> 0."""
    if msg.encoding not in encodings:
        raise BadInput(f"topic {topic}: depth encoding {msg.encoding!r}, expected one of {tuple(encodings)}")
    if msg.encoding == "16UC1":
        depth = _pixels(msg, topic, "u2", 1)[..., 0] * _MM
    else:
        depth = _pixels(msg, topic, "f8" if msg.encoding == "64FC1" else "f4", 1)[..., 0].astype(np.float64)
    depth[~(np.isfinite(depth) & (depth > 0))] = 0.0  # REP 117: NaN, +-inf mean no return
    return depth


def decode_color(msg: Any, topic: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an rgb8 or bgr8 Image."""
    if msg.encoding not in COLOR_ENCODINGS:
        raise BadInput(f"topic {topic}: colour encoding {msg.encoding!r}, expected one of {COLOR_ENCODINGS}")
    rgb = _pixels(msg, topic, "u1", 3)
    return rgb[..., ::-1].copy() if msg.encoding == "bgr8" else rgb


def decode_labels(msg: Any, topic: str) -> np.ndarray:
    """(H, W) int32 labels from a 32SC1 Image (a simulated frame's segmentation)."""
    if msg.encoding != "32SC1":
        raise BadInput(f"topic {topic}: segmentation encoding {msg.encoding!r}, expected '32SC1'")
    return _pixels(msg, topic, "i4", 1)[..., 0].astype(np.int32)


def decode_intrinsics(msg: Any, topic: str) -> CameraIntrinsics:
    """Pinhole intrinsics from a CameraInfo's K (ROS 2 ``k``, ROS 1 ``K``) and image size."""
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64)
    try:
        return CameraIntrinsics(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]), float(k[5]))
    except BadInput as exc:
        raise BadInput(f"topic {topic}: CameraInfo does not hold pinhole intrinsics: {exc}") from exc


def decode_pose(msg: Any, topic: str) -> np.ndarray:
    """(4, 4) T_world_cam from a PoseStamped."""
    p, q = msg.pose.position, msg.pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not (np.all(np.isfinite(quat)) and abs(np.linalg.norm(quat) - 1.0) < 1e-3):
        raise BadInput(f"topic {topic}: orientation {quat} is not a unit quaternion")
    return pose_matrix([p.x, p.y, p.z], quat)


def check_bag_path(path: Path) -> None:
    """CorruptFile unless ``path`` can be a bag: a file (ROS 1) or a folder with its metadata.yaml
    (ROS 2; a recorder writes it last, so a recording killed before its end has none)."""
    if not path.exists():
        raise CorruptFile(f"{path}: no such bag (a ROS 1 .bag file or a ROS 2 bag folder)")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise CorruptFile(f"{path}: no metadata.yaml: not a ROS 2 bag folder, or a recording that never finished")


class _BagReader:
    """An open bag whose every rosbags failure is a CorruptFile and every missing topic a BadInput."""

    def __init__(self, path: Path) -> None:
        require("reading a bag", "rosbags")
        from rosbags.highlevel import AnyReader

        self.path = path
        check_bag_path(path)
        try:
            self._reader = AnyReader([path], default_typestore=_typestore(False))
            self._reader.open()
        except Exception as exc:  # rosbags raises its reader errors, OSError or a database error here
            raise CorruptFile(f"{path}: cannot open the bag ({type(exc).__name__}: {exc})") from exc

    def topics(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self._reader.connections}

    def connections(self, topic: str, msgtype: str) -> list[Any]:
        """The bag's connections on ``topic``; BadInput if it has none or they carry another type."""
        found = [c for c in self._reader.connections if c.topic == topic]
        if not found:
            present = sorted({c.topic for c in self._reader.connections})
            raise BadInput(f"{self.path}: no topic {topic!r}; topics present: {present}")
        if wrong := sorted({c.msgtype for c in found} - {msgtype}):
            raise BadInput(f"{self.path}: topic {topic} carries {wrong}, expected {msgtype}")
        return found

    def messages(self, connections: list[Any]) -> Iterator[tuple[str, Any]]:
        """(topic, message) in log-time order; a read or decode failure is a CorruptFile."""
        stream = self._reader.messages(connections=connections)
        while True:
            try:
                connection, _, raw = next(stream)
                msg = self._reader.deserialize(raw, connection.msgtype)
            except StopIteration:
                return
            except Exception as exc:  # a truncated database or chunk fails only when it is read
                raise CorruptFile(f"{self.path}: cannot read a message ({type(exc).__name__}: {exc})") from exc
            yield connection.topic, msg

    def close(self) -> None:
        if self._reader.stack is not None:
            self._reader.close()

    def __enter__(self) -> _BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_joint_states(path: str | Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """stamps (T,) s and positions (T, n) of the sensor_msgs/JointState messages on ``topic``."""
    path = Path(path)
    stamps: list[int] = []
    rows: list[np.ndarray] = []
    with _BagReader(path) as bag:
        for _, msg in bag.messages(bag.connections(topic, JOINT_STATE)):
            stamps.append(_check_newer(path, topic, _header_ns(msg), stamps[-1] if stamps else None))
            rows.append(np.array(msg.position, dtype=np.float64))
    if len({len(r) for r in rows}) > 1:
        raise BadInput(f"{path}: topic {topic}: joint states of different lengths {sorted({len(r) for r in rows})}")
    values = np.array(rows).reshape(len(rows), len(rows[0]) if rows else 0)
    return np.array(stamps, dtype=np.int64) / _NS, values


def bag_topics(path: str | Path) -> dict[str, str]:
    """topic -> message type of every connection in the bag at ``path``."""
    with _BagReader(Path(path)) as bag:
        return bag.topics()


def read_texts(path: str | Path, topic: str) -> list[str]:
    """The std_msgs/String messages on ``topic``, in the order they were logged."""
    path = Path(path)
    with _BagReader(path) as bag:
        return [str(msg.data) for _, msg in bag.messages(bag.connections(topic, STRING))]


@dataclass(frozen=True)
class RosbagCameraConfig:
    """A bag to replay: ``path`` (a ROS 1 .bag file or a ROS 2 bag folder; required) and its topics.

    ``color_topic`` None replays depth only (Frame.rgb None); ``segmentation_topic`` (32SC1 labels, a
    recording of a simulated camera) None gives frames without labels; ``pose_topic`` None uses the fixed
    ``T_world_cam`` (4 x 4, OpenCV camera axes), else each frame takes the PoseStamped nearest its
    stamp. Depth images must use one of ``depth_encodings``. Colour and pose are paired to a depth
    image by header stamp, the nearest within ``pair_tolerance`` s (0: the same stamp exactly).
    """

    path: str = ""
    depth_topic: str = DEPTH_TOPIC
    color_topic: str | None = COLOR_TOPIC
    info_topic: str = INFO_TOPIC
    pose_topic: str | None = None
    segmentation_topic: str | None = None
    depth_encodings: tuple[str, ...] = DEPTH_ENCODINGS
    pair_tolerance: float = 0.02
    T_world_cam: tuple[tuple[float, ...], ...] = _IDENTITY

    def __post_init__(self) -> None:
        if not isinstance(self.path, str | Path):
            raise BadInput(f"rosbag.path must name a bag file or folder, got {self.path!r}")
        object.__setattr__(self, "path", str(self.path))
        topics = [t for t in (self.depth_topic, self.color_topic, self.info_topic, self.pose_topic,
                              self.segmentation_topic) if t is not None]
        if len(set(topics)) < len(topics):
            raise BadInput(f"rosbag: depth, colour, info, pose and segmentation topics must differ, got {topics}")
        if not self.depth_encodings or not set(self.depth_encodings) <= set(DEPTH_ENCODINGS):
            raise BadInput(f"rosbag.depth_encodings must be some of {DEPTH_ENCODINGS}, got {self.depth_encodings!r}")
        object.__setattr__(self, "depth_encodings", tuple(self.depth_encodings))
        check_number("rosbag.pair_tolerance", self.pair_tolerance, at_least=0)
        T = as_array("rosbag.T_world_cam", self.T_world_cam, (4, 4), finite=True)
        R = T[:3, :3]
        rotation = np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
        if not (rotation and np.array_equal(T[3], [0, 0, 0, 1])):
            raise BadInput(f"rosbag.T_world_cam must be a rigid transform (rotation, translation, last row "
                           f"0 0 0 1), got {T.tolist()}")
        object.__setattr__(self, "T_world_cam", tuple(tuple(float(v) for v in row) for row in T))


class RosbagCamera:
    """Camera protocol over a bag: ``capture()`` returns the next depth image as a Frame.

    A depth image with no colour (or pose) message within the tolerance is a FrameDropped, and so
    is every capture after the last depth image; a stamp not newer than the previous one on its
    topic is a StaleFrame. Both are BadInputs, which the loop rides through as bad frames.
    """

    config_class = RosbagCameraConfig

    def __init__(self, cfg: RosbagCameraConfig) -> None:
        if not cfg.path:
            raise BadInput("rosbag.path is empty: name the bag to replay (a .bag file or a ROS 2 bag folder)")
        self.cfg = cfg
        self.path = Path(cfg.path)
        self._T = np.array(cfg.T_world_cam)
        self._count = 0
        decoders: dict[str, tuple[str, Callable[[Any, str], Any]]] = {
            cfg.depth_topic: (IMAGE, lambda msg, topic: decode_depth(msg, topic, cfg.depth_encodings))
        }
        if cfg.color_topic is not None:
            decoders[cfg.color_topic] = (IMAGE, decode_color)
        if cfg.pose_topic is not None:
            decoders[cfg.pose_topic] = (POSE_STAMPED, decode_pose)
        if cfg.segmentation_topic is not None:
            decoders[cfg.segmentation_topic] = (IMAGE, decode_labels)
        self._bag = _BagReader(self.path)
        try:
            self.intrinsics = self._read_intrinsics()
            connections = [c for topic, (msgtype, _) in decoders.items() for c in self._bag.connections(topic, msgtype)]
        except BaseException:
            self._bag.close()
            raise
        self._decoders = {topic: decode for topic, (_, decode) in decoders.items()}
        self._stream = self._bag.messages(connections)
        self._queues: dict[str, deque[tuple[int, Any]]] = {topic: deque() for topic in decoders}
        self._last: dict[str, int | None] = dict.fromkeys(decoders)

    def _read_intrinsics(self) -> CameraIntrinsics:
        topic = self.cfg.info_topic
        messages = self._bag.messages(self._bag.connections(topic, CAMERA_INFO))
        first = next(messages, None)
        messages.close()
        if first is None:
            raise BadInput(f"{self.path}: topic {topic} holds no CameraInfo message")
        try:
            return decode_intrinsics(first[1], topic)
        except BadInput as exc:
            raise BadInput(f"{self.path}: {exc}") from exc

    def pose(self) -> np.ndarray:
        """T_world_cam (4, 4), OpenCV axes: the configured one, or the last captured frame's."""
        return self._T.copy()

    def _pull(self) -> bool:
        """Read one more message into its topic's queue; False at the end of the bag."""
        item = next(self._stream, None)
        if item is None:
            return False
        topic, msg = item
        ns = _check_newer(self.path, topic, _header_ns(msg), self._last[topic])
        self._last[topic] = ns
        try:
            decoded = self._decoders[topic](msg, topic)
        except BadInput as exc:
            raise BadInput(f"{self.path}: {exc}") from exc
        self._queues[topic].append((ns, decoded))
        return True

    def _next_depth(self) -> tuple[int, np.ndarray]:
        queue = self._queues[self.cfg.depth_topic]
        while not queue:
            if not self._pull():
                raise FrameDropped(f"{self.path}: end of the bag, no depth image on {self.cfg.depth_topic} "
                                   f"after {self._count} frames")
        return queue.popleft()

    def _partner(self, topic: str, ns: int) -> Any:
        """The message on ``topic`` whose stamp is nearest ``ns``, within the pairing tolerance."""
        tol = to_ns(self.cfg.pair_tolerance)
        queue = self._queues[topic]
        while (not queue or queue[-1][0] <= ns + tol) and self._pull():
            pass
        while queue and queue[0][0] < ns - tol:  # older than this depth image's window, and every later one's
            queue.popleft()
        window = [item for item in queue if item[0] <= ns + tol]
        if not window:
            raise FrameDropped(f"{self.path}: no message on {topic} within {self.cfg.pair_tolerance} s of the "
                               f"depth image stamped {ns / _NS:.9f} s")
        best = min(range(len(window)), key=lambda i: abs(window[i][0] - ns))
        for _ in range(best):  # farther from every later depth stamp than the best one
            queue.popleft()
        return window[best][1]

    def capture(self) -> Frame:
        ns, depth = self._next_depth()
        rgb = self._partner(self.cfg.color_topic, ns) if self.cfg.color_topic is not None else None
        if self.cfg.pose_topic is not None:
            self._T = self._partner(self.cfg.pose_topic, ns)
        topic = self.cfg.segmentation_topic
        labels = self._partner(topic, ns) if topic is not None else None
        if labels is not None and labels.shape != depth.shape:
            raise BadInput(f"{self.path}: segmentation image {labels.shape[1]}x{labels.shape[0]} on {topic} does not "
                           f"match the depth image's {depth.shape[1]}x{depth.shape[0]}")
        if depth.shape != (self.intrinsics.height, self.intrinsics.width):
            raise BadInput(f"{self.path}: depth image {depth.shape[1]}x{depth.shape[0]} on {self.cfg.depth_topic} "
                           f"does not match the CameraInfo's {self.intrinsics.width}x{self.intrinsics.height}")
        if rgb is not None and rgb.shape[:2] != depth.shape:
            raise BadInput(f"{self.path}: colour image {rgb.shape[1]}x{rgb.shape[0]} on {self.cfg.color_topic} "
                           f"does not match the depth image's {depth.shape[1]}x{depth.shape[0]}")
        self._count += 1
        return Frame(depth=depth, intrinsics=self.intrinsics, T_world_cam=self._T, stamp=ns / _NS, rgb=rgb,
                     segmentation=labels)

    def close(self) -> None:
        self._bag.close()


# ---------------------------------------------------------------------------------------------- writing


def encode_depth(depth: np.ndarray, encoding: str) -> np.ndarray:
    """Pixels of depth (H, W) m as 16UC1 (mm, 0 beyond 65.535 m), 32FC1 or 64FC1 (m); 0 = no return."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
    if encoding == "16UC1":
        mm = np.rint(d / _MM)
        return np.where(mm <= np.iinfo(np.uint16).max, mm, 0).astype(np.uint16)
    return d.astype(np.float64 if encoding == "64FC1" else np.float32)


class BagWriter:
    """Records Frames and joint states into a new bag; a context manager that closes it on exit.

    path: a ``.bag`` file (ROS 1) or a folder (ROS 2, ``storage`` "mcap" or "sqlite3"); it must
    not exist. Each frame writes depth (``depth_encoding`` 32FC1, 16UC1 or 64FC1), colour (rgb8, when the
    frame has one), CameraInfo (K and P from the intrinsics, no distortion) and the camera pose as
    a PoseStamped in ``world_frame``. Stamps must increase on every topic (else StaleFrame).
    ``compress``: zstd chunks (mcap only; a simulated session's 60 MB bag shrinks to 0.5 MB).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        storage: str = "mcap",
        depth_encoding: str = "32FC1",
        depth_topic: str = DEPTH_TOPIC,
        color_topic: str = COLOR_TOPIC,
        info_topic: str = INFO_TOPIC,
        pose_topic: str = POSE_TOPIC,
        segmentation_topic: str = SEGMENTATION_TOPIC,
        frame_id: str = "camera_color_optical_frame",
        world_frame: str = "world",
        compress: bool = False,
    ) -> None:
        if storage not in STORAGES:
            raise BadInput(f"BagWriter.storage must be one of {STORAGES}, got {storage!r}")
        if compress and (storage != "mcap" or _is_ros1(Path(path))):
            raise BadInput("BagWriter.compress: zstd chunk compression needs a ROS 2 bag with mcap storage")
        if depth_encoding not in DEPTH_ENCODINGS:
            raise BadInput(f"BagWriter.depth_encoding must be one of {DEPTH_ENCODINGS}, got {depth_encoding!r}")
        self.path = Path(path)
        if self.path.exists():
            raise BadInput(f"{self.path}: exists already; BagWriter only writes new bags")
        require("writing a bag", "rosbags")
        self.depth_encoding = depth_encoding
        self.topics = {"depth": depth_topic, "color": color_topic, "info": info_topic, "pose": pose_topic,
                       "segmentation": segmentation_topic}
        self.frame_id, self.world_frame = frame_id, world_frame
        self._ros1 = _is_ros1(self.path)
        self._store = _typestore(self._ros1)
        self._writer = self._open_writer(storage, compress)
        self._connections: dict[str, Any] = {}
        self._last: dict[str, int] = {}
        self._seq: dict[str, int] = {}

    def _open_writer(self, storage: str, compress: bool) -> Any:
        if self._ros1:
            from rosbags.rosbag1 import Writer as Writer1

            writer = Writer1(self.path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer = Writer(self.path, version=8, storage_plugin=plugin)  # metadata 8: ROS 2 Iron and later
            if compress:  # mcap's own zstd chunks: Foxglove and ros2 bag read them as they are
                from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        try:
            writer.open()
        except Exception as exc:  # a missing parent folder, no permission
            raise CorruptFile(f"{self.path}: cannot create the bag ({type(exc).__name__}: {exc})") from exc
        return writer

    def _msg(self, msgtype: str, /, **fields: Any) -> Any:
        return self._store.types[msgtype](**fields)

    def _header(self, topic: str, ns: int, frame_id: str) -> Any:
        stamp = self._msg("builtin_interfaces/msg/Time", sec=ns // _NS, nanosec=ns % _NS)
        extra = {"seq": self._seq.get(topic, 0)} if self._ros1 else {}
        return self._msg("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id, **extra)

    def _write(self, topic: str, ns: int, msg: Any) -> None:
        """Serialise ``msg`` onto ``topic``, logged at its stamp ``ns``."""
        if self._writer is None:
            raise BadInput(f"{self.path}: the bag is closed; nothing more can be written to it")
        msgtype = msg.__msgtype__
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=self._store)
        elif self._connections[topic].msgtype != msgtype:
            raise BadInput(f"{self.path}: topic {topic} carries {self._connections[topic].msgtype}, not {msgtype}")
        self._last[topic] = _check_newer(self.path, topic, ns, self._last.get(topic))
        self._seq[topic] = self._seq.get(topic, 0) + 1
        raw = self._store.serialize_ros1(msg, msgtype) if self._ros1 else self._store.serialize_cdr(msg, msgtype)
        self._writer.write(self._connections[topic], ns, raw)

    def _camera_info(self, topic: str, ns: int, k: CameraIntrinsics) -> Any:
        names = ("D", "K", "R", "P") if self._ros1 else ("d", "k", "r", "p")
        P = np.hstack([k.matrix, np.zeros((3, 1))])
        arrays = (np.zeros(5), k.matrix.reshape(-1), np.eye(3).reshape(-1), P.reshape(-1))
        roi = self._msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0,
                        do_rectify=False)
        return self._msg(CAMERA_INFO, header=self._header(topic, ns, self.frame_id), height=k.height,
                         width=k.width, distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                         **dict(zip(names, arrays)))

    def _pose(self, topic: str, ns: int, T: np.ndarray) -> Any:
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        pose = self._msg(
            "geometry_msgs/msg/Pose",
            position=self._msg("geometry_msgs/msg/Point", x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self._msg("geometry_msgs/msg/Quaternion", x=float(x), y=float(y), z=float(z), w=float(w)),
        )
        return self._msg(POSE_STAMPED, header=self._header(topic, ns, self.world_frame), pose=pose)

    def write_image(self, topic: str, stamp: float, pixels: np.ndarray, encoding: str) -> None:
        """One Image of pixels in ``encoding``: (H, W) uint16 16UC1, (H, W) float32 32FC1 or
        (H, W, 3) uint8 rgb8 / bgr8; rows packed, little-endian."""
        check_number(f"{topic} stamp (s)", stamp, at_least=0, at_most=MAX_STAMP)
        if encoding not in _PIXELS:
            raise BadInput(f"{topic}: encoding {encoding!r}, expected one of {tuple(_PIXELS)}")
        dtype, channels = _PIXELS[encoding]
        pixels = np.asarray(pixels)
        ndim = 2 if channels == 1 else 3
        if pixels.dtype != dtype or pixels.ndim != ndim or pixels.shape[2:] != (channels,) * (ndim - 2):
            raise BadInput(f"{topic}: {encoding} needs (H, W{', 3' * (ndim - 2)}) {dtype} pixels, "
                           f"got {pixels.shape} {pixels.dtype}")
        ns, (h, w) = to_ns(stamp), pixels.shape[:2]
        data = np.ascontiguousarray(pixels, dtype=np.dtype(dtype).newbyteorder("<")).view(np.uint8).reshape(-1)
        self._write(topic, ns, self._msg(IMAGE, header=self._header(topic, ns, self.frame_id), height=h, width=w,
                                         encoding=encoding, is_bigendian=0, step=data.size // h, data=data))

    def write_frame(self, frame: Frame, prefix: str = "") -> None:
        """Depth, colour and segmentation (those it has), CameraInfo and pose of ``frame``, all
        stamped ``frame.stamp``, on the writer's topics, each led by ``prefix`` (a second camera
        stream in the same bag, e.g. "/goal")."""
        check_number("frame.stamp (s)", frame.stamp, at_least=0, at_most=MAX_STAMP)
        ns, t = to_ns(frame.stamp), {key: prefix + topic for key, topic in self.topics.items()}
        self.write_image(t["depth"], frame.stamp, encode_depth(frame.depth, self.depth_encoding), self.depth_encoding)
        if frame.rgb is not None:
            self.write_image(t["color"], frame.stamp, frame.rgb, "rgb8")
        if frame.segmentation is not None:
            self.write_image(t["segmentation"], frame.stamp, frame.segmentation, "32SC1")
        self._write(t["info"], ns, self._camera_info(t["info"], ns, frame.intrinsics))
        self._write(t["pose"], ns, self._pose(t["pose"], ns, frame.T_world_cam))

    def write_joint_state(self, topic: str, stamp: float, values: np.ndarray, labels: Sequence[str]) -> None:
        """One sensor_msgs/JointState on ``topic``: positions values (n,) named by ``labels`` (n)."""
        check_number(f"{topic} stamp (s)", stamp, at_least=0, at_most=MAX_STAMP)
        values = as_array(f"{topic} values", values, (None,), finite=True)
        labels = tuple(labels)
        if len(labels) != len(values) or not all(isinstance(s, str) for s in labels):
            raise BadInput(f"{topic}: need one label (str) per value, got {len(labels)} for {len(values)} values")
        ns = to_ns(stamp)
        msg = self._msg(JOINT_STATE, header=self._header(topic, ns, ""), name=list(labels),
                        position=np.array(values), velocity=np.zeros(0), effort=np.zeros(0))
        self._write(topic, ns, msg)

    def write_text(self, topic: str, stamp: float, text: str) -> None:
        """One std_msgs/String on ``topic``, logged at ``stamp`` s."""
        check_number(f"{topic} stamp (s)", stamp, at_least=0, at_most=MAX_STAMP)
        self._write(topic, to_ns(stamp), self._msg(STRING, data=str(text)))

    def close(self) -> None:
        """Write the bag's index and metadata; later calls do nothing."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()  # after an error too: what was recorded up to it stays readable
