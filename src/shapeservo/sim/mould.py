"""A flexible mould around the dough (002 IV-B): four plates, one per side of a square around the
disc, that the fingers press against so the dough takes their flat faces.

002 used a flexible plastic band. Simulated as a 2-D flex band (48 x 4 elements, Young 5e7, 1 mm
thick) it flattened a side as wanted but ran at 0.15x real time, and the fingers' friction lifted
it off the table. Here each side is a rigid plate on two joints: a slide along its inward normal
and a hinge about the vertical through its centre whose spring is the band's bending stiffness,
so a press off the plate's centre turns it. The slide rests against the mould's frame (its lower
limit: the dough squeezed by the other sides cannot push a plate out), goes in at most
``travel``, and its spring is the band's hoop stiffness: a plate springs back off the dough when
the finger leaves, and a press beyond what the dough yields at pushes it in only as far as the
spring lets it (a perfectly plastic dough under a flat plate at constant force would otherwise
flow without bound: 8 N moved an unsprung plate 25 mm where 5 N moved it 0.5 mm).
Plate k (k = 0..3) faces azimuth k * 90 degrees, its inner face ``gap`` m outside the dough's rim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.sim.objects import check_rgba
from shapeservo.types import check_number


@dataclass(frozen=True)
class MouldConfig:
    """Plates ``thickness`` x 2 ``half_length`` x ``height`` m, their bottom ``bottom`` m above
    the table (the default plates reach from above the default dough's bottom layer of grid
    cells, which its board holds and a plate could not flatten, to 1 mm above its top, so the
    cameras see only its top face), their inner faces ``gap`` m outside the dough's rim; mass (kg each),
    friction, travel (m: how far a plate may go in), slide_stiffness (N/m: the band's hoop
    stiffness), slide_damping (N s/m),
    turn_stiffness (N m/rad: its bending), turn_damping (N m s/rad).
    ``half_length`` must leave the plates' corners apart when they have moved in (a plate longer
    than the square's half side would hit its neighbour)."""

    thickness: float = 0.008
    half_length: float = 0.04
    height: float = 0.029
    bottom: float = 0.012
    gap: float = 0.001
    mass: float = 0.03
    friction: float = 0.3
    travel: float = 0.01
    slide_stiffness: float = 300.0
    slide_damping: float = 2.0
    turn_stiffness: float = 0.5
    turn_damping: float = 0.05
    rgba: tuple[float, float, float, float] = (0.6, 0.8, 0.9, 1.0)

    def __post_init__(self) -> None:
        for name in ("thickness", "half_length", "height", "travel", "mass", "friction", "slide_stiffness",
                     "turn_stiffness"):
            check_number(f"mould.{name}", getattr(self, name), above=0)
        for name in ("bottom", "gap", "slide_damping", "turn_damping"):
            check_number(f"mould.{name}", getattr(self, name), at_least=0)
        check_rgba("mould.rgba", self.rgba)

    def outer(self, radius: float) -> float:
        """The distance (m) from the dough's axis to a plate's outer face, where a finger presses."""
        return radius + self.gap + self.thickness


def mould_xml(cfg: MouldConfig, centre: tuple[float, float], radius: float, yaw: float = 0.0) -> str:
    """The four plates' bodies around a dough of ``radius`` m whose axis is at ``centre`` (x, y),
    the mould turned ``yaw`` rad about it (its slide joints ``plate<k>_slide``: positive inwards)."""
    bodies = []
    distance = radius + cfg.gap + cfg.thickness / 2
    for k in range(4):
        angle = yaw + k * np.pi / 2
        x, y = np.asarray(centre, float) + distance * np.array([np.cos(angle), np.sin(angle)])
        degrees = np.rad2deg(angle)  # MJCF's euler is in degrees
        bodies.append(
            f'<body name="plate{k}" pos="{x:.6f} {y:.6f} {cfg.bottom + cfg.height / 2:.6f}" euler="0 0 {degrees:.4f}">'
            f'<joint name="plate{k}_slide" type="slide" axis="-1 0 0" range="0 {cfg.travel:g}" limited="true" '
            f'stiffness="{cfg.slide_stiffness:g}" '
            f'damping="{cfg.slide_damping:g}" armature="0.05"/>'
            f'<joint name="plate{k}_turn" type="hinge" axis="0 0 1" stiffness="{cfg.turn_stiffness:g}" '
            f'damping="{cfg.turn_damping:g}" armature="0.001"/>'
            f'<geom name="plate{k}" type="box" size="{cfg.thickness / 2:g} {cfg.half_length:g} {cfg.height / 2:g}" '
            f'mass="{cfg.mass:g}" friction="{cfg.friction:g}" rgba="{" ".join(f"{v:g}" for v in cfg.rgba)}"/></body>')
    return "".join(bodies)
