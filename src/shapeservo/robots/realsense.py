"""An Intel RealSense RGB-D camera behind the Camera protocol, live or played from a recording.

Live, a pyrealsense2 pipeline streams z16 depth and rgb8 colour (optionally from one serial
number); recorded, the same pipeline plays a RealSense recording (the ``.db3`` file, ROS 2
storage, that pyrealsense2 2.59 writes through ``rs.recorder``) frame by frame, not in real
time. Both go through one path: optional spatial / temporal / hole-filling filters, depth aligned to colour,
intrinsics and depth units from the streams. ``T_world_cam`` is fixed by the configuration
(eye-to-hand) or is the robot's tool pose times a hand-eye transform (eye-in-hand).

pyrealsense2 is imported when a camera is built (``pip install 'shapeservo[hardware]'``); its
RuntimeErrors come out as CorruptFile (an unreadable recording), RobotFault (a live camera that
cannot start or stream), BadInput (missing streams, unexpected encodings), StaleFrame (frames out
of order) or FrameDropped (no frame in time, the end of a recording), each naming the file or
camera and the stream.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from shapeservo.errors import BadInput, CorruptFile, FrameDropped, RobotFault, StaleFrame
from shapeservo.extras import require
from shapeservo.types import CameraIntrinsics, Frame, as_array, check_number

logger = logging.getLogger(__name__)

Matrix4 = tuple[tuple[float, ...], ...]

# colour encodings a frame can be read from: (channels, the channel order that gives RGB)
_COLOUR_ENCODINGS = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2]), "bgra8": (4, [2, 1, 0])}


def _import_realsense() -> ModuleType:
    require("RealSenseCamera", "pyrealsense2")
    import pyrealsense2

    return pyrealsense2


def rigid_transform(name: str, value: Any) -> np.ndarray:
    """``value`` as a (4, 4) rigid transform (orthonormal rotation, det +1, last row 0 0 0 1);
    BadInput naming ``name`` otherwise."""
    T = as_array(name, value, (4, 4), finite=True)
    R = T[:3, :3]
    rigid = np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]) and np.allclose(R.T @ R, np.eye(3), atol=1e-5)
    if not (rigid and np.linalg.det(R) > 0):
        raise BadInput(f"{name} must be a rigid transform (a rotation, a translation, last row 0 0 0 1), "
                       f"got {T.tolist()}")
    return T


@dataclass(frozen=True)
class RealSenseConfig:
    """serial: the camera to open (None: the first one found); recording: a RealSense ``.db3`` file
    to play instead (then width, height and fps are the recording's). colour: read the colour stream
    (Frame.rgb), align_to_colour: resample depth into the colour camera (needs colour). Filters
    (librealsense post-processing, in this order): spatial, temporal, hole filling. Pose: T_world_cam
    (4, 4) of a fixed camera (eye-to-hand), or hand_eye (4, 4) tool -> camera for a camera on the
    robot (eye-in-hand: the camera then needs ``tool_pose``); neither: the camera frame is the world.
    timeout_ms: the longest wait for a frame."""

    serial: str | None = None
    recording: str | None = None
    width: int = 640
    height: int = 480
    fps: int = 30
    colour: bool = True
    align_to_colour: bool = True
    spatial_filter: bool = False
    temporal_filter: bool = False
    hole_filling: bool = False
    T_world_cam: Matrix4 | None = None
    hand_eye: Matrix4 | None = None
    timeout_ms: int = 1000

    def __post_init__(self) -> None:
        if self.serial is not None and not (isinstance(self.serial, str) and self.serial):
            raise BadInput(f"realsense.serial must be a non-empty string or None, got {self.serial!r}")
        if self.recording is not None:
            if not isinstance(self.recording, str | Path) or not str(self.recording):
                raise BadInput(f"realsense.recording must be a file path or None, got {self.recording!r}")
            if self.serial is not None:
                raise BadInput("realsense: give either a serial (live camera) or a recording, not both")
            object.__setattr__(self, "recording", str(self.recording))
        for name in ("width", "height", "fps", "timeout_ms"):
            check_number(f"realsense.{name}", getattr(self, name), integer=True, at_least=1)
        for name in ("colour", "align_to_colour", "spatial_filter", "temporal_filter", "hole_filling"):
            if not isinstance(getattr(self, name), bool):
                raise BadInput(f"realsense.{name} must be true or false, got {getattr(self, name)!r}")
        if self.align_to_colour and not self.colour:
            raise BadInput("realsense.align_to_colour needs the colour stream (colour=True)")
        if self.T_world_cam is not None and self.hand_eye is not None:
            raise BadInput("realsense: give T_world_cam (eye-to-hand) or hand_eye (eye-in-hand), not both")
        for name in ("T_world_cam", "hand_eye"):
            if getattr(self, name) is not None:
                T = rigid_transform(f"realsense.{name}", getattr(self, name))
                object.__setattr__(self, name, tuple(tuple(float(v) for v in row) for row in T))


class RealSenseCamera:
    """Camera protocol: ``capture()`` returns the next RealSense frame (depth in m, colour, pose).

    tool_pose: () -> (4, 4) world -> tool pose of the robot carrying the camera, read at every
    capture (eye-in-hand, with ``cfg.hand_eye``). Distortion coefficients are not applied (a D4xx
    depth stream has none; aligned depth takes the colour camera's small ones).
    """

    def __init__(self, cfg: RealSenseConfig | None = None,
                 tool_pose: Callable[[], np.ndarray] | None = None) -> None:
        self.cfg = cfg = cfg or RealSenseConfig()
        if (tool_pose is None) != (cfg.hand_eye is None):
            raise BadInput("realsense: an eye-in-hand camera needs both cfg.hand_eye and tool_pose, "
                           f"got hand_eye {'set' if cfg.hand_eye else 'None'} and tool_pose {tool_pose!r}")
        self._tool_pose = tool_pose
        if cfg.recording is not None:
            self.source = f"recording {cfg.recording}"
            if not Path(cfg.recording).is_file():
                raise CorruptFile(f"{cfg.recording}: no such RealSense recording")
        else:
            self.source = f"RealSense {cfg.serial or '(first camera found)'}"
        rs = self._rs = _import_realsense()
        self._pipeline = rs.pipeline()
        self._playback: Any = None  # the playback device of a recording
        self._last_stamp: dict[str, float] = {}
        self._delivered = 0
        self._ended = False  # a recording's playback stopped and a whole wait passed without a frame
        self._started = False
        self.intrinsics = self._start(self._stream_config())
        filters = ((cfg.spatial_filter, rs.spatial_filter), (cfg.temporal_filter, rs.temporal_filter),
                   (cfg.hole_filling, rs.hole_filling_filter))
        self._filters = [make() for wanted, make in filters if wanted]
        self._align = rs.align(rs.stream.color) if cfg.align_to_colour else None

    def _stream_config(self) -> Any:
        """The rs.config: the recording, or z16 depth and rgb8 colour from the (chosen) camera."""
        rs, cfg = self._rs, self.cfg
        rs_cfg = rs.config()
        if cfg.recording is not None:
            rs_cfg.enable_device_from_file(cfg.recording, repeat_playback=False)
            return rs_cfg  # every recorded stream, at its recorded size
        if cfg.serial is not None:
            rs_cfg.enable_device(cfg.serial)
        rs_cfg.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
        if cfg.colour:
            rs_cfg.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        return rs_cfg

    def _device_error(self, doing: str, exc: Exception) -> Exception:
        """pyrealsense2's RuntimeError ``exc`` while ``doing`` as CorruptFile (recording) or RobotFault."""
        if self.cfg.recording is not None:
            return CorruptFile(f"{self.cfg.recording}: cannot {doing} the RealSense recording ({exc})")
        return RobotFault(f"{self.source}: cannot {doing} ({exc})")

    def _start(self, rs_cfg: Any) -> CameraIntrinsics:
        """Check the streams, start the pipeline; the intrinsics of the frames it will deliver."""
        try:
            profile = rs_cfg.resolve(self._pipeline)
            device = profile.get_device()
            # a playback started in real time can race through a short file before the first wait;
            # resolve() loads the very device start() will use, so it can be slowed down first
            self._playback = device.as_playback() if device.is_playback() else None
            if self._playback is not None:
                self._playback.set_real_time(False)
        except RuntimeError as exc:
            raise self._device_error("open", exc) from exc
        intrinsics = self._check_streams({s.stream_type(): s for s in profile.get_streams()})
        try:
            self._pipeline.start(rs_cfg)
        except RuntimeError as exc:
            raise self._device_error("start streaming from", exc) from exc
        self._started = True
        return intrinsics

    def _check_streams(self, streams: dict[Any, Any]) -> CameraIntrinsics:
        """BadInput naming the source and stream unless the depth (and colour) streams are there
        and readable; returns the intrinsics of the depth the camera delivers."""
        rs, cfg = self._rs, self.cfg
        have = ", ".join(f"{s.stream_name()} {s.format().name}" for s in streams.values()) or "none"
        needed = [(rs.stream.depth, "depth", ("z16",))]
        if cfg.colour:
            needed.append((rs.stream.color, "colour", tuple(_COLOUR_ENCODINGS)))
        for kind, name, encodings in needed:
            if kind not in streams:
                hint = "; set colour=False to read depth only" if name == "colour" else ""
                raise BadInput(f"{self.source}: no {name} stream (streams: {have}){hint}")
            if streams[kind].format().name not in encodings:
                raise BadInput(f"{self.source}: {name} stream is encoded {streams[kind].format().name}, "
                               f"expected {' or '.join(encodings)}")
        depth = _intrinsics(streams[rs.stream.depth])
        if not cfg.colour:
            return depth
        colour = _intrinsics(streams[rs.stream.color])
        if not cfg.align_to_colour and (colour.width, colour.height) != (depth.width, depth.height):
            raise BadInput(f"{self.source}: colour {colour.width}x{colour.height} and depth "
                           f"{depth.width}x{depth.height} differ in size; set align_to_colour=True")
        return colour if cfg.align_to_colour else depth

    def pose(self) -> np.ndarray:
        """T_world_cam (4, 4), OpenCV camera axes: the configured one (identity if none), or tool_pose() @ hand_eye."""
        if self._tool_pose is not None:
            return rigid_transform(f"{self.source}: tool_pose()", self._tool_pose()) @ np.array(self.cfg.hand_eye)
        return np.array(self.cfg.T_world_cam) if self.cfg.T_world_cam is not None else np.eye(4)

    def _wait(self, deadline: float) -> Any:
        """The next frameset as the pipeline delivers it; FrameDropped when none comes before
        ``deadline`` (time.monotonic()), naming the end of a recording whose playback has stopped.

        A stopped playback may still have frames on their way through the pipeline's threads (it
        reads ahead), so the end of a recording is only declared once the whole wait has passed
        empty; after that, later waits on it fail at once."""
        if not self._ended:
            wait_ms = max(1, int((deadline - time.monotonic()) * 1e3))
            ok, frames = self._pipeline.try_wait_for_frames(wait_ms)
            if ok:
                return frames
            self._ended = self._playback is not None and \
                self._playback.current_status() == self._rs.playback_status.stopped
            if not self._ended:
                raise FrameDropped(f"{self.source}: no new frames within {self.cfg.timeout_ms} ms")
        raise FrameDropped(f"{self.source}: end of the recording after {self._delivered} frames")

    def _new_stamps(self, frames: Any) -> dict[str, float] | None:
        """Stream -> stamp (s) of the frameset's frames; None when it repeats a frame already
        delivered (the syncer resends a frame while its partner is on the way); StaleFrame when a
        frame is older than the last one delivered of its stream."""
        streams = [("depth", frames.get_depth_frame())]
        if self.cfg.colour:
            streams.append(("colour", frames.get_color_frame()))
        stamps = {}
        for stream, frame in streams:
            if not frame:
                raise FrameDropped(f"{self.source}: frameset {self._delivered} has no {stream} frame")
            stamp, last = frame.get_timestamp() / 1e3, self._last_stamp.get(stream, -np.inf)
            if stamp < last:
                raise StaleFrame(f"{self.source}: {stream} frame {frame.get_frame_number()} at {stamp:.4f} s is "
                                 f"older than the last one delivered at {last:.4f} s (frames out of order)")
            stamps[stream] = stamp
        return None if any(stamps[s] == self._last_stamp.get(s) for s in stamps) else stamps

    def _next_frames(self) -> Any:
        """The next frameset with a new frame of every stream, filtered and aligned."""
        if not self._started:
            raise BadInput(f"{self.source}: capture() after close()")
        deadline = time.monotonic() + self.cfg.timeout_ms / 1e3
        try:
            frames = self._wait(deadline)
            while (stamps := self._new_stamps(frames)) is None:
                frames = self._wait(deadline)
            for block in self._filters:
                frames = block.process(frames).as_frameset()
            if self._align is not None:
                frames = self._align.process(frames)
        except RuntimeError as exc:
            raise self._device_error("read a frame from", exc) from exc
        self._last_stamp.update(stamps)
        return frames

    def _pixels(self, frame: Any, stream: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """The frame's pixels (a view, valid while the frame lives), BadInput unless ``shape`` of ``dtype``."""
        data = np.asanyarray(frame.get_data())
        if data.shape != shape or data.dtype != dtype:
            raise BadInput(f"{self.source}: {stream} frame {frame.get_frame_number()} holds {data.dtype} "
                           f"{data.shape} pixels, expected {np.dtype(dtype)} {shape}")
        return data

    def capture(self) -> Frame:
        frames = self._next_frames()
        h, w = self.intrinsics.height, self.intrinsics.width
        depth_frame = frames.get_depth_frame()
        raw = self._pixels(depth_frame, "depth", (h, w), np.uint16)
        units = depth_frame.get_units()
        if not (np.isfinite(units) and units > 0):
            raise BadInput(f"{self.source}: depth frame {depth_frame.get_frame_number()} has depth units {units}")
        rgb = None
        if self.cfg.colour:
            colour_frame = frames.get_color_frame()
            channels, order = _COLOUR_ENCODINGS[colour_frame.get_profile().format().name]
            rgb = self._pixels(colour_frame, "colour", (h, w, channels), np.uint8)[..., order]
        self._delivered += 1
        return Frame(depth=raw * float(units), intrinsics=self.intrinsics, T_world_cam=self.pose(),
                     stamp=depth_frame.get_timestamp() / 1e3, rgb=rgb)

    def close(self) -> None:
        """Stop streaming; calling it again does nothing. A pipeline that cannot be stopped (an
        unplugged camera: librealsense stops it itself when a wait finds the device gone) is only
        logged, so that closing never hides the fault that ended the episode."""
        if self._started:
            self._started = False
            try:
                self._pipeline.stop()
            except RuntimeError as exc:
                logger.warning("%s: the pipeline could not be stopped (%s); the camera is taken as gone",
                               self.source, exc)


def _intrinsics(stream: Any) -> CameraIntrinsics:
    """The pinhole part of a pyrealsense2 video stream profile's intrinsics."""
    i = stream.as_video_stream_profile().get_intrinsics()
    return CameraIntrinsics(i.width, i.height, float(i.fx), float(i.fy), float(i.ppx), float(i.ppy))
