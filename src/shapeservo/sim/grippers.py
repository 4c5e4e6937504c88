"""Two Cartesian grippers (three slide joints with position actuators each) as a Robot.

The command is the stacked Cartesian velocity of both grippers, (6,) in m/s, as the dual arm of
paper 000: a commanded velocity moves the actuator targets, which the grippers track (kp 2000).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.world import SimWorld
from shapeservo.types import CommandSpace, RobotState, as_array

GRIPPER_NAMES = ("left", "right")
AXES = ("x", "y", "z")


@dataclass(frozen=True)
class GrippersConfig:
    """grasp_inset: how far from each rope end (m) the grippers hold it. max_speed: hard
    per-axis limit (m/s). kp (N/m), mass (kg), radius (m): each gripper's actuators and sphere.

    workspace_lower / workspace_upper: the box every gripper stays in (world frame, m).
    max_separation: the largest distance (m) Safety lets the grippers apart, or None for no limit.
    """

    grasp_inset: float = 0.04
    start_separation: float = 0.40
    kp: float = 2000.0
    mass: float = 0.2
    radius: float = 0.012
    max_speed: float = 0.10
    workspace_lower: tuple[float, float, float] = (-0.5, -0.35, 0.45)
    workspace_upper: tuple[float, float, float] = (0.5, 0.35, 1.1)
    max_separation: float | None = None

    def __post_init__(self) -> None:
        positive = ["start_separation", "kp", "mass", "radius", "max_speed"]
        if self.max_separation is not None:
            positive.append("max_separation")
        for name in positive:
            if not _finite(name, getattr(self, name)) > 0:
                raise BadInput(f"grippers.{name} must be positive, got {getattr(self, name)}")
        if not _finite("grasp_inset", self.grasp_inset) >= 0:
            raise BadInput(f"grippers.grasp_inset must be >= 0 m, got {self.grasp_inset}")
        for name in ("workspace_lower", "workspace_upper"):
            box = getattr(self, name)
            if len(box) != 3:
                raise BadInput(f"grippers.{name} must be three numbers (x, y, z in m), got {box!r}")
            for axis, value in zip(AXES, box):
                _finite(f"{name}[{axis}]", value)
        for axis, lo, hi in zip(AXES, self.workspace_lower, self.workspace_upper):
            if not lo < hi:
                raise BadInput(f"grippers.workspace_lower must lie below workspace_upper on {axis}: {lo} >= {hi}")


def _finite(name: str, value: object) -> float:
    """``value`` as a float; raises BadInput naming ``grippers.name`` unless it is a finite real number."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating) \
            or not np.isfinite(value):
        raise BadInput(f"grippers.{name} must be a finite number, got {value!r}")
    return float(value)


def grasp_names(name: str, pad: int) -> list[str]:
    """Names of the connect equalities of gripper ``name`` holding a pad of ``pad`` vertices."""
    return [f"grasp_{name}" if k == 0 else f"grasp_{name}_{k}" for k in range(pad)]


def pad_equalities(model: mujoco.MjModel, name: str) -> list[int]:
    """Ids of the connect equalities of gripper ``name``'s pad (named by ``grasp_names``)."""
    return [k for k in range(model.neq) if model.equality(k).name.split("_")[:2] == ["grasp", name]]


def gripper_xml(cfg: GrippersConfig, starts: list[tuple[float, float, float]],
                pads: list[list[str]]) -> tuple[str, str, str]:
    """(bodies, equalities, actuators) MJCF fragments: each gripper starts at ``starts[g]`` with one
    inactive connect per body of ``pads[g]`` (the vertex bodies it will hold, a pad-like grasp)."""
    bodies, equalities, actuators = [], [], []
    colours = ("0.2 0.3 0.85 1", "0.2 0.75 0.3 1")
    for name, start, pad, rgba in zip(GRIPPER_NAMES, starts, pads, colours):
        joints = "".join(
            f'<joint name="{name}_{a}" type="slide" axis="{v}"/>'
            for a, v in zip(AXES, ("1 0 0", "0 1 0", "0 0 1"))
        )
        pos = " ".join(f"{v:.6g}" for v in start)
        bodies.append(
            f'<body name="gripper_{name}" pos="{pos}">{joints}'
            f'<geom type="sphere" size="{cfg.radius:g}" rgba="{rgba}" mass="{cfg.mass:g}"'
            ' contype="0" conaffinity="0"/></body>'
        )
        equalities.extend(
            f'<connect name="{eq}" body1="gripper_{name}" body2="{body}"'
            ' anchor="0 0 0" solref="0.001 1" active="false"/>'
            for eq, body in zip(grasp_names(name, len(pad)), pad)
        )
        actuators.extend(
            f'<position name="{name}_{a}" joint="{name}_{a}" kp="{cfg.kp:g}" dampratio="1"/>' for a in AXES
        )
    return "\n".join(bodies), "\n".join(equalities), "\n".join(actuators)


class SimGrippers:
    """Robot protocol over the two simulated grippers; ``apply`` is what advances the physics."""

    def __init__(self, world: SimWorld, cfg: GrippersConfig) -> None:
        self.world = world
        self.cfg = cfg
        m = world.model
        self._qpos_adr = np.array(
            [m.jnt_qposadr[m.joint(f"{g}_{a}").id] for g in GRIPPER_NAMES for a in AXES], dtype=int
        )
        self._actuators = np.array(
            [m.actuator(f"{g}_{a}").id for g in GRIPPER_NAMES for a in AXES], dtype=int
        )
        self._origin = np.concatenate([m.body_pos[m.body(f"gripper_{g}").id] for g in GRIPPER_NAMES])
        lower = np.tile(cfg.workspace_lower, 2)
        upper = np.tile(cfg.workspace_upper, 2)
        self.command_space = CommandSpace(
            kind="cartesian_velocity",
            labels=tuple(f"{g}_{a}" for g in GRIPPER_NAMES for a in AXES),
            velocity_limit=np.full(6, cfg.max_speed),
            position_lower=lower,
            position_upper=upper,
            max_separation=cfg.max_separation,
        )
        self._grasps = [pad_equalities(m, g) for g in GRIPPER_NAMES]

    def positions(self) -> np.ndarray:
        """(6,) measured positions of both grippers, left then right, world frame."""
        return self._origin + self.world.data.qpos[self._qpos_adr]

    def state(self) -> RobotState:
        """q: (6,) measured positions; q_target: (6,) the actuator targets; grasped: (left, right),
        each True while every connect of that gripper's pad holds."""
        d = self.world.data
        return RobotState(q=self.positions(), stamp=self.world.time,
                          q_target=self._origin + d.ctrl[self._actuators],
                          grasped=tuple(bool(all(d.eq_active[k] for k in pad)) for pad in self._grasps))

    def apply(self, u: np.ndarray, dt: float) -> None:
        """Move the targets at velocity ``u`` (6,) m/s for ``dt`` s of simulated time."""
        u = as_array("SimGrippers.apply u", u, (6,), finite=True)
        if np.any(np.abs(u) > self.cfg.max_speed * (1 + 1e-9)):
            raise BadInput(f"SimGrippers: |u| exceeds max_speed {self.cfg.max_speed} m/s: {u}")
        rate = np.zeros(self.world.model.nu)
        rate[self._actuators] = u
        self.world.step(self.world.steps_for(dt), ctrl_rate=rate)

    def stop(self) -> None:
        """Hold where the grippers are now (targets := measured positions); idempotent."""
        self.world.data.ctrl[self._actuators] = self.positions() - self._origin
