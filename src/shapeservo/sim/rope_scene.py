"""The rope world: a floor, an elastic rope (flex dim 1), two Cartesian grippers and an RGB-D camera.

Facts behind the numbers are in SIM_NOTES.md: edge equality solref 0.002 keeps stretch < 1%,
twist hinges need damping 1e-3, connects with solref 0.001 hold the grasped vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.camera import CameraConfig, camera_xml
from shapeservo.sim.grippers import GRIPPER_NAMES, GrippersConfig, gripper_xml
from shapeservo.sim.world import SimWorld


@dataclass(frozen=True)
class RopeConfig:
    """An elastic rope of ``vertices`` nodes over ``length`` m; ``stiffness_scale`` multiplies Young's modulus.

    drag: linear damping (N s/m) on every vertex dof, the air drag that lets a hanging rope settle.
    """

    length: float = 0.8
    vertices: int = 41
    radius: float = 0.006
    mass: float = 0.08
    young: float = 1e7
    stiffness_scale: float = 1.0
    damping: float = 0.01
    drag: float = 0.01
    twist_damping: float = 1e-3
    rgba: tuple[float, float, float, float] = (0.85, 0.3, 0.1, 1.0)

    def __post_init__(self) -> None:
        if self.vertices < 3:
            raise BadInput(f"rope.vertices must be >= 3, got {self.vertices}")
        if not (self.length > 0 and self.radius > 0 and self.mass > 0):
            raise BadInput("rope length, radius and mass must be positive")
        if not self.stiffness_scale > 0:
            raise BadInput(f"rope.stiffness_scale must be positive, got {self.stiffness_scale}")
        if not 2 * self.radius < self.spacing:  # MuJoCo: "Spacing must be larger than geometry size"
            raise BadInput(f"object.radius {self.radius} m needs a vertex spacing above {2 * self.radius} m; "
                           f"length / (vertices - 1) is {self.spacing:.4g} m")

    @property
    def spacing(self) -> float:
        return self.length / (self.vertices - 1)


@dataclass(frozen=True)
class RopeSceneConfig:
    """Everything that builds the world; ``height`` is the z of the rope's straight initial line."""

    object: RopeConfig = field(default_factory=RopeConfig)
    grippers: GrippersConfig = field(default_factory=GrippersConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    timestep: float = 0.002
    height: float = 0.8


def rope_xml(rope: RopeConfig, height: float) -> str:
    rgba = " ".join(f"{c:g}" for c in rope.rgba)
    return f"""
    <flexcomp name="rope" type="grid" dim="1" count="{rope.vertices} 1 1" spacing="{rope.spacing:.6g} 1 1"
              pos="0 0 {height:g}" radius="{rope.radius:g}" mass="{rope.mass:g}" rgba="{rgba}">
      <edge equality="true" solref="0.002 1"/>
      <elasticity young="{rope.young * rope.stiffness_scale:g}" damping="{rope.damping:g}"/>
      <contact selfcollide="none"/>
    </flexcomp>"""


def grasp_vertices(cfg: RopeSceneConfig) -> tuple[int, int]:
    """The rope vertices the two grippers hold, ``grippers.grasp_inset`` m from each end."""
    n = cfg.object.vertices
    inset = int(round(cfg.grippers.grasp_inset / cfg.object.spacing))
    if not 0 <= inset < (n - 1) / 2:
        raise BadInput(f"grippers.grasp_inset {cfg.grippers.grasp_inset} m leaves no rope between the grippers")
    return inset, n - 1 - inset


def grasp_span(cfg: RopeSceneConfig) -> float:
    """Rope length (m) between the two grasped vertices."""
    first, last = grasp_vertices(cfg)
    return (last - first) * cfg.object.spacing


def scene_xml(cfg: RopeSceneConfig) -> str:
    """The MJCF text of the whole scene."""
    rope = cfg.object
    vertices = grasp_vertices(cfg)
    grasp_x = [-rope.length / 2 + i * rope.spacing for i in vertices]
    grippers, equalities, actuators = gripper_xml(cfg.grippers, vertices, grasp_x, cfg.height)
    return f"""
<mujoco model="rope_reshape">
  <option timestep="{cfg.timestep:g}" integrator="discrete" tolerance="1e-6" cone="elliptic" solver="Newton"/>
  <visual><quality shadowsize="0"/><global offwidth="{cfg.camera.width}" offheight="{cfg.camera.height}"/>
    <map znear="0.05" zfar="{cfg.camera.max_range * 2:g}"/></visual>
  <worldbody>
    <light pos="0 -1 2.5" dir="0 0.4 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.75 0.75 0.75 1"/>
    {camera_xml(cfg.camera)}
    {grippers}
    {rope_xml(rope, cfg.height)}
  </worldbody>
  <equality>{equalities}</equality>
  <actuator>{actuators}</actuator>
</mujoco>"""


def build_rope_world(cfg: RopeSceneConfig) -> SimWorld:
    """Compile the scene; damp the twist hinges and the vertex dofs (MJCF rejects both)."""
    n = cfg.object.vertices
    spec = mujoco.MjSpec.from_string(scene_xml(cfg))
    for joint in spec.joints:
        if joint.name.startswith("rope_twist"):
            joint.damping = [cfg.object.twist_damping, 0, 0]
    model = spec.compile()
    vertex_dofs = []
    for b in model.flex_vertbodyid[model.flex_vertadr[0] : model.flex_vertadr[0] + n]:
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
                vertex_dofs.append(model.jnt_dofadr[j])
    model.dof_damping[np.array(vertex_dofs, dtype=int)] = cfg.object.drag
    world = SimWorld(model)
    for name, vertex in zip(GRIPPER_NAMES, grasp_vertices(cfg)):
        attach_connect(world, f"grasp_{name}", f"gripper_{name}", "rope", vertex)
    return world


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


def release_connect(world: SimWorld, equality: str) -> None:
    """Deactivate connect ``equality``: the gripper lets go of its vertex."""
    world.data.eq_active[world.model.equality(equality).id] = 0


def kick(world: SimWorld, speed: float = 1e11) -> None:
    """Set every dof's velocity to ``speed``: the next step diverges (a physics blow-up)."""
    world.data.qvel[:] = speed
