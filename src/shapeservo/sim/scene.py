"""A scene from shared pieces: floor, light, camera, a robot (two Cartesian grippers, or the arm of
``sim/arm.py``), one deformable object (``sim/objects.py``) and optional fixed props; compiled with
MjSpec, its vertex dofs damped, and the robot's pads attached to the vertices they start on.

A task module composes a scene and sets its parameters; no task writes its own MJCF world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.camera import NEAR_CLIP, CameraConfig, camera_xml
from shapeservo.sim.grippers import GRIPPER_NAMES, GrippersConfig, grasp_names, gripper_xml
from shapeservo.sim.occluder import OccluderConfig, occluder_xml
from shapeservo.sim.world import SimWorld
from shapeservo.types import check_number, check_numbers

OBJECT = "object"  # the flex name of every non-rope task's object: vertex bodies object_<i>


@dataclass(frozen=True)
class WorldConfig:
    """What every scene shares. solver: "Newton" (rods, blocks) or "CG" (cloth beyond a few hundred
    vertices, 2.4-3x faster there, SIM_NOTES). occluder: what hides part of the object from the
    camera (``sim/occluder.py``; none by default)."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    timestep: float = 0.002
    solver: str = "Newton"
    occluder: OccluderConfig = field(default_factory=OccluderConfig)

    def __post_init__(self) -> None:
        if self.solver not in ("Newton", "CG"):
            raise BadInput(f"solver must be 'Newton' or 'CG', got {self.solver!r}")
        check_number("timestep", self.timestep, at_least=1e-5, at_most=0.01)  # beyond: hangs, or diverges
        center = getattr(self, "center", None)  # where a task's config places its object
        if center is not None:
            check_numbers("center", center, 3)


@dataclass(frozen=True)
class SceneConfig(WorldConfig):
    """A dual-gripper scene: the world and the grippers."""

    grippers: GrippersConfig = field(default_factory=GrippersConfig)

    @property
    def command_speed(self) -> float:
        """The robot's per-axis command bound (m/s)."""
        return self.grippers.max_speed


@dataclass(frozen=True)
class Grasp:
    """Where the grippers start (2, 3) and the vertices each one holds (a pad of one or more)."""

    starts: np.ndarray
    pads: tuple[tuple[int, ...], tuple[int, ...]]


def scene_xml(name: str, cfg: SceneConfig, object_xml: str, flex: str, grasp: Grasp, props: str = "") -> str:
    """The MJCF text of a dual-gripper scene; ``props`` are extra worldbody elements (a peg, a table)."""
    pads = [[f"{flex}_{v}" for v in pad] for pad in grasp.pads]
    robot = gripper_xml(cfg.grippers, [tuple(s) for s in grasp.starts], pads)
    return world_xml(name, cfg, object_xml, robot, props)


def world_xml(name: str, cfg: WorldConfig, object_xml: str, robot: tuple[str, str, str], props: str = "") -> str:
    """The MJCF text of a scene with ``robot``'s (bodies, equalities, actuators) fragments."""
    bodies, equalities, actuators = robot
    return f"""
<mujoco model="{name}">
  {model_options(cfg)}
  <worldbody>
    <light pos="0 -1 2.5" dir="0 0.4 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.75 0.75 0.75 1"/>
    {camera_xml(cfg.camera)}
    {bodies}{props}{occluder_xml(cfg.occluder)}
    {object_xml}
  </worldbody>
  <equality>{equalities}</equality>
  <actuator>{actuators}</actuator>
</mujoco>"""


def model_options(cfg: WorldConfig) -> str:
    """The ``<option>`` and ``<visual>`` elements every scene shares: the discrete integrator flex
    elasticity needs, no shadows (RGB renders 5-10x faster), an offscreen buffer of the camera's size."""
    option = f'timestep="{cfg.timestep!r}" integrator="discrete" tolerance="1e-6" cone="elliptic" solver="{cfg.solver}"'
    return f"""<option {option}/>
  <visual><quality shadowsize="0"/><global offwidth="{cfg.camera.width}" offheight="{cfg.camera.height}"/>
    <map znear="{NEAR_CLIP:g}" zfar="{cfg.camera.max_range * 2:g}"/></visual>"""


def build_world(xml: str, flex: str, grasp: Grasp, drag: float, twist_damping: float | None = None) -> SimWorld:
    """``compile_world``, then each gripper's pad attached to its vertices where they are."""
    world = compile_world(xml, flex, drag, twist_damping)
    attach_pads(world, flex, grasp.pads)
    return world


def compile_world(xml: str, flex: str, drag: float, twist_damping: float | None = None) -> SimWorld:
    """Compile ``xml``; damp the object's twist hinges (rods) and its vertex dofs (MJCF rejects both)."""
    spec = mujoco.MjSpec.from_string(xml)
    if twist_damping is not None:
        for joint in spec.joints:
            if joint.name.startswith(f"{flex}_twist"):
                joint.damping = [twist_damping, 0, 0]
    model = spec.compile()
    f = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, flex)
    bodies = model.flex_vertbodyid[model.flex_vertadr[f]: model.flex_vertadr[f] + model.flex_vertnum[f]]
    dofs = [model.jnt_dofadr[j] for b in bodies for j in range(model.body_jntadr[b],
                                                                   model.body_jntadr[b] + model.body_jntnum[b])
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE]
    model.dof_damping[np.array(dofs, dtype=int)] = drag
    return SimWorld(model)


def attach_pads(world: SimWorld, flex: str, pads: tuple[tuple[int, ...], ...]) -> None:
    """Every connect of each gripper's pad holds its vertex where it is now."""
    for name, pad in zip(GRIPPER_NAMES, pads):
        for equality, vertex in zip(grasp_names(name, len(pad)), pad):
            attach_connect(world, equality, f"gripper_{name}", flex, vertex)


def attach_connect(world: SimWorld, equality: str, body: str, flex: str, vertex: int, pull: bool = False) -> None:
    """Retarget connect ``equality`` from ``body`` to vertex ``vertex`` of ``flex`` and activate it:
    held where it is now, or with ``pull`` drawn onto the body's origin (a grasp that slid there)."""
    m, d = world.model, world.data
    k = m.equality(equality).id
    g = m.body(body).id
    f = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, flex)
    if f < 0:
        raise BadInput(f"no flex named {flex!r} in the model")
    vb = m.flex_vertbodyid[m.flex_vertadr[f] + vertex]
    m.eq_obj2id[k] = vb
    m.eq_data[k, 0:3] = 0.0 if pull else d.xmat[g].reshape(3, 3).T @ (d.xpos[vb] - d.xpos[g])
    m.eq_data[k, 3:6] = 0.0
    d.eq_active[k] = 1


def kick(world: SimWorld, speed: float = 1e11) -> None:
    """Set every dof's velocity to ``speed``: the next step diverges (a physics blow-up)."""
    world.data.qvel[:] = speed
