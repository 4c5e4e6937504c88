"""A simulated UR10e: six hinge joints whose MJCF frames reproduce the standard DH model exactly,
position actuators tracking a target that integrates the joint-velocity command, and a tool pad
at the flange whose connect equalities hold the object (named like the grippers' pads).

The command is the joint velocity (6,) in rad/s, capped at 0.04 rad/s as on the UR10e of paper 001
(V-A, footnote 4: faster motion breaks the quasi-static assumption).

MJCF construction: the body of link i sits at DH frame i-1 (its parent's fixed part
Tz(d) Tx(a) Rx(alpha) of joint i-1, composed with Rz(q_start_i)) and turns about its own z axis;
the joint's ``ref`` is q_start_i, so qpos is the DH angle itself and the compiled model (qpos0)
starts at ``q_start``. The fragments write angles in degrees, MuJoCo's default compiler unit;
``SimArm`` refuses a model compiled with ``<compiler angle="radian">``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.grippers import grasp_names, pad_equalities
from shapeservo.sim.world import SimWorld
from shapeservo.types import CommandSpace, RobotState, as_array, check_number, check_numbers

ARM_NAME = "arm"  # its connects are grasp_arm, grasp_arm_1, ... (grippers.grasp_names)
JOINTS = tuple(f"q{i}" for i in range(1, 7))
_LINK_RGBA = "0.6 0.63 0.68 1"
ARM_BODIES = ("arm_base", *(f"arm_link{i}" for i in range(1, 7)), "arm_tool")  # camera robot_bodies


@dataclass(frozen=True)
class DHParameters:
    """Standard DH table of a 6-joint arm: d, a (m) and alpha (rad), (6,) each; theta is the joint angle."""

    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...]


# Universal Robots' published UR10e kinematics and link masses (kg)
UR10E_DH = DHParameters(
    d=(0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655),
    a=(0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0),
    alpha=(math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0),
)
UR10E_LINK_MASSES = (7.369, 13.051, 3.989, 2.1, 1.98, 0.615)
# hardware joint ranges: +-2 pi on every joint but the elbow, +-pi there
UR10E_JOINT_LIMIT = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
# elbow up, the tool straight down (q2 + q3 + q4 = q5 = -pi/2); q1, q2, q3, q6 solved for the pad
# face at (0.65, 0, 0.35) m in the base frame with the pad's x along the base's, rounded to 1e-4 rad
Q_START = (2.8704, -1.5318, 2.0975, -math.pi / 2 + 1.5318 - 2.0975, -math.pi / 2, -1.842)


def rot_z(theta: float) -> np.ndarray:
    """(4, 4) rotation by theta (rad) about z."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def dh_fixed(i: int) -> np.ndarray:
    """(4, 4) the constant part Tz(d_i) Tx(a_i) Rx(alpha_i) of UR10e joint i's DH transform (i = 0..5)."""
    dh = UR10E_DH
    c, s = math.cos(dh.alpha[i]), math.sin(dh.alpha[i])
    return np.array([[1.0, 0.0, 0.0, dh.a[i]], [0.0, c, -s, 0.0], [0.0, s, c, dh.d[i]], [0.0, 0.0, 0.0, 1.0]])


def base_transform(position: Sequence[float], yaw: float) -> np.ndarray:
    """(4, 4) pose of the arm's base: at ``position`` (3,) m, turned by ``yaw`` rad about world z."""
    T = rot_z(yaw)
    T[:3, 3] = as_array("base position", position, (3,), finite=True)
    return T


def dh_frames(q: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """(7, 4, 4) world poses of the UR10e's DH frames 0 (the base) to 6 (the flange, tool0) at
    joint angles q (6,) rad. base: (4, 4) pose of frame 0 in the world, identity when None.
    """
    q = as_array("dh q", q, (6,), finite=True)
    frames = np.empty((7, 4, 4))
    frames[0] = np.eye(4) if base is None else as_array("dh base", base, (4, 4), finite=True)
    for i in range(6):
        frames[i + 1] = frames[i] @ rot_z(q[i]) @ dh_fixed(i)
    return frames


def dh_forward(q: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) world pose of the UR10e's flange at joint angles q (6,) rad; base (4, 4) as in ``dh_frames``."""
    return dh_frames(q, base)[6]


@dataclass(frozen=True)
class ArmConfig:
    """A simulated UR10e.

    base_position (3,) m and base_yaw (rad): pose of the base (DH frame 0) in the world.
    joint_lower / joint_upper (6,) rad: joint limits, inside the UR10e's. q_start (6,) rad: the
    start angles, inside the limits; the default (``Q_START``) points the tool straight down with
    the pad face 0.65 m in front of the base (+x of its frame) and 0.35 m above it.
    max_joint_speed (rad/s): hard |u| bound per joint (001 V-A). kp (N m/rad), dampratio: each
    joint's position servo; armature (kg m^2) and joint_damping (N m s/rad) steady it.
    link_radius (m): the links' capsules. pad_half_size (3,) m: the tool box on the flange, its
    outer face the tool centre point; pad_offsets ((x, y), ...) m: the pad's grasp points on that
    face, one connect equality each. tool_mass (kg): the pad box's.
    """

    base_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_yaw: float = 0.0
    joint_lower: tuple[float, ...] = tuple(-v for v in UR10E_JOINT_LIMIT)
    joint_upper: tuple[float, ...] = UR10E_JOINT_LIMIT
    q_start: tuple[float, ...] = Q_START
    max_joint_speed: float = 0.04
    kp: float = 5000.0
    dampratio: float = 1.0
    armature: float = 0.2
    joint_damping: float = 1.0
    link_radius: float = 0.05
    pad_half_size: tuple[float, float, float] = (0.03, 0.03, 0.01)
    pad_offsets: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    tool_mass: float = 0.2

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "base_position", check_numbers("arm.base_position", self.base_position, 3))
        check_number("arm.base_yaw", self.base_yaw)
        for name in ("joint_lower", "joint_upper", "q_start"):
            set_(self, name, check_numbers(f"arm.{name}", getattr(self, name), 6))
        for k, (lo, hi, q, hw) in enumerate(zip(self.joint_lower, self.joint_upper, self.q_start, UR10E_JOINT_LIMIT)):
            if not -hw <= lo < hi <= hw:
                raise BadInput(f"arm joint q{k + 1}: needs -{hw:.4g} <= joint_lower < joint_upper <= {hw:.4g} rad "
                               f"(the UR10e's range), got [{lo}, {hi}]")
            if not lo <= q <= hi:
                raise BadInput(f"arm.q_start[{k}] = {q} rad lies outside the joint limits [{lo}, {hi}]")
        for name in ("max_joint_speed", "kp", "dampratio", "link_radius", "tool_mass"):
            check_number(f"arm.{name}", getattr(self, name), above=0)
        for name in ("armature", "joint_damping"):
            check_number(f"arm.{name}", getattr(self, name), at_least=0)
        set_(self, "pad_half_size", check_numbers("arm.pad_half_size", self.pad_half_size, 3))
        for k, h in enumerate(self.pad_half_size):
            check_number(f"arm.pad_half_size[{k}]", h, above=0)
        if isinstance(self.pad_offsets, str) or not isinstance(self.pad_offsets, Sequence) or not self.pad_offsets:
            raise BadInput(f"arm.pad_offsets must be one or more (x, y) points, got {self.pad_offsets!r}")
        offsets = tuple(check_numbers(f"arm.pad_offsets[{k}]", p, 2) for k, p in enumerate(self.pad_offsets))
        for k, (x, y) in enumerate(offsets):
            if abs(x) > self.pad_half_size[0] or abs(y) > self.pad_half_size[1]:
                raise BadInput(f"arm.pad_offsets[{k}] = ({x}, {y}) m lies outside the pad face "
                               f"(+-{self.pad_half_size[0]}, +-{self.pad_half_size[1]})")
        set_(self, "pad_offsets", offsets)

    @property
    def base_pose(self) -> np.ndarray:
        """(4, 4) pose of the base (DH frame 0) in the world."""
        return base_transform(self.base_position, self.base_yaw)

    @property
    def lower(self) -> np.ndarray:
        """(6,) joint lower limits, rad."""
        return np.array(self.joint_lower)

    @property
    def upper(self) -> np.ndarray:
        """(6,) joint upper limits, rad."""
        return np.array(self.joint_upper)

    @property
    def tool_offset(self) -> float:
        """Distance (m) from the flange to the pad face (the tool centre point) along the flange's z."""
        return 2.0 * self.pad_half_size[2]


def _num(*values: float) -> str:
    """Space-separated numbers at full precision (the MJCF frames must equal the DH model to 1e-9)."""
    return " ".join(repr(float(v)) for v in values)


def _pose_attrs(T: np.ndarray) -> str:
    """``pos`` and ``quat`` attributes of the (4, 4) transform T."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
    return f'pos="{_num(*T[:3, 3])}" quat="{_num(*quat)}"'


def _link_geoms(i: int, cfg: ArmConfig) -> str:
    """Capsules along link i's DH segments in its body frame (d_i along z, then a_i along x),
    sharing the link's mass by length."""
    d, a = UR10E_DH.d[i], UR10E_DH.a[i]
    ends = ((0.0, 0.0, 0.0), (0.0, 0.0, d), (a, 0.0, d))
    segments = [(p, q, float(np.linalg.norm(np.subtract(q, p)))) for p, q in zip(ends, ends[1:])]
    segments = [s for s in segments if s[2] > 0]
    total = sum(s[2] for s in segments)
    return "".join(
        f'<geom type="capsule" fromto="{_num(*p, *q)}" size="{_num(cfg.link_radius)}" rgba="{_LINK_RGBA}"'
        f' mass="{_num(UR10E_LINK_MASSES[i] * length / total)}" contype="0" conaffinity="0"/>'
        for p, q, length in segments
    )


def arm_xml(cfg: ArmConfig, pad: Sequence[str] = ()) -> tuple[str, str, str]:
    """(bodies, equalities, actuators) MJCF fragments of the arm, for a worldbody, an ``<equality>``
    and an ``<actuator>`` section. ``pad``: the bodies (object vertices) the tool will hold, one per
    ``cfg.pad_offsets`` point, each by an inactive connect anchored there; empty for no grasp.

    No arm geom collides (contype/conaffinity 0): the object is held by the connects, as by the
    grippers, and a colliding pad would push away the vertices it holds.
    """
    if pad and len(pad) != len(cfg.pad_offsets):
        raise BadInput(f"arm_xml: {len(pad)} pad bodies for {len(cfg.pad_offsets)} pad_offsets points")
    hx, hy, hz = cfg.pad_half_size
    tool = np.eye(4)
    tool[2, 3] = cfg.tool_offset
    sites = "".join(f'<site name="arm_pad_{k}" pos="{_num(x, y, 0)}" size="0.004"/>'
                    for k, (x, y) in enumerate(cfg.pad_offsets))
    inner = (f'<site name="arm_flange" {_pose_attrs(dh_fixed(5))} size="0.01"/>'
             f'<body name="arm_tool" {_pose_attrs(dh_fixed(5) @ tool)} gravcomp="1">'
             f'<geom type="box" pos="0 0 {_num(-hz)}" size="{_num(hx, hy, hz)}" mass="{_num(cfg.tool_mass)}"'
             f' rgba="0.2 0.2 0.25 1" contype="0" conaffinity="0"/>{sites}</body>')
    for i in reversed(range(6)):  # innermost link first: each body wraps the chain beyond it
        parent = np.eye(4) if i == 0 else dh_fixed(i - 1)
        lo, hi = np.degrees(cfg.joint_lower[i]), np.degrees(cfg.joint_upper[i])
        inner = (f'<body name="arm_link{i + 1}" {_pose_attrs(parent @ rot_z(cfg.q_start[i]))} gravcomp="1">'
                 f'<joint name="arm_{JOINTS[i]}" type="hinge" axis="0 0 1" ref="{_num(np.degrees(cfg.q_start[i]))}"'
                 f' limited="true" range="{_num(lo, hi)}" armature="{_num(cfg.armature)}"'
                 f' damping="{_num(cfg.joint_damping)}"/>{_link_geoms(i, cfg)}{inner}</body>')
    bodies = (f'<body name="arm_base" {_pose_attrs(cfg.base_pose)}>'
              f'<geom type="cylinder" pos="0 0 0.04" size="0.075 0.04" rgba="{_LINK_RGBA}"'
              f' contype="0" conaffinity="0"/>{inner}</body>')
    equalities = "\n".join(
        f'<connect name="{eq}" body1="arm_tool" body2="{body}" anchor="{_num(x, y, 0)}"'
        ' solref="0.001 1" active="false"/>'
        for eq, body, (x, y) in zip(grasp_names(ARM_NAME, len(pad)), pad, cfg.pad_offsets)
    )
    # force = kp (ctrl + q_start - q) - kv qdot: ctrl is the target's offset from q_start, so a model
    # fresh from compile (ctrl 0) holds the start; a positive biasprm[2] is a damping ratio to MuJoCo
    actuators = "\n".join(
        f'<general name="arm_{JOINTS[i]}" joint="arm_{JOINTS[i]}" gainprm="{_num(cfg.kp)}" biastype="affine"'
        f' biasprm="{_num(cfg.kp * cfg.q_start[i], -cfg.kp, cfg.dampratio)}"/>'
        for i in range(6)
    )
    return bodies, equalities, actuators


def arm_test_xml(cfg: ArmConfig, timestep: float = 0.002) -> str:
    """The MJCF text of the bare arm on a floor, with the scenes' solver options (no object)."""
    check_number("timestep", timestep, above=0)
    bodies, _, actuators = arm_xml(cfg)
    return f"""
<mujoco model="arm_test">
  <option timestep="{timestep:g}" integrator="discrete" tolerance="1e-6" cone="elliptic" solver="Newton"/>
  <worldbody>
    <light pos="0 -1 2.5" dir="0 0.4 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.75 0.75 0.75 1"/>
    {bodies}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""


class SimArm:
    """Robot protocol over the simulated UR10e; ``apply`` is what advances the physics.

    q is measured (qpos), q_target the servo targets (q_start + ctrl). A world whose arm was moved
    away from q_start by hand should be followed by ``stop()``, or the servos pull it back.
    """

    def __init__(self, world: SimWorld, cfg: ArmConfig) -> None:
        self.world = world
        self.cfg = cfg
        m = world.model
        joints = [m.joint(f"arm_{j}").id for j in JOINTS]
        self._qpos_adr = np.array([m.jnt_qposadr[j] for j in joints], dtype=int)
        self._actuators = np.array([m.actuator(f"arm_{j}").id for j in JOINTS], dtype=int)
        self._flange = m.site("arm_flange").id
        self._tool = m.body("arm_tool").id
        ranges = m.jnt_range[joints]
        if not (np.allclose(ranges[:, 0], cfg.lower, atol=1e-9) and np.allclose(ranges[:, 1], cfg.upper, atol=1e-9)):
            raise BadInput(f"SimArm: the model's joint ranges {ranges.tolist()} are not the config's limits; "
                           "build it from arm_xml(cfg) under MuJoCo's default compiler angle (degree)")
        self._start = np.array(cfg.q_start)
        self._lower, self._upper = cfg.lower, cfg.upper
        self.command_space = CommandSpace(
            kind="joint_velocity",
            labels=JOINTS,
            velocity_limit=np.full(6, cfg.max_joint_speed),
            position_lower=self._lower,
            position_upper=self._upper,
        )
        self._grasp = pad_equalities(m, ARM_NAME)

    def joint_angles(self) -> np.ndarray:
        """(6,) measured joint angles, rad."""
        return self.world.data.qpos[self._qpos_adr].copy()

    def state(self) -> RobotState:
        """q: (6,) measured angles; q_target: (6,) servo targets; grasped: (True,) while every
        connect of the pad holds, None for an arm built without pad bodies; stamp: world time."""
        d = self.world.data
        grasped = (bool(all(d.eq_active[k] for k in self._grasp)),) if self._grasp else None
        return RobotState(q=self.joint_angles(), stamp=self.world.time, q_target=self._target(), grasped=grasped)

    def apply(self, u: np.ndarray, dt: float) -> None:
        """Move the targets at joint velocity ``u`` (6,) rad/s for ``dt`` s of simulated time; a
        target reaching a joint limit stops there (it moves at most |u| dt, linearly over dt)."""
        u = as_array("SimArm.apply u", u, (6,), finite=True)
        if np.any(np.abs(u) > self.cfg.max_joint_speed * (1 + 1e-9)):
            raise BadInput(f"SimArm: |u| exceeds max_joint_speed {self.cfg.max_joint_speed} rad/s: {u}")
        n = self.world.steps_for(dt)
        start = self._target()
        end = np.clip(start + u * dt, self._lower, self._upper)
        rate = np.zeros(self.world.model.nu)
        rate[self._actuators] = (end - start) / (n * self.world.timestep)
        self.world.step(n, ctrl_rate=rate)
        self.world.data.ctrl[self._actuators] = end - self._start  # exactly, without the summed round-off

    def stop(self) -> None:
        """Hold where the arm is now (targets := measured angles, inside the limits); idempotent."""
        q = np.clip(self.joint_angles(), self._lower, self._upper)
        self.world.data.ctrl[self._actuators] = q - self._start

    def flange_pose(self) -> np.ndarray:
        """(4, 4) world pose of the flange (tool0) from MuJoCo's site, as of the last kinematics pass
        (the start of the last physics step, like the rendered frames)."""
        d = self.world.data
        T = np.eye(4)
        T[:3, :3] = d.site_xmat[self._flange].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self._flange]
        return T

    def tool_position(self) -> np.ndarray:
        """(3,) world position of the tool centre point (the pad face's centre), as ``flange_pose``."""
        return self.world.data.xpos[self._tool].copy()

    def _target(self) -> np.ndarray:
        return self._start + self.world.data.ctrl[self._actuators]
