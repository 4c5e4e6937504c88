"""003's co-manipulation world: a ply held along one edge by two kinematic human hands and along
the other by the robot's tool, a depth camera on the tool looking at the ply (003 Fig. 1).

Everything is placed in the tool frame's axes (x along the tool's edge, y towards the human, z up),
turned by ``yaw`` about world z: the robot's coordinate q is the tool's position in those axes, so
a tool-frame twist u moves q at u while the world sees R u (003 III-D). The tool and the hands are
mocap bodies: they follow their paths exactly, as a position-controlled arm and a frame-held ply
do, and the labels (the human-robot displacement d) come from their poses.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.arm import rot_z
from shapeservo.sim.camera import CameraConfig, camera_xml
from shapeservo.sim.objects import SheetConfig, sheet_xml
from shapeservo.sim.scene import WorldConfig, attach_connect, compile_world, model_options
from shapeservo.sim.world import SimWorld
from shapeservo.types import CommandSpace, RobotState, as_array, check_number

PLY = "ply"  # the flex: vertex bodies ply_<i>
TOOL = "tool"
HANDS = ("hand_left", "hand_right")
SKIN = (0.87, 0.62, 0.48, 1.0)  # a hue of about 20 degrees: outside the ply's hue range


def _ply() -> SheetConfig:
    # 0.675 x 0.9 m (003: a 90 x 65 cm ply), 10 x 13 vertices 7.5 cm apart: about 3x real time on
    # one core. A carbon-fibre ply is stiff in its plane and drapes under its weight: a 4 mm shell
    # at 1 MPa bends like a 1 mm one at 64 MPa (E t^3) but stretches 16x more easily, so a hand's
    # lateral offset shears it without the huge forces an in-plane-stiff mesh would put on it.
    return SheetConfig(count=(10, 13), spacing=0.075, mass=0.2, young=1e6, poisson=0.3, thickness=4e-3,
                       damping=0.02, drag=0.05, radius=0.004, vertical=False, rgba=(0.12, 0.14, 0.22, 1.0))


def rotation(yaw: float) -> np.ndarray:
    """(3, 3) the tool frame's axes in the world: a turn of ``yaw`` rad about world z."""
    return rot_z(yaw)[:3, :3]


@dataclass(frozen=True)
class PlySceneConfig(WorldConfig):
    """ply: the sheet, built flat at ``height`` m with its robot edge (y = 0) centred on the tool
    and its human edge at y = length. yaw: the tool frame's turn about world z (rad). tool_width:
    the tool's clamp along its edge (m), holding ``tool_rows`` rows of vertices. max_speed: the
    tool's hard per-axis limit (m/s). workspace_lower / upper: the tool's box (m, tool axes).
    camera: mounted on the tool, its position and lookat in the tool's frame."""

    ply: SheetConfig = field(default_factory=_ply)
    height: float = 1.0
    yaw: float = 0.35
    tool_width: float = 0.3
    tool_rows: int = 2
    max_speed: float = 0.1
    workspace_lower: tuple[float, float, float] = (-0.4, -0.45, 0.6)
    workspace_upper: tuple[float, float, float] = (0.4, 0.3, 1.4)
    solver: str = "CG"
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(
        width=256, height=256, fovy=75.0, position=(0.0, -0.12, 0.3), lookat=(0.0, 0.45, -0.15), max_range=2.0,
        rgb=True, segmentation=False, depth_noise=0.002))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.ply.vertical:
            raise BadInput("ply.vertical must be false: the ply is built lying flat")
        check_number("height", self.height, above=0)
        check_number("yaw", self.yaw)
        check_number("tool_width", self.tool_width, above=0)
        check_number("tool_rows", self.tool_rows, integer=True, at_least=1, at_most=self.ply.count[1] - 1)
        check_number("max_speed", self.max_speed, above=0)
        for axis, lo, hi in zip("xyz", self.workspace_lower, self.workspace_upper):
            if not lo < hi:
                raise BadInput(f"workspace_lower must lie below workspace_upper on {axis}: {lo} >= {hi}")

    @property
    def length(self) -> float:
        """The ply's extent from the tool to the hands (m)."""
        return (self.ply.count[1] - 1) * self.ply.spacing

    def rest_points(self) -> np.ndarray:
        """(V, 3) the ply's vertices as built, in tool-frame axes (the flex's vertex order)."""
        return self.ply.mesh()[0] + np.array([0.0, self.length / 2, self.height])


def tool_pad(cfg: PlySceneConfig) -> list[int]:
    """Vertices the tool clamps: its ``tool_rows`` rows nearest the robot edge within tool_width."""
    points = cfg.rest_points()
    rows = np.unique(np.round(points[:, 1], 9))[: cfg.tool_rows]
    inside = np.isin(np.round(points[:, 1], 9), rows) & (np.abs(points[:, 0]) <= cfg.tool_width / 2 + 1e-9)
    return [int(i) for i in np.flatnonzero(inside)]


def hand_pads(cfg: PlySceneConfig, separation: float) -> tuple[list[int], list[int]]:
    """Per hand (left at -x, right at +x): the human-edge vertex nearest x = -+separation/2 and the
    one a row inwards, the pinch of a hand on the ply's edge."""
    points = cfg.rest_points()
    ys = np.unique(np.round(points[:, 1], 9))
    pads = []
    for side in (-1.0, 1.0):
        pad = []
        for y in (ys[-1], ys[-2]):
            row = np.flatnonzero(np.isclose(points[:, 1], y))
            pad.append(int(row[np.argmin(np.abs(points[row, 0] - side * separation / 2))]))
        pads.append(pad)
    return pads[0], pads[1]


def _vec(v: np.ndarray) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def _quat(yaw: float) -> str:
    return f"{math.cos(yaw / 2):.9g} 0 0 {math.sin(yaw / 2):.9g}"


def scene_xml(cfg: PlySceneConfig, name: str = "ply-comanip") -> str:
    """The MJCF text: floor, light, the tool (with its camera), the two hands, the ply; inactive
    connects from the tool and the hands (two per hand) to be attached at run time."""
    R = rotation(cfg.yaw)
    tool_start = R @ np.array([0.0, 0.0, cfg.height])
    tool_pad_size = len(tool_pad(cfg))
    skin = " ".join(f"{c:g}" for c in SKIN)
    hands = "".join(
        f'<body name="{hand}" mocap="true" pos="{_vec(R @ np.array([sx * 0.2, cfg.length, cfg.height]))}" '
        f'quat="{_quat(cfg.yaw)}"><geom type="box" size="0.04 0.05 0.02" pos="0 0.03 0" rgba="{skin}" '
        f'contype="0" conaffinity="0" mass="0.1"/><geom type="capsule" fromto="0 0.08 0 0 0.4 -0.1" size="0.035" '
        f'rgba="{skin}" contype="0" conaffinity="0" mass="0.1"/></body>'
        for hand, sx in zip(HANDS, (-1.0, 1.0)))
    connects = [f'<connect name="grasp_{TOOL}_{k}" body1="{TOOL}" body2="{PLY}_0" anchor="0 0 0" solref="0.002 1" '
                'active="false"/>' for k in range(tool_pad_size)]
    connects += [f'<connect name="grasp_{hand}_{k}" body1="{hand}" body2="{PLY}_0" anchor="0 0 0" '
                 'solref="0.002 1" active="false"/>' for hand in HANDS for k in range(2)]
    return f"""
<mujoco model="{name}">
  {model_options(cfg)}
  <worldbody>
    <light pos="0 0.5 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.75 0.75 0.75 1"/>
    <body name="{TOOL}" mocap="true" pos="{_vec(tool_start)}" quat="{_quat(cfg.yaw)}">
      <geom type="box" size="{cfg.tool_width / 2 + 0.02:g} 0.03 0.015" pos="0 -0.02 0" rgba="0.55 0.55 0.58 1"
            contype="0" conaffinity="0" mass="0.5"/>
      {camera_xml(cfg.camera)}
    </body>
    {hands}
    <body name="ply_frame" quat="{_quat(cfg.yaw)}">
      {sheet_xml(PLY, cfg.ply, (0.0, cfg.length / 2, cfg.height))}
    </body>
  </worldbody>
  <equality>{"".join(connects)}</equality>
</mujoco>"""


def build(cfg: PlySceneConfig) -> SimWorld:
    """The compiled world with the ply's vertex dofs damped and the tool clamping its edge."""
    world = compile_world(scene_xml(cfg), PLY, cfg.ply.drag)
    for k, vertex in enumerate(tool_pad(cfg)):
        attach_connect(world, f"grasp_{TOOL}_{k}", TOOL, PLY, vertex)
    return world


class Kinematic:
    """A mocap body that follows a path of simulated time: ``path(t) -> position (3,)`` in the tool
    frame's axes (world = R @ position), set before every physics step."""

    def __init__(self, world: SimWorld, body: str, R: np.ndarray) -> None:
        self.world, self.R = world, R
        self._mocap = int(world.model.body_mocapid[world.model.body(body).id])
        if self._mocap < 0:
            raise BadInput(f"body {body!r} is not a mocap body")
        self.path: Callable[[float], np.ndarray] | None = None
        world.pre_step.append(self._follow)

    def position(self) -> np.ndarray:
        """(3,) where the body is now, tool-frame axes."""
        return self.R.T @ self.world.data.mocap_pos[self._mocap]

    def place(self, position: np.ndarray) -> None:
        """Put the body at ``position`` (3,) now and hold it there."""
        self.path = None
        self.world.data.mocap_pos[self._mocap] = self.R @ np.asarray(position, float)
        mujoco.mj_kinematics(self.world.model, self.world.data)

    def shift(self, delta: np.ndarray) -> None:
        """Move the body by ``delta`` (3,) m, tool-frame axes (one step of a velocity)."""
        self.world.data.mocap_pos[self._mocap] += self.R @ delta

    def _follow(self) -> None:
        if self.path is not None:
            self.world.data.mocap_pos[self._mocap] = self.R @ self.path(self.world.time)


def straight_path(start: np.ndarray, end: np.ndarray, t0: float, speed: float) -> Callable[[float], np.ndarray]:
    """From ``start`` (3,) at time t0 to ``end`` (3,) at ``speed`` m/s along a line, then there."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    duration = float(np.linalg.norm(end - start)) / speed

    def path(t: float) -> np.ndarray:
        f = 1.0 if duration <= 0 else min(max((t - t0) / duration, 0.0), 1.0)
        return start + f * (end - start)

    return path


class SimHands:
    """The two human hands: ``grasp`` picks the edge vertices of a hand separation, ``move`` takes
    both along straight lines, ``follow`` along any path of time (a guiding human)."""

    def __init__(self, world: SimWorld, cfg: PlySceneConfig) -> None:
        self.world, self.cfg = world, cfg
        self.hands = [Kinematic(world, hand, rotation(cfg.yaw)) for hand in HANDS]

    def positions(self) -> np.ndarray:
        """(2, 3) the hands' positions, tool-frame axes."""
        return np.stack([h.position() for h in self.hands])

    def midpoint(self) -> np.ndarray:
        """(3,) the point between the hands (the human side of the displacement d)."""
        return self.positions().mean(axis=0)

    def grasp(self, separation: float) -> None:
        """Each hand on its pad's edge vertex where the ply is now, its two connects holding it."""
        m, d = self.world.model, self.world.data
        mujoco.mj_kinematics(m, d)
        vertices = self.world.flex_vertices(0)
        for hand, name, pad in zip(self.hands, HANDS, hand_pads(self.cfg, separation)):
            hand.place(hand.R.T @ vertices[pad[0]])
            for k, vertex in enumerate(pad):
                attach_connect(self.world, f"grasp_{name}_{k}", name, PLY, vertex)

    def move(self, targets: np.ndarray, speed: float) -> float:
        """Start both hands towards ``targets`` (2, 3) at ``speed`` m/s; returns the duration (s)."""
        targets = as_array("hand targets", targets, (2, 3), finite=True)
        t0 = self.world.time
        duration = 0.0
        for hand, target in zip(self.hands, targets):
            start = hand.position()
            hand.path = straight_path(start, target, t0, speed)
            duration = max(duration, float(np.linalg.norm(target - start)) / speed)
        return duration

    def follow(self, path: Callable[[float], np.ndarray]) -> None:
        """Both hands along ``path(t) -> (2, 3)`` positions from now on."""
        for k, hand in enumerate(self.hands):
            hand.path = lambda t, k=k: path(t)[k]


class SimTool:
    """Robot protocol over the tool: the command is the tool-frame twist's translation (3,) m/s,
    turned into the world by the tool's rotation (003 III-D) and integrated every physics step; q is
    the tool's position in the tool frame's axes, so q moves at u."""

    def __init__(self, world: SimWorld, cfg: PlySceneConfig) -> None:
        self.world, self.cfg = world, cfg
        self.R = rotation(cfg.yaw)
        self._body = Kinematic(world, TOOL, self.R)
        self._velocity = np.zeros(3)
        self.command_space = CommandSpace(
            kind="tool_twist", labels=("tool_x", "tool_y", "tool_z"), velocity_limit=np.full(3, cfg.max_speed),
            position_lower=np.array(cfg.workspace_lower, float), position_upper=np.array(cfg.workspace_upper, float))
        world.pre_step.append(self._integrate)

    def _integrate(self) -> None:
        if np.any(self._velocity):
            self._body.shift(self._velocity * self.world.timestep)

    def state(self) -> RobotState:
        q = self._body.position()
        return RobotState(q=q, stamp=self.world.time, q_target=q)

    def apply(self, u: np.ndarray, dt: float) -> None:
        """Move at the tool-frame velocity ``u`` (3,) m/s for ``dt`` s of simulated time."""
        u = as_array("SimTool.apply u", u, (3,), finite=True)
        if np.any(np.abs(u) > self.cfg.max_speed * (1 + 1e-9)):
            raise BadInput(f"SimTool: |u| exceeds max_speed {self.cfg.max_speed} m/s: {u}")
        self._body.path = None
        self._velocity = np.array(u)
        try:
            self.world.step(self.world.steps_for(dt))
        finally:
            self._velocity = np.zeros(3)

    def stop(self) -> None:
        """Hold where the tool is; idempotent."""
        self._velocity = np.zeros(3)
