"""Plastic dough (002): a disc of tetrahedral 3-D flex that keeps an indentation after the finger leaves.

Material model: MuJoCo 4's native elasto-plastic flex (``<elasticity ... yield=...>``) on an
interpolated ("trilinear") flex. The dough's degrees of freedom are the nodes of a background
grid of ``cells`` cells over its bounding box; the vertices of its tetrahedral mesh (what
collides, renders and is measured) follow the nodes by trilinear interpolation. Each grid cell
is linear elastic (Young's modulus ``young`` Pa, Poisson ratio ``poisson``) in the corotated
frame of its deformation, over the part of it the mesh fills (cut-cell quadrature), until its
von Mises equivalent strain exceeds ``yield_strain``; beyond it a return mapping moves the
excess into the cell's plastic strain (``mjData.plastic``), which stays when the load goes and is
part of the integration state (``mjSTATE_PLASTIC`` is inside ``mjSTATE_INTEGRATION``, so every
saved or reset state carries it). The bottom layer of nodes is pinned: dough sticks to its board.

Why interpolated: a press concentrates on the few elements under the fingertip, and MuJoCo's
per-tetrahedron elasticity ("full" dofs) lets them flow without bound under a constant force
(perfect plasticity, no corotation): on a 9-across Kuhn-cut grid, a 4 N press collapsed the
elements on the grid's diagonals (an 11-20 mm hole) and left 1-3 mm elsewhere; on this module's
finer isotropic mesh, 3 N tore 50 mm holes. The grid's cells spread the load and do not invert.
The grid is axis-aligned, so the dough is stiffest where a press lands between the grid's axes:
with 12 x 12 x 5 cells a 3 N press leaves 8.2 mm at azimuth 0 and 7.4 mm at 45 degrees; with
8 x 8 x 4 cells, 10.0 and 6.7 mm (young 3e4): finer cells, more isotropic, slower.

Mesh: a triangulation of the disc (a triangular lattice inside a ring of boundary points,
Delaunay, Laplacian-smoothed) extruded into ``count[1]`` layers; each prism cut into 3
tetrahedra by the diagonals through the lowest-numbered vertex of each side face (conforming
across prisms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay

from shapeservo.errors import BadInput
from shapeservo.sim.objects import check_rgba
from shapeservo.types import check_number

Rgba = tuple[float, float, float, float]
SMOOTHING_PASSES = 3  # Laplacian passes over the disc's interior lattice points


@dataclass(frozen=True)
class DoughConfig:
    """A dough disc of ``radius`` x ``height`` m. Its mesh: ``count`` = (vertices across a
    diameter, vertex layers up); its degrees of freedom: the nodes of ``cells`` = (x, y, z)
    trilinear grid cells over its bounding box (see the module docstring).

    young (Pa), poisson, yield_strain (von Mises equivalent strain at which the material yields),
    damping (s, Rayleigh on the elastic forces), mass (kg), friction (with the table and the
    fingers), radius_contact: the flex's collision radius (m). contact_solref (s, at least two
    physics steps) and contact_solimp: MuJoCo's contact softness; the defaults are stiff, since a
    vertex of a few grams under MuJoCo's default contact lets a fingertip sink into the dough
    instead of denting it.

    Measured on the default disc (timestep 4 ms, CG solver) with an 18 mm fingertip pressed at
    half height under force control (``robots/press.py``): see docs/benchmarks.md for the
    force-depth curve and its spread over azimuths. 0.53x real time while a press is in contact
    (benchmarks/dough_dents.py, on this machine's kind)."""

    radius: float = 0.05
    height: float = 0.04
    count: tuple[int, int] = (13, 6)
    cells: tuple[int, int, int] = (12, 12, 5)
    mass: float = 0.2
    young: float = 5e4
    poisson: float = 0.3
    yield_strain: float = 0.02
    damping: float = 0.002
    friction: float = 1.0
    radius_contact: float = 0.001
    contact_solref: float = 0.008
    contact_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    rgba: Rgba = (0.93, 0.78, 0.55, 1.0)

    def __post_init__(self) -> None:
        if len(self.count) != 2:
            raise BadInput(f"dough.count must be (n across, nz up), got {self.count!r}")
        check_number("dough.count[0]", self.count[0], integer=True, at_least=4, at_most=25)
        check_number("dough.count[1]", self.count[1], integer=True, at_least=2, at_most=12)
        if len(self.cells) != 3:
            raise BadInput(f"dough.cells must be (x, y, z) grid cells, got {self.cells!r}")
        for i, n in enumerate(self.cells):
            check_number(f"dough.cells[{i}]", n, integer=True, at_least=1, at_most=24)
        for name in ("radius", "height", "mass", "young", "yield_strain", "radius_contact"):
            check_number(f"dough.{name}", getattr(self, name), above=0)
        check_number("dough.poisson", self.poisson, at_least=0, at_most=0.49)
        check_number("dough.damping", self.damping, at_least=0)
        check_number("dough.friction", self.friction, above=0)
        check_number("dough.contact_solref", self.contact_solref, above=0)
        check_rgba("dough.rgba", self.rgba)
        if len(self.contact_solimp) != 3:
            raise BadInput(f"dough.contact_solimp must be (dmin, dmax, width), got {self.contact_solimp!r}")
        for i, v in enumerate(self.contact_solimp):
            check_number(f"dough.contact_solimp[{i}]", v, above=0, at_most=1 if i < 2 else None)
        if not 2 * self.radius_contact < min(self.spacing, self.height / (self.count[1] - 1)):
            raise BadInput(f"dough.radius_contact {self.radius_contact} m needs a vertex spacing above "
                           f"{2 * self.radius_contact} m; the mesh gives {self.spacing:.4g} m across, "
                           f"{self.height / (self.count[1] - 1):.4g} m up")

    @property
    def spacing(self) -> float:
        """The mesh's vertex spacing across (m)."""
        return 2 * self.radius / (self.count[0] - 1)


def disc_triangles(radius: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """A triangulated disc: points (P, 2), a ring of them on the rim about ``spacing`` apart
    (the first at azimuth 0) and a triangular lattice of that spacing inside, and triangles
    (T, 3), each counter-clockwise. The lattice stops half a spacing inside the rim; its points
    are moved towards their neighbours' mean (``SMOOTHING_PASSES``) so the triangles between
    lattice and ring are not thin."""
    rim = max(int(round(2 * np.pi * radius / spacing)), 6)
    angle = 2 * np.pi * np.arange(rim) / rim
    ring = radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    k = int(np.ceil(radius / spacing)) + 1
    i, j = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
    lattice = np.stack([spacing * (i + 0.5 * j), spacing * np.sqrt(3) / 2 * j], axis=-1).reshape(-1, 2)
    lattice = lattice[np.linalg.norm(lattice, axis=1) < radius - 0.5 * spacing]
    points = np.concatenate([ring, lattice])
    for _ in range(SMOOTHING_PASSES):
        edges = np.concatenate([Delaunay(points).simplices[:, pair] for pair in ((0, 1), (1, 2), (2, 0))])
        edges = np.concatenate([edges, edges[:, ::-1]])
        total, count = np.zeros_like(points), np.zeros(len(points))
        np.add.at(total, edges[:, 0], points[edges[:, 1]])
        np.add.at(count, edges[:, 0], 1.0)
        points[rim:] = total[rim:] / count[rim:, None]
    triangles = Delaunay(points).simplices
    a, b, c = (points[triangles[:, i]] for i in range(3))
    clockwise = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0] < 0
    triangles[clockwise] = triangles[clockwise][:, [1, 0, 2]]
    return points, triangles


def prism_tetrahedra(triangles: np.ndarray, points_per_layer: int, layers: int) -> np.ndarray:
    """(3 T (layers-1), 4) tetrahedra of the prisms between consecutive layers of a triangulation
    (T, 3) whose vertex v of layer l is numbered l * points_per_layer + v: each prism (a < b < c
    below, A, B, C above) cut by the diagonals a-B, a-C and b-C of its side faces (each through
    the face's lowest-numbered vertex, so neighbouring prisms cut their shared face alike)."""
    a, b, c = np.sort(triangles, axis=1).T
    tets = []
    for layer in range(layers - 1):
        lo, hi = layer * points_per_layer, (layer + 1) * points_per_layer
        tets += [np.stack(t, axis=1) for t in ((a + lo, b + lo, c + lo, c + hi), (a + lo, b + lo, b + hi, c + hi),
                                                (a + lo, a + hi, b + hi, c + hi))]
    return np.concatenate(tets)


def disc_mesh(cfg: DoughConfig) -> tuple[np.ndarray, np.ndarray]:
    """The dough at rest: vertices (V, 3) relative to the centre of its bottom face (layer by
    layer, bottom first), and its tetrahedra (E, 4), each with positive volume (the order
    MuJoCo's flex expects)."""
    flat, triangles = disc_triangles(cfg.radius, cfg.spacing)
    heights = np.linspace(0.0, cfg.height, cfg.count[1])
    points = np.concatenate([np.column_stack([flat, np.full(len(flat), z)]) for z in heights])
    tets = prism_tetrahedra(triangles, len(flat), len(heights))
    a, b, c, d = (points[tets[:, i]] for i in range(4))
    negative = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) < 0
    tets[negative] = tets[negative][:, [1, 0, 2, 3]]
    return points, tets


def place(points: np.ndarray, position: np.ndarray, yaw: float, scale: float = 1.0) -> np.ndarray:
    """``points`` (V, 3) scaled by ``scale`` about the origin, turned by ``yaw`` rad about z, moved to ``position``."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return scale * np.asarray(points, float) @ rot.T + np.asarray(position, float)


def dough_xml(name: str, cfg: DoughConfig, points: np.ndarray, tets: np.ndarray) -> str:
    """The ``<flexcomp type="direct" dof="trilinear">`` of the dough with vertices ``points`` (V,
    3, world) and tetrahedra ``tets`` (E, 4) over ``cfg.cells`` grid cells, the grid's bottom
    layer of nodes fixed where it is built (dough sticks to its board)."""
    point = " ".join(f"{v:.6f}" for v in np.asarray(points, float).ravel())
    element = " ".join(str(int(i)) for i in np.asarray(tets).ravel())
    rgba = " ".join(f"{c:g}" for c in cfg.rgba)
    solimp = " ".join(f"{v:g}" for v in cfg.contact_solimp)
    cx, cy, cz = cfg.cells
    return f"""
    <flexcomp name="{name}" type="direct" dim="3" dof="trilinear" cellcount="{cx} {cy} {cz}" point="{point}"
              element="{element}" radius="{cfg.radius_contact:g}" mass="{cfg.mass:g}" rgba="{rgba}">
      <edge equality="false"/>
      <elasticity young="{cfg.young:g}" poisson="{cfg.poisson:g}" damping="{cfg.damping:g}"
                  yield="{cfg.yield_strain:g}"/>
      <contact selfcollide="none" friction="{cfg.friction:g}" solref="{cfg.contact_solref:g} 1" solimp="{solimp}"/>
      <pin gridrange="0 0 0 {cx} {cy} 0"/>
    </flexcomp>"""
