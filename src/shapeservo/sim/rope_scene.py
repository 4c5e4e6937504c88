"""The rope world: an elastic rope (a rod, flex dim 1) hanging between two Cartesian grippers, seen
by an RGB-D camera; composed from the shared scene pieces (``sim/scene.py``, ``sim/objects.py``).

Facts behind the numbers are in SIM_NOTES.md: edge equality solref 0.002 keeps stretch < 1%,
twist hinges need damping 1e-3, connects with solref 0.001 hold the grasped vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.sim.objects import RodConfig, rod_xml
from shapeservo.sim.scene import Grasp, SceneConfig, build_world, scene_xml
from shapeservo.sim.world import SimWorld
from shapeservo.types import check_number

RopeConfig = RodConfig  # the rope is the rod builder's default


@dataclass(frozen=True)
class RopeSceneConfig(SceneConfig):
    """Everything that builds the world; ``height`` is the z of the rope's straight initial line."""

    object: RodConfig = field(default_factory=RodConfig)
    height: float = 0.8

    def __post_init__(self) -> None:
        """BadInput, before anything is built, for a rope whose grippers would start outside their
        box (``height``), hold no rope between them (``grippers.grasp_inset``) or start farther
        apart than the rope between the grasps (``grippers.start_separation``)."""
        super().__post_init__()
        low, high = self.grippers.workspace_lower[2], self.grippers.workspace_upper[2]
        check_number("height", self.height, at_least=low, at_most=high)
        if self.grippers.start_separation > grasp_span(self):
            raise BadInput(f"grippers.start_separation {self.grippers.start_separation} m exceeds the "
                           f"{grasp_span(self):.3g} m of rope between the grasps")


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


def rope_grasp(cfg: RopeSceneConfig) -> Grasp:
    """Each gripper on its grasp vertex of the straight rope."""
    vertices = grasp_vertices(cfg)
    starts = cfg.object.rest_positions()[list(vertices)] + np.array([0.0, 0.0, cfg.height])
    return Grasp(starts=starts, pads=((vertices[0],), (vertices[1],)))


def build_rope_world(cfg: RopeSceneConfig) -> SimWorld:
    grasp = rope_grasp(cfg)
    xml = scene_xml("rope_reshape", cfg, rod_xml("rope", cfg.object, (0.0, 0.0, cfg.height)), "rope", grasp)
    return build_world(xml, "rope", grasp, cfg.object.drag, cfg.object.twist_damping)
