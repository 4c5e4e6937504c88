"""A BarrettHand-like three-finger hand (002 III-C) on a Cartesian positioning arm, as a Robot.

The arm moves the hand's tool centre point (TCP: on the hand's axis, at the height of the
fingertip centres) in x, y, z and turns it about the vertical (yaw); slide joints with position
actuators whose targets the commanded velocity moves, as the grippers of ``sim/grippers.py``.
Each finger is a fingertip sphere on a slide joint that closes horizontally towards the hand's
axis (its rod up to the palm does not collide, nor do the fingertips with each other: a
simplified fingertip actuation). Finger 3 sits
on the hand's +x side and closes along -x; fingers 1 and 2 sit on the -x side, ``finger_spread``
m either side of the axis, and close along +x, opposite finger 3 as the BarrettHand's.

Command space kind "force": u = (vx, vy, vz [m/s], yaw rate [rad/s], f1, f2, f3 [N]). The f_i are
fingertip force setpoints (``CommandSpace.force_axes``): a finger with f_i > 0 closes until its
contact pushes with f_i, held by the force PID of ``robots/force_control.py`` at every physics step
(the hand's own low-level loop); f_i = 0 opens it. q = (x, y, z, yaw, measured f1, f2, f3): the
force each fingertip's contacts exert along its closing direction, from MuJoCo's contact forces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from shapeservo.errors import BadInput
from shapeservo.robots.force_control import ForcePID, ForcePIDConfig
from shapeservo.sim.world import SimWorld
from shapeservo.types import CommandSpace, RobotState, as_array, check_number

ARM_AXES = ("x", "y", "z", "yaw")
FINGERS = ("finger1", "finger2", "finger3")
PALM = "palm"


@dataclass(frozen=True)
class HandConfig:
    """Geometry (m): fingertip ``tip_radius`` (a sphere, or with ``tip_half_length`` > 0 a
    vertical capsule that long either side of its centre: a finger pad pressing over the height);
    ``open_reach`` from the axis to an open fingertip's centre; ``finger_spread`` of fingers 1
    and 2 either side of the axis; ``palm_height`` of the palm above the TCP. Arm: ``kp`` (N/m,
    N m/rad for yaw), ``max_speed`` m/s, ``max_yaw_rate`` rad/s, the TCP's ``workspace_lower`` /
    ``workspace_upper`` (x, y, z m) and yaw range (rad). Fingers: ``finger_kp`` N/m,
    ``force_limit`` (N, the most any setpoint may ask, Safety's limit), ``force_rate`` (N/s a
    setpoint may change), ``pid`` the force loop, ``open_speed`` (m/s) at which a finger with
    setpoint 0 opens."""

    tip_radius: float = 0.018
    tip_half_length: float = 0.0
    open_reach: float = 0.09
    finger_spread: float = 0.025
    palm_height: float = 0.06
    kp: float = 3000.0
    finger_kp: float = 3000.0
    mass: float = 0.3
    max_speed: float = 0.05
    max_yaw_rate: float = 1.0
    workspace_lower: tuple[float, float, float] = (-0.3, -0.3, 0.0)
    workspace_upper: tuple[float, float, float] = (0.3, 0.3, 0.3)
    yaw_range: tuple[float, float] = (-np.pi, np.pi)
    force_limit: float = 10.0
    force_rate: float = 5.0
    open_speed: float = 0.05
    pid: ForcePIDConfig = field(default_factory=ForcePIDConfig)

    def __post_init__(self) -> None:
        for name in ("tip_radius", "open_reach", "palm_height", "kp", "finger_kp", "mass", "max_speed",
                     "max_yaw_rate", "force_limit", "force_rate", "open_speed"):
            check_number(f"hand.{name}", getattr(self, name), above=0)
        check_number("hand.finger_spread", self.finger_spread, at_least=0, at_most=self.open_reach)
        check_number("hand.tip_half_length", self.tip_half_length, at_least=0)
        if not self.open_reach > 2 * self.tip_radius:
            raise BadInput(f"hand.open_reach {self.open_reach} m must exceed two fingertip radii")
        lower = (*self.workspace_lower, self.yaw_range[0])
        upper = (*self.workspace_upper, self.yaw_range[1])
        if len(self.workspace_lower) != 3 or len(self.workspace_upper) != 3 or len(self.yaw_range) != 2:
            raise BadInput("hand.workspace_lower / workspace_upper are (x, y, z), hand.yaw_range (lo, hi)")
        for axis, lo, hi in zip(ARM_AXES, lower, upper):
            check_number(f"hand lower bound of {axis}", lo)
            check_number(f"hand upper bound of {axis}", hi, above=lo)

    @property
    def travel(self) -> float:
        """How far a finger closes from open (m): up to the hand's axis, less a fingertip radius."""
        return self.open_reach - self.tip_radius

    def finger_bases(self) -> np.ndarray:
        """(3, 3) each open fingertip's centre in the TCP frame."""
        r, w = self.open_reach, self.finger_spread
        return np.array([[-r, w, 0.0], [-r, -w, 0.0], [r, 0.0, 0.0]])

    def closing_axes(self) -> np.ndarray:
        """(3, 3) each finger's closing direction in the TCP frame (horizontal, unit)."""
        return np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])


def hand_xml(cfg: HandConfig, tcp: tuple[float, float, float]) -> tuple[str, str]:
    """(bodies, actuators) MJCF fragments of the hand with its TCP at ``tcp`` (world, m), yaw 0."""
    axes = {"x": ('slide', "1 0 0"), "y": ("slide", "0 1 0"), "z": ("slide", "0 0 1"), "yaw": ("hinge", "0 0 1")}
    joints = "".join(f'<joint name="hand_{a}" type="{t}" axis="{v}"/>' for a, (t, v) in axes.items())
    fingers = []
    h = cfg.tip_half_length
    tip = (f'type="capsule" fromto="0 0 {-h:g} 0 0 {h:g}" size="{cfg.tip_radius:g}"' if h > 0
           else f'type="sphere" size="{cfg.tip_radius:g}"')
    for name, base, axis in zip(FINGERS, cfg.finger_bases(), cfg.closing_axes()):
        b = " ".join(f"{v:.6g}" for v in base)
        a = " ".join(f"{v:g}" for v in axis)
        fingers.append(
            f'<body name="{name}" pos="{b}"><joint name="{name}_slide" type="slide" axis="{a}" '
            f'range="0 {cfg.travel:.6g}" limited="true"/>'
            f'<geom name="{name}_tip" {tip} mass="0.02" rgba="0.3 0.3 0.35 1" friction="0.8" '
            'contype="2" conaffinity="1"/>'
            f'<geom type="capsule" fromto="0 0 0 0 0 {cfg.palm_height:g}" size="{cfg.tip_radius / 2:g}" '
            'mass="0.01" contype="0" conaffinity="0" rgba="0.3 0.3 0.35 1"/></body>')
    t = " ".join(f"{v:.6g}" for v in tcp)
    half = cfg.open_reach + cfg.tip_radius
    bodies = (f'<body name="{PALM}" pos="{t}" gravcomp="1">{joints}'
              f'<geom type="box" pos="0 0 {cfg.palm_height:g}" size="{half:g} {half / 2:g} 0.01" '
              f'mass="{cfg.mass:g}" contype="0" conaffinity="0" rgba="0.25 0.25 0.3 1"/>'
              + "".join(fingers).replace("<body ", '<body gravcomp="1" ') + "</body>")
    arm = "".join(f'<position name="hand_{a}" joint="hand_{a}" kp="{cfg.kp:g}" dampratio="1"/>' for a in ARM_AXES)
    hand = "".join(f'<position name="{n}" joint="{n}_slide" kp="{cfg.finger_kp:g}" dampratio="1"/>' for n in FINGERS)
    return bodies, arm + hand


class SimHand:
    """Robot protocol over the simulated hand; ``apply`` advances the physics, running each
    finger's force loop at every step. ``contact_log``: when a list, every step appends (time,
    forces (3, 3) world vectors the fingertips exert, points (3, 3) force-weighted contact points)."""

    def __init__(self, world: SimWorld, cfg: HandConfig) -> None:
        self.world, self.cfg = world, cfg
        m = world.model
        self._arm_qpos = np.array([m.jnt_qposadr[m.joint(f"hand_{a}").id] for a in ARM_AXES])
        self._arm_act = np.array([m.actuator(f"hand_{a}").id for a in ARM_AXES])
        self._finger_qpos = np.array([m.jnt_qposadr[m.joint(f"{n}_slide").id] for n in FINGERS])
        self._finger_act = np.array([m.actuator(n).id for n in FINGERS])
        self._tips = np.array([m.geom(f"{n}_tip").id for n in FINGERS])
        self._origin = np.append(m.body_pos[m.body(PALM).id], 0.0)
        self._pid = ForcePID(cfg.pid, len(FINGERS))
        self._setpoint = np.zeros(len(FINGERS))
        self.contact_log: list[tuple[float, np.ndarray, np.ndarray]] | None = None
        n_force = len(FINGERS)
        self.command_space = CommandSpace(
            kind="force",
            labels=(*ARM_AXES, *(f"{n}_force" for n in FINGERS)),
            velocity_limit=np.array([cfg.max_speed] * 3 + [cfg.max_yaw_rate] + [cfg.force_rate] * n_force),
            position_lower=np.array([*cfg.workspace_lower, cfg.yaw_range[0]] + [0.0] * n_force),
            position_upper=np.array([*cfg.workspace_upper, cfg.yaw_range[1]] + [cfg.force_limit] * n_force),
            force_axes=(4, 5, 6),
        )

    def tcp(self) -> np.ndarray:
        """(4,) measured TCP x, y, z (m) and yaw (rad)."""
        return self._origin + self.world.data.qpos[self._arm_qpos]

    def closing_directions(self) -> np.ndarray:
        """(3, 3) each finger's closing direction in the world (rows)."""
        yaw = self.tcp()[3]
        c, s = np.cos(yaw), np.sin(yaw)
        return self.cfg.closing_axes() @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T

    def tip_contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """(forces (3, 3), points (3, 3)): per fingertip, the total force its contacts exert on what
        it touches (world, N) and their force-weighted contact point (world, m; the tip's centre
        when it touches nothing)."""
        m, d = self.world.model, self.world.data
        forces, moments = np.zeros((3, 3)), np.zeros((3, 3))
        weights = np.zeros(3)
        n = d.ncon
        if n:
            geoms = d.contact.geom[:n]
            wrench = np.zeros(6)
            for k in np.flatnonzero(np.isin(geoms, self._tips).any(axis=1)):
                contact = d.contact[k]
                mujoco.mj_contactForce(m, d, int(k), wrench)
                world = contact.frame.reshape(3, 3).T @ wrench[:3]  # on geom2, from geom1
                for i, tip in enumerate(self._tips):
                    if tip in contact.geom:
                        on_other = world if contact.geom[0] == tip else -world
                        forces[i] += on_other
                        w = float(np.linalg.norm(on_other))
                        moments[i] += w * contact.pos
                        weights[i] += w
        centres = d.geom_xpos[self._tips]
        points = np.where(weights[:, None] > 0, moments / np.maximum(weights, 1e-12)[:, None], centres)
        return forces, points

    def finger_forces(self) -> np.ndarray:
        """(3,) the force each fingertip pushes with along its closing direction (N, >= 0 in contact)."""
        return self._pushing(self.tip_contacts()[0])

    def _pushing(self, vectors: np.ndarray) -> np.ndarray:
        """(3,) each fingertip's force vector (3, 3) along its closing direction."""
        return np.einsum("ij,ij->i", vectors, self.closing_directions())

    def state(self) -> RobotState:
        """q: (7,) TCP x, y, z, yaw and measured finger forces; q_target: the arm's actuator targets
        and the force setpoints."""
        d = self.world.data
        return RobotState(q=np.concatenate([self.tcp(), self.finger_forces()]), stamp=self.world.time,
                          q_target=np.concatenate([self._origin + d.ctrl[self._arm_act], self._setpoint]))

    def apply(self, u: np.ndarray, dt: float) -> None:
        """Move the arm's targets at u[:4] for ``dt`` s while each finger closes on setpoint u[4:]
        (N) or, at 0, opens; BadInput for a command beyond the hand's limits."""
        cfg = self.cfg
        u = as_array("SimHand.apply u", u, (7,), finite=True)
        limit = self.command_space.velocity_limit[:4]
        if np.any(np.abs(u[:4]) > limit * (1 + 1e-9)) or np.any(u[4:] < 0) or \
                np.any(u[4:] > cfg.force_limit * (1 + 1e-9)):
            raise BadInput(f"SimHand: command {u} beyond the hand's speed or force limit")
        self._setpoint = u[4:].copy()
        world, d = self.world, self.world.data
        h = world.timestep
        for _ in range(world.steps_for(dt)):
            d.ctrl[self._arm_act] += u[:4] * h
            vectors, points = self.tip_contacts()
            forces = self._pushing(vectors)
            if self.contact_log is not None:
                self.contact_log.append((world.time, vectors, points))
            speed = np.where(self._setpoint > 0, self._pid.update(forces, self._setpoint, h), -cfg.open_speed)
            self._pid.reset(self._setpoint <= 0)  # an opening finger starts its next contact afresh
            d.ctrl[self._finger_act] = np.clip(d.ctrl[self._finger_act] + speed * h, 0.0, cfg.travel)
            world.step(1)

    def stop(self) -> None:
        """The arm holds where it is, the fingers where they are (their force loop paused); idempotent."""
        d = self.world.data
        d.ctrl[self._arm_act] = self.tcp() - self._origin
        d.ctrl[self._finger_act] = d.qpos[self._finger_qpos]
        self._pid.reset()

    def open_fingers(self) -> None:
        """Every finger at its open position (a reset)."""
        self.world.data.ctrl[self._finger_act] = 0.0
        self._setpoint[:] = 0.0
        self._pid.reset()
