"""A fixed RGB-D camera rendered headless (MUJOCO_GL=egl) with depth and segmentation passes."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from shapeservo.errors import BadInput, RenderingUnavailable
from shapeservo.sim.world import SimWorld
from shapeservo.types import OBJECT_LABEL, CameraIntrinsics, Frame, check_number, check_numbers

# Segmentation labels written into Frame.segmentation: 0 background, OBJECT_LABEL (types.py, the one
# definition; a task hands it to perception in its ObjectInfo) the manipulated object, 2 the robot.
BACKGROUND_LABEL, ROBOT_LABEL = 0, 2

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up
NOISE_STREAM = 3  # the simulated cameras' depth noise: SeedSequence(seed, spawn_key=(3, ...)), apart from the others
# the process in which this module made its first renderer: MuJoCo's EGL rendering does not survive
# fork, and a process forked from one that has rendered hangs in its first render (a forked child
# inherits this, its own pid differs)
_RENDERING = {"pid": None}


def check_renderable_here() -> None:
    """RenderingUnavailable when this process was forked from one that had rendered with MuJoCo
    (a gymnasium AsyncVectorEnv's default on Linux, after an env was used in the parent): its first
    render would hang instead."""
    parent = _RENDERING["pid"]
    if parent is not None and parent != os.getpid():
        raise RenderingUnavailable(
            f"this process (pid {os.getpid()}) was forked from pid {parent}, which had rendered with MuJoCo; "
            "EGL rendering does not survive fork (the first render would hang). Start simulation processes "
            "with 'spawn' or 'forkserver': gymnasium.vector.AsyncVectorEnv(env_fns, context='spawn'), "
            "multiprocessing.get_context('spawn').")


def noise_seed(seed: int, *key: int) -> np.random.SeedSequence:
    """The seed of a simulated camera's depth-noise stream: the run's ``seed``, then ``key`` (which
    camera, which phase of a task), so two cameras or two phases never draw the same noise."""
    return np.random.SeedSequence(seed, spawn_key=(NOISE_STREAM, *key))


MAX_IMAGE_SIDE = 4096  # pixels
NEAR_CLIP = 0.05  # m, the scene's znear


@dataclass(frozen=True)
class CameraConfig:
    """A camera at ``position`` looking at ``lookat`` (world, m, or its body's frame when mounted on
    one); ``max_range`` m, farther reads 0. rgb / segmentation: render those passes too.
    depth_noise: the standard deviation (m) of seeded Gaussian noise on every returned depth pixel
    (0: the exact render)."""

    width: int = 640
    height: int = 480
    fovy: float = 45.0
    position: tuple[float, float, float] = (0.0, -1.15, 0.72)
    lookat: tuple[float, float, float] = (0.0, 0.0, 0.62)
    max_range: float = 3.0
    rgb: bool = False
    segmentation: bool = True
    depth_noise: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):  # above MAX_IMAGE_SIDE the GL context fails, or a frame takes GBs
            check_number(f"camera.{name}", getattr(self, name), integer=True, at_least=8, at_most=MAX_IMAGE_SIDE)
        if not 1.0 < self.fovy < 170.0:
            raise BadInput(f"camera.fovy must lie in (1, 170) degrees, got {self.fovy}")
        check_number("camera.depth_noise", self.depth_noise, at_least=0)
        check_number("camera.max_range", self.max_range, above=NEAR_CLIP)  # nearer: every pixel reads 0
        look_at_axes(np.array(check_numbers("camera.position", self.position, 3)),
                     np.array(check_numbers("camera.lookat", self.lookat, 3)))  # refuses a view it cannot aim


def look_at_axes(position: np.ndarray, lookat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera x and y axes (world) for a camera at ``position`` looking at ``lookat``, z up."""
    forward = np.asarray(lookat, float) - np.asarray(position, float)
    if np.linalg.norm(forward) < 1e-9:
        raise BadInput("camera: position and lookat coincide")
    forward /= np.linalg.norm(forward)
    x = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        raise BadInput("camera: looking straight up or down needs another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(-forward, x)
    return x, y


def camera_xml(cfg: CameraConfig, name: str = "rgbd") -> str:
    x, y = look_at_axes(np.array(cfg.position), np.array(cfg.lookat))
    pos = " ".join(f"{v:.6g}" for v in cfg.position)
    axes = " ".join(f"{v:.6g}" for v in (*x, *y))
    return f'<camera name="{name}" pos="{pos}" xyaxes="{axes}" fovy="{cfg.fovy:g}"/>'


class SimCamera:
    """Camera protocol: ``capture()`` renders depth (and segmentation, optionally RGB) into a Frame.

    Flex pixels are labelled OBJECT_LABEL, geoms of ``robot_bodies`` ROBOT_LABEL, the rest 0.
    ``seed`` seeds the depth noise (``cfg.depth_noise``).
    """

    def __init__(self, world: SimWorld, cfg: CameraConfig, name: str = "rgbd",
                 robot_bodies: tuple[str, ...] = (), seed: int | np.random.SeedSequence = 0) -> None:
        self.world = world
        self.cfg = cfg
        self._noise = np.random.default_rng(seed)
        m = world.model
        self._cam = m.camera(name).id
        self.intrinsics = CameraIntrinsics.from_fovy(cfg.width, cfg.height, float(m.cam_fovy[self._cam]))
        check_renderable_here()
        try:
            self._renderer = mujoco.Renderer(m, cfg.height, cfg.width)
        except Exception as exc:  # mujoco raises FatalError or a GL library error here
            raise RenderingUnavailable(
                f"cannot render {cfg.width}x{cfg.height} with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {exc}. "
                "Headless machines need MUJOCO_GL=egl (set before mujoco is imported) and libEGL (libegl1)."
            ) from exc
        _RENDERING["pid"] = os.getpid()
        robot_ids = {m.body(b).id for b in robot_bodies}
        self._robot_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in robot_ids], dtype=int)

    def reseed(self, seed: int | list[int] | np.random.SeedSequence) -> None:
        """Restart the depth noise's stream from ``seed``, so what follows does not depend on what
        the camera rendered before."""
        self._noise = np.random.default_rng(seed)

    def pose(self) -> np.ndarray:
        """T_world_cam (4, 4) with OpenCV camera axes."""
        d = self.world.data
        T = np.eye(4)
        T[:3, :3] = d.cam_xmat[self._cam].reshape(3, 3) @ _MJ_TO_CV
        T[:3, 3] = d.cam_xpos[self._cam]
        return T

    def _labels(self, seg: np.ndarray) -> np.ndarray:
        ids, types = seg[..., 0], seg[..., 1]
        labels = np.zeros(ids.shape, dtype=np.int32)
        labels[types == int(mujoco.mjtObj.mjOBJ_FLEX)] = OBJECT_LABEL
        if len(self._robot_geoms):
            labels[(types == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(ids, self._robot_geoms)] = ROBOT_LABEL
        return labels

    def capture(self) -> Frame:
        r, d = self._renderer, self.world.data
        r.enable_depth_rendering()
        r.update_scene(d, camera=self._cam)
        depth = r.render().astype(np.float64)
        r.disable_depth_rendering()
        depth[~(depth < self.cfg.max_range)] = 0.0  # no return beyond the range (and at the far plane)
        if self.cfg.depth_noise > 0:
            returned = depth > 0
            depth[returned] += self._noise.normal(0.0, self.cfg.depth_noise, int(returned.sum()))
        labels = None
        if self.cfg.segmentation:
            r.enable_segmentation_rendering()
            r.update_scene(d, camera=self._cam)
            labels = self._labels(r.render())
            r.disable_segmentation_rendering()
        return Frame(
            depth=depth,
            intrinsics=self.intrinsics,
            T_world_cam=self.pose(),
            stamp=self.world.time,
            rgb=self.render_rgb() if self.cfg.rgb else None,
            segmentation=labels,
        )

    def render_rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 colour image."""
        self._renderer.update_scene(self.world.data, camera=self._cam)
        return self._renderer.render().copy()

    def close(self) -> None:
        self._renderer.close()


class MultiViewCamera:
    """Camera protocol over several SimCameras rendered at the same instant (002's two Ensenso
    cameras): ``capture()`` is the first camera's frame with the others' as its ``views``."""

    def __init__(self, cameras: list[SimCamera]) -> None:
        if not cameras:
            raise BadInput("MultiViewCamera needs at least one camera")
        self.cameras = list(cameras)

    def capture(self) -> Frame:
        first, *others = (c.capture() for c in self.cameras)
        return replace(first, views=tuple(others))

    def close(self) -> None:
        for camera in self.cameras:
            camera.close()


class StreamCamera:
    """Camera protocol over a SimCamera that streams at ``rate_hz`` of simulated time (003's 30 Hz
    Azure Kinect beside a 7 Hz controller): while ``streaming``, a pre-step callback renders a frame
    whenever the clock passes the next frame time and keeps the last ``keep``; ``capture()`` is the
    newest with the ones before it as its ``history`` (newest first). Not streaming, or before the
    first frame, or after the clock went back (a reset), it renders now and has no history."""

    def __init__(self, camera: SimCamera, rate_hz: float = 30.0, keep: int = 3) -> None:
        check_number("stream rate_hz", rate_hz, above=0)
        check_number("stream keep", keep, integer=True, at_least=1)
        self.camera, self.world = camera, camera.world
        self.period, self.keep = 1.0 / rate_hz, keep
        self.intrinsics = camera.intrinsics
        self.streaming = False
        self._frames: list[Frame] = []
        self._next = 0.0  # when the stream's next frame is due (simulated s)
        self.world.pre_step.append(self._tick)

    def _tick(self) -> None:
        if not self.streaming:
            return
        now = self.world.time
        if self._frames and now < self._frames[0].stamp:  # the clock went back: a reset
            self._frames.clear()
        if not self._frames:
            self._next = now
        if now >= self._next - 1e-9:  # frame k at the first step at or after t_0 + k / rate_hz
            self._frames = [self.camera.capture(), *self._frames][: self.keep]
            while self._next <= now + 1e-9:
                self._next += self.period

    def capture(self) -> Frame:
        frames = self._frames
        if not (self.streaming and frames and frames[0].stamp <= self.world.time):
            return self.camera.capture()
        return replace(frames[0], history=tuple(frames[1:]))

    def pose(self) -> np.ndarray:
        return self.camera.pose()

    def close(self) -> None:
        if self._tick in self.world.pre_step:
            self.world.pre_step.remove(self._tick)
        self.camera.close()
