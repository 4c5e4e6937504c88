"""Plastic dough (002): a disc of tetrahedral 3-D flex that keeps an indentation after the finger leaves.

Material model: MuJoCo 4's native elasto-plastic flex (``<elasticity ... yield=...>``). Each
tetrahedron is linear elastic (Young's modulus ``young`` Pa, Poisson ratio ``poisson``) until its
von Mises equivalent strain exceeds ``yield_strain``; beyond it a return mapping moves the excess
into the element's plastic strain (``mjData.plastic``), which stays when the load goes and is part
of the integration state (``mjSTATE_PLASTIC`` is inside ``mjSTATE_INTEGRATION``, so every saved or
reset state carries it). SIM_NOTES: yield 0.02 keeps a 16 mm press; 0.005 sags on under gravity.

Mesh: the (n, n, nz) vertex grid of the unit square prism cut into 6 tetrahedra per cube (Kuhn's
subdivision, conforming across cubes), the square mapped onto the disc by the elliptical grid map
x' = x sqrt(1 - y^2 / 2), y' = y sqrt(1 - x^2 / 2) (smooth, no degenerate element). The grid is
not the same in every direction: where a press lands on it changes the dent it leaves (measured
in docs/benchmarks.md). A disc of concentric rings extruded into prisms was tried and rejected:
under a force-controlled press its elements crushed at a third of the force.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import check_number

Rgba = tuple[float, float, float, float]


@dataclass(frozen=True)
class DoughConfig:
    """A dough disc of ``radius`` x ``height`` m on ``count`` = (n across, nz up) vertices.

    young (Pa), poisson, yield_strain (von Mises equivalent strain at which the material yields),
    damping (s, Rayleigh on the elastic forces), mass (kg), friction (with the table and the
    fingers), radius_contact: the flex's collision radius (m). contact_solref (s, at least two
    physics steps) and contact_solimp: MuJoCo's contact softness; the defaults are stiff, since a
    vertex of a few grams under MuJoCo's default contact lets a fingertip sink into the dough
    instead of denting it.

    Measured on the default disc (timestep 4 ms) with an 18 mm fingertip pressed at half height
    under force control (``robots/press.py``): 4 N leaves dents of 1.9 to 3.0 mm where the press
    lands within 30 degrees of a grid axis but 11 mm on a diagonal, where the grid's elements
    are squeezed and collapse under the tip; 2.5 N leaves 0.7 to 1.7 mm. With a 12 mm tip the
    elements under it collapse past about 7 mm of indentation at any azimuth."""

    radius: float = 0.05
    height: float = 0.04
    count: tuple[int, int] = (9, 4)
    mass: float = 0.2
    young: float = 1e5
    poisson: float = 0.3
    yield_strain: float = 0.03
    damping: float = 0.002
    friction: float = 1.0
    radius_contact: float = 0.001
    contact_solref: float = 0.008
    contact_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    rgba: Rgba = (0.93, 0.78, 0.55, 1.0)

    def __post_init__(self) -> None:
        if len(self.count) != 2:
            raise BadInput(f"dough.count must be (n across, nz up), got {self.count!r}")
        check_number("dough.count[0]", self.count[0], integer=True, at_least=3, at_most=25)
        check_number("dough.count[1]", self.count[1], integer=True, at_least=2, at_most=12)
        for name in ("radius", "height", "mass", "young", "yield_strain", "radius_contact"):
            check_number(f"dough.{name}", getattr(self, name), above=0)
        check_number("dough.poisson", self.poisson, at_least=0, at_most=0.49)
        check_number("dough.damping", self.damping, at_least=0)
        check_number("dough.friction", self.friction, above=0)
        check_number("dough.contact_solref", self.contact_solref, above=0)
        if len(self.contact_solimp) != 3:
            raise BadInput(f"dough.contact_solimp must be (dmin, dmax, width), got {self.contact_solimp!r}")
        for i, v in enumerate(self.contact_solimp):
            check_number(f"dough.contact_solimp[{i}]", v, above=0, at_most=1 if i < 2 else None)
        spacing = min(2 * self.radius / (self.count[0] - 1), self.height / (self.count[1] - 1))
        if not 2 * self.radius_contact < spacing:
            raise BadInput(f"dough.radius_contact {self.radius_contact} m needs a vertex spacing above "
                           f"{2 * self.radius_contact} m; the mesh gives {spacing:.4g} m")


def kuhn_tetrahedra(shape: tuple[int, int, int]) -> np.ndarray:
    """(6 (nx-1)(ny-1)(nz-1), 4) vertex indices of a grid of ``shape`` vertices (index
    i * ny * nz + j * nz + k, z fastest), each cube cut into the 6 tetrahedra along its main
    diagonal, one per order of the three axes (Kuhn's subdivision, conforming across cubes)."""
    nx, ny, nz = shape
    index = np.arange(nx * ny * nz).reshape(shape)
    steps = np.eye(3, dtype=int)
    tets = []
    for order in itertools.permutations(range(3)):
        corners = [np.zeros(3, dtype=int)]
        for axis in order:
            corners.append(corners[-1] + steps[axis])
        tets.append(np.stack([index[c[0]: nx - 1 + c[0], c[1]: ny - 1 + c[1], c[2]: nz - 1 + c[2]].ravel()
                              for c in corners], axis=1))
    return np.concatenate(tets)


def disc_mesh(cfg: DoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """The dough at rest: vertices (V, 3) relative to the centre of its bottom face, and its
    tetrahedra (E, 4), each with positive volume (the order MuJoCo's flex expects)."""
    n, nz = cfg.count
    u = np.linspace(-1.0, 1.0, n)
    x, y, z = np.meshgrid(u, u, np.linspace(0.0, 1.0, nz), indexing="ij")
    x, y, z = x.ravel(), y.ravel(), z.ravel()
    points = np.stack([cfg.radius * x * np.sqrt(1 - y**2 / 2), cfg.radius * y * np.sqrt(1 - x**2 / 2),
                       cfg.height * z], axis=1)
    tets = kuhn_tetrahedra((n, n, nz))
    a, b, c, d = (points[tets[:, i]] for i in range(4))
    negative = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    tets[negative] = tets[negative][:, [1, 0, 2, 3]]
    return points, tets


def place(points: np.ndarray, position: np.ndarray, yaw: float, scale: float = 1.0) -> np.ndarray:
    """``points`` (V, 3) scaled by ``scale`` about the origin, turned by ``yaw`` rad about z, moved to ``position``."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return scale * np.asarray(points, float) @ rot.T + np.asarray(position, float)


def dough_xml(name: str, cfg: DoughConfig, points: np.ndarray, tets: np.ndarray, pins: np.ndarray | None = None) -> str:
    """The ``<flexcomp type="direct">`` of the dough with vertices ``points`` (V, 3, world) and
    tetrahedra ``tets`` (E, 4); the vertices ``pins`` (indices) are fixed where they are built
    (dough sticks to the board it rests on)."""
    point = " ".join(f"{v:.6f}" for v in np.asarray(points, float).ravel())
    element = " ".join(str(int(i)) for i in np.asarray(tets).ravel())
    rgba = " ".join(f"{c:g}" for c in cfg.rgba)
    solimp = " ".join(f"{v:g}" for v in cfg.contact_solimp)
    pin = "" if pins is None or not len(pins) else f'<pin id="{" ".join(str(int(i)) for i in pins)}"/>'
    return f"""
    <flexcomp name="{name}" type="direct" dim="3" point="{point}" element="{element}"
              radius="{cfg.radius_contact:g}" mass="{cfg.mass:g}" rgba="{rgba}">
      <edge equality="false"/>
      <elasticity young="{cfg.young:g}" poisson="{cfg.poisson:g}" damping="{cfg.damping:g}"
                  yield="{cfg.yield_strain:g}"/>
      <contact selfcollide="none" friction="{cfg.friction:g}" solref="{cfg.contact_solref:g} 1" solimp="{solimp}"/>{pin}
    </flexcomp>"""
