"""Occlusion of the object in simulation, as task config (``--set occluder.kind=body``), so any task
can be occluded (issue 9; 000 VI and Fig. 8).

Both kinds hide a vertical band of the object's image, ``coverage`` of its width at the start, that
sweeps back and forth across the object once per ``period_s`` (its centre follows a sine from
``phase``): "mask" drops the band's depth and labels (000 Fig. 8's synthetic occlusion), "body" puts
a box there, halfway (``depth_fraction``) between the camera and the object, rendered like any
geom but without collisions, so the object's pixels behind it are the box's. The grippers occlude
the object by themselves in every task (the camera labels them apart). The goal's frame is a clean
recording unless ``goal`` is set.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from shapeservo.errors import BadInput
from shapeservo.perception.backproject import project
from shapeservo.sim.camera import BACKGROUND_LABEL, SimCamera
from shapeservo.sim.world import SimWorld
from shapeservo.types import Frame, check_number

KINDS = ("none", "mask", "body")
OCCLUDER = "occluder"  # the body's name in a scene with kind "body"
THICKNESS = 0.005  # m, the box's half-depth along the view
OCCLUDER_RGBA = (0.2, 0.25, 0.7, 1.0)


@dataclass(frozen=True)
class OccluderConfig:
    """kind: "none", "mask" or "body"; coverage: the band's share of the object's width in the
    image at the start; period_s: one sweep there and back; phase: where in the period (in [0, 1])
    the sweep is at t = 0; depth_fraction: the body's place from the camera (0) to the object (1),
    at most 0.95;
    goal: whether the goal's frame is occluded too."""

    kind: str = "none"
    coverage: float = 0.3
    period_s: float = 10.0
    phase: float = 0.0
    depth_fraction: float = 0.5
    goal: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise BadInput(f"occluder.kind must be one of {KINDS}, got {self.kind!r}")
        check_number("occluder.coverage", self.coverage, above=0, at_most=0.9)  # all of it: the band cannot sweep
        check_number("occluder.period_s", self.period_s, above=0)
        check_number("occluder.phase", self.phase, at_least=0, at_most=1)
        check_number("occluder.depth_fraction", self.depth_fraction, above=0, at_most=0.95)
        if not isinstance(self.goal, bool):
            raise BadInput(f"occluder.goal must be true or false, got {self.goal!r}")


def refuse_occluder(cfg: OccluderConfig, tasks: str) -> None:
    """BadInput unless ``cfg`` hides nothing: for ``tasks`` whose scenes place no occluder (their
    configs share WorldConfig's field, so ``--set occluder.kind=mask`` would pass unused)."""
    if cfg.kind != "none":
        raise BadInput(f"occluder.kind={cfg.kind}: no occluder is placed in {tasks}; only the tasks built on "
                       "SimTask (the rope, cloth, sheet, sponge and arm tasks) can be occluded")


def occluder_xml(cfg: OccluderConfig) -> str:
    """The worldbody element of the body kind (a mocap box sized at the task's start), else ""."""
    if cfg.kind != "body":
        return ""
    rgba = " ".join(f"{v:g}" for v in OCCLUDER_RGBA)
    return (f'<body name="{OCCLUDER}" mocap="true" pos="0 0 -5"><geom type="box" size="0.01 0.01 {THICKNESS}" '
            f'contype="0" conaffinity="0" rgba="{rgba}"/></body>')


@dataclass(frozen=True)
class Band:
    """The occluded band's sweep in the image: its centre's column at mid-sweep ``u_mid`` and
    amplitude ``u_amplitude``, its width, and the rows of the object (all in pixels)."""

    u_mid: float
    u_amplitude: float
    width: float
    v_low: float
    v_high: float


class Occluder:
    """Hides the band of ``cfg`` in every frame of ``camera`` (``capture``); the band is sized on
    ``points`` (V, 3), the object's vertices at the task's start."""

    def __init__(self, world: SimWorld, camera: SimCamera, cfg: OccluderConfig, points: np.ndarray) -> None:
        self.world, self.camera, self.cfg = world, camera, cfg
        self.intrinsics = camera.intrinsics
        u, v, z = project(points, self.intrinsics, camera.pose())
        if not np.all(z > 0):
            raise BadInput("occluder: the object is not entirely in front of the camera")
        width = cfg.coverage * (u.max() - u.min())
        self.band = Band(u_mid=(u.max() + u.min()) / 2, u_amplitude=(u.max() - u.min() - width) / 2, width=width,
                         v_low=v.min(), v_high=v.max())
        self._depth = cfg.depth_fraction * float(np.median(z))  # the body's distance along the axis
        self.active = True
        if cfg.kind == "body":
            self._size_body()

    def centre(self, t: float) -> float:
        """The band's centre column (pixels) at simulated time ``t`` s."""
        b, c = self.band, self.cfg
        return b.u_mid + b.u_amplitude * np.sin(2 * np.pi * (t / c.period_s + c.phase))

    def _size_body(self) -> None:
        """The box's half-sizes: the band's width and the object's rows (plus a tenth) at its distance."""
        m, b, k = self.world.model, self.band, self.intrinsics
        geom = m.body_geomadr[m.body(OCCLUDER).id]
        half_w = b.width / 2 * self._depth / k.fx
        half_h = 0.6 * (b.v_high - b.v_low) * self._depth / k.fy
        m.geom_size[geom] = (half_w, half_h, THICKNESS)
        m.geom_rbound[geom] = float(np.linalg.norm(m.geom_size[geom]))

    def _place_body(self, t: float | None) -> None:
        """The box on the band at time ``t`` (None: out of sight, behind the camera)."""
        m, d = self.world.model, self.world.data
        pose = self.camera.pose()
        k = self.intrinsics
        mocap = m.body_mocapid[m.body(OCCLUDER).id]
        if t is None:
            d.mocap_pos[mocap] = pose[:3, 3] - pose[:3, 2]
        else:
            v_mid = (self.band.v_low + self.band.v_high) / 2
            ray = np.array([(self.centre(t) - k.cx) / k.fx, (v_mid - k.cy) / k.fy, 1.0])
            d.mocap_pos[mocap] = pose[:3, 3] + pose[:3, :3] @ (ray * self._depth)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, (pose[:3, :3]).ravel())  # box axes = camera axes
        d.mocap_quat[mocap] = quat
        mujoco.mj_kinematics(m, d)  # the geom's pose for rendering; physics ignores the box

    def _mask(self, frame: Frame) -> Frame:
        """The frame with the band's columns (the object's rows) without depth or labels."""
        c = self.centre(frame.stamp)
        cols = np.arange(frame.depth.shape[1])
        rows = np.arange(frame.depth.shape[0])
        hidden = (np.abs(cols - c) <= self.band.width / 2)[None, :] & (
            (rows >= self.band.v_low - 2) & (rows <= self.band.v_high + 2))[:, None]
        depth = np.where(hidden, 0.0, frame.depth)
        seg = None if frame.segmentation is None else np.where(hidden, BACKGROUND_LABEL, frame.segmentation)
        return Frame(depth=depth, intrinsics=frame.intrinsics, T_world_cam=frame.T_world_cam, stamp=frame.stamp,
                     rgb=frame.rgb, segmentation=seg)

    def capture(self) -> Frame:
        """A frame of the camera with the band hidden (while ``active``)."""
        kind = self.cfg.kind
        if kind == "body":
            self._place_body(self.world.time if self.active else None)
        frame = self.camera.capture()
        return self._mask(frame) if kind == "mask" and self.active else frame


class OccludedCamera:
    """The Camera protocol over a SimCamera whose frames an Occluder hides part of."""

    def __init__(self, camera: SimCamera, occluder: Occluder) -> None:
        self.inner, self.occluder = camera, occluder
        self.intrinsics = camera.intrinsics

    def capture(self) -> Frame:
        return self.occluder.capture()

    def pose(self) -> np.ndarray:
        return self.inner.pose()

    def render_rgb(self) -> np.ndarray:
        return self.inner.render_rgb()

    def close(self) -> None:
        self.inner.close()
