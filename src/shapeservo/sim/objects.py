"""MJCF builders, one per kind of deformable object: rod (flex dim 1), sheet (dim 2: cloth and the
stiffer shell), soft block (dim 3). Each returns the ``<flexcomp>`` text and the grid position of
every vertex, so a task picks grasp vertices by where they are, not by index arithmetic.

Material facts (SIM_NOTES.md): flex elasticity needs ``integrator="discrete"``; a rod's edge
equality solref 0.002 keeps stretch < 1 %; cloth contact solref 0.005 keeps it out of the floor;
``selfcollide="auto"`` lets a folded cloth lie on itself (about 2x slower).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import check_number, check_numbers

Rgba = tuple[float, float, float, float]
MAX_ROD_VERTICES = 500  # a rod's vertices are bodies of 3+ dofs each: more compiles and steps for minutes


def _rgba(rgba: Rgba) -> str:
    return " ".join(f"{c:g}" for c in rgba)


def _check_positive(section: str, obj: object, names: tuple[str, ...]) -> None:
    for name in names:
        check_number(f"{section}.{name}", getattr(obj, name), above=0)


def check_material(section: str, obj: Any, positive: tuple[str, ...]) -> None:
    """BadInput unless the ``positive`` fields of ``obj`` are finite numbers > 0, its ``damping``
    and ``drag`` (and a rod's ``twist_damping``) finite and >= 0 (negative damping adds energy: the
    settle diverges) and its ``rgba`` four numbers in [0, 1] with a visible alpha."""
    _check_positive(section, obj, positive)
    for name in ("damping", "drag", "twist_damping"):
        if hasattr(obj, name):
            check_number(f"{section}.{name}", getattr(obj, name), at_least=0)
    check_rgba(f"{section}.rgba", obj.rgba)


def check_rgba(name: str, rgba: Rgba) -> None:
    """BadInput unless ``rgba`` is four numbers in [0, 1], alpha above 0 (an invisible object)."""
    for k, c in enumerate(check_numbers(name, rgba, 4)):
        check_number(f"{name}[{k}]", c, at_least=0, at_most=1, **({"above": 0} if k == 3 else {}))


@dataclass(frozen=True)
class RodConfig:
    """An elastic rod of ``vertices`` nodes over ``length`` m; ``stiffness_scale`` multiplies Young's
    modulus (Pa). drag: linear damping (N s/m) on every vertex dof, the air drag that lets a hanging
    rod settle; twist_damping: on the rod's twist hinges, which otherwise spin up."""

    length: float = 0.8
    vertices: int = 41
    radius: float = 0.006
    mass: float = 0.08
    young: float = 1e7
    stiffness_scale: float = 1.0
    damping: float = 0.01
    drag: float = 0.01
    twist_damping: float = 1e-3
    rgba: Rgba = (0.85, 0.3, 0.1, 1.0)

    def __post_init__(self) -> None:
        check_number("object.vertices", self.vertices, integer=True, at_least=3, at_most=MAX_ROD_VERTICES)
        check_material("object", self, ("length", "radius", "mass", "young", "stiffness_scale"))
        if not 2 * self.radius < self.spacing:  # MuJoCo: "Spacing must be larger than geometry size"
            raise BadInput(f"object.radius {self.radius} m needs a vertex spacing above {2 * self.radius} m; "
                           f"length / (vertices - 1) is {self.spacing:.4g} m")

    @property
    def spacing(self) -> float:
        return self.length / (self.vertices - 1)

    def rest_positions(self) -> np.ndarray:
        """(V, 3) vertex positions relative to the rod's centre, along x."""
        x = -self.length / 2 + self.spacing * np.arange(self.vertices)
        return np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)


def rod_xml(name: str, rod: RodConfig, pos: tuple[float, float, float]) -> str:
    """A straight rod along x centred at ``pos`` (vertex bodies ``<name>_<i>``)."""
    p = " ".join(f"{v:g}" for v in pos)
    return f"""
    <flexcomp name="{name}" type="grid" dim="1" count="{rod.vertices} 1 1" spacing="{rod.spacing:.6g} 1 1"
              pos="{p}" radius="{rod.radius:g}" mass="{rod.mass:g}" rgba="{_rgba(rod.rgba)}">
      <edge equality="true" solref="0.002 1"/>
      <elasticity young="{rod.young * rod.stiffness_scale:g}" damping="{rod.damping:g}"/>
      <contact selfcollide="none"/>
    </flexcomp>"""


@dataclass(frozen=True)
class SheetConfig:
    """A rectangular shell of ``count`` = (nx, ny) vertices ``spacing`` m apart, lying in the xy plane
    (``vertical``: in the xz plane, hanging). Young's modulus ``young`` Pa times ``stiffness_scale``,
    ``thickness`` m; bending and stretching both elastic. ``hole_radius`` m > 0 removes the vertices
    within that distance of the centre and their triangles (a hole). ``bow`` m bends the rest shape
    out of its plane (a parabola over x, 0 at the ends, ``bow`` at the middle; + is -y for a vertical
    sheet, +z for a lying one): a shell's preferred side to buckle to. selfcollide: "none" or "auto"."""

    count: tuple[int, int] = (10, 10)
    spacing: float = 0.03
    mass: float = 0.05
    young: float = 5e5
    poisson: float = 0.2
    thickness: float = 1e-3
    stiffness_scale: float = 1.0
    damping: float = 0.01
    drag: float = 0.01
    radius: float = 0.003
    hole_radius: float = 0.0
    bow: float = 0.0
    friction: float = 1.0
    selfcollide: str = "none"
    vertical: bool = True
    rgba: Rgba = (0.25, 0.45, 0.8, 1.0)

    def __post_init__(self) -> None:
        if len(self.count) != 2 or min(self.count) < 2:
            raise BadInput(f"object.count must be two vertex counts >= 2, got {self.count!r}")
        for i, c in enumerate(self.count):
            check_number(f"object.count[{i}]", c, integer=True, at_least=2, at_most=200)
        check_material("object", self, ("spacing", "mass", "young", "thickness", "stiffness_scale", "radius"))
        check_number("object.poisson", self.poisson, at_least=0, at_most=0.49)
        check_number("object.hole_radius", self.hole_radius, at_least=0)
        check_number("object.bow", self.bow)
        check_number("object.friction", self.friction, at_least=0)
        if self.selfcollide not in ("none", "auto"):
            raise BadInput(f"object.selfcollide must be 'none' or 'auto', got {self.selfcollide!r}")
        if not 2 * self.radius < self.spacing:
            raise BadInput(f"object.radius {self.radius} m needs a spacing above {2 * self.radius} m")
        if self.hole_radius and 2 * self.hole_radius >= min(self.count) * self.spacing / 2:
            raise BadInput(f"object.hole_radius {self.hole_radius} m leaves too little sheet around the hole")

    def grid_positions(self) -> np.ndarray:
        """(nx * ny, 3) positions of the full grid relative to its centre, x fastest."""
        nx, ny = self.count
        i, j = np.meshgrid(np.arange(nx), np.arange(ny))
        u = (i.ravel() - (nx - 1) / 2) * self.spacing
        v = (j.ravel() - (ny - 1) / 2) * self.spacing
        half = (nx - 1) / 2 * self.spacing
        w = self.bow * (1.0 - (u / half) ** 2)
        return np.stack([u, -w, v] if self.vertical else [u, v, w], axis=1)

    def _flat(self, grid: np.ndarray) -> np.ndarray:
        """(V, 2) in-plane coordinates of grid positions (V, 3)."""
        return grid[:, [0, 2]] if self.vertical else grid[:, :2]

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) rest positions (relative to the centre) and (T, 3) triangles of the sheet, the hole cut."""
        nx, ny = self.count
        grid = self.grid_positions()
        keep = np.ones(len(grid), bool)
        if self.hole_radius > 0:
            keep = np.linalg.norm(self._flat(grid), axis=1) > self.hole_radius
        index = np.full(len(grid), -1)
        index[keep] = np.arange(int(keep.sum()))
        a = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
        quads = np.stack([a, a + 1, a + nx + 1, a + nx], axis=1)
        tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        tris = tris[keep[tris].all(axis=1)]
        return grid[keep], index[tris]


def sheet_xml(name: str, sheet: SheetConfig, pos: tuple[float, float, float]) -> str:
    """The sheet centred at ``pos`` as an explicit triangle mesh (vertex bodies ``<name>_<i>``)."""
    points, tris = sheet.mesh()
    point = " ".join(f"{v:.6g}" for v in (points + np.asarray(pos)).ravel())
    element = " ".join(str(int(v)) for v in tris.ravel())
    return f"""
    <flexcomp name="{name}" type="direct" dim="2" point="{point}" element="{element}"
              radius="{sheet.radius:g}" mass="{sheet.mass:g}" rgba="{_rgba(sheet.rgba)}">
      <edge equality="false"/>
      <elasticity young="{sheet.young * sheet.stiffness_scale:g}" poisson="{sheet.poisson:g}"
                  thickness="{sheet.thickness:g}" elastic2d="both" damping="{sheet.damping:g}"/>
      <contact selfcollide="{sheet.selfcollide}" solref="0.005 1" friction="{sheet.friction:g}"/>
    </flexcomp>"""


@dataclass(frozen=True)
class BlockConfig:
    """A soft block of ``count`` = (nx, ny, nz) vertices ``spacing`` m apart (tetrahedral, every
    vertex a body so it can be grasped), Young's modulus ``young`` Pa times ``stiffness_scale``."""

    count: tuple[int, int, int] = (6, 4, 3)
    spacing: float = 0.02
    mass: float = 0.05
    young: float = 2e4
    poisson: float = 0.25
    stiffness_scale: float = 1.0
    damping: float = 0.002
    drag: float = 0.01
    radius: float = 0.004
    rgba: Rgba = (0.95, 0.8, 0.2, 1.0)

    def __post_init__(self) -> None:
        if len(self.count) != 3:
            raise BadInput(f"object.count must be three vertex counts, got {self.count!r}")
        for i, c in enumerate(self.count):
            check_number(f"object.count[{i}]", c, integer=True, at_least=2, at_most=50)
        check_material("object", self, ("spacing", "mass", "young", "stiffness_scale", "radius"))
        check_number("object.poisson", self.poisson, at_least=0, at_most=0.49)
        if not 2 * self.radius < self.spacing:
            raise BadInput(f"object.radius {self.radius} m needs a spacing above {2 * self.radius} m")

    @property
    def size(self) -> np.ndarray:
        """(3,) edge lengths of the block in m."""
        return (np.asarray(self.count) - 1) * self.spacing

    def rest_positions(self) -> np.ndarray:
        """(V, 3) vertex positions relative to the block's centre, in MuJoCo's grid order (z fastest)."""
        axes = [(np.arange(c) - (c - 1) / 2) * self.spacing for c in self.count]
        x, y, z = np.meshgrid(*axes, indexing="ij")
        return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def block_xml(name: str, block: BlockConfig, pos: tuple[float, float, float], pins: tuple[int, ...] = ()) -> str:
    """The block centred at ``pos`` (vertex bodies ``<name>_<i>``); the vertices ``pins`` are fixed
    to the world where they are built (a clamped end)."""
    count = " ".join(str(c) for c in block.count)
    p = " ".join(f"{v:g}" for v in pos)
    pin = f'<pin id="{" ".join(str(i) for i in pins)}"/>' if pins else ""
    return f"""
    <flexcomp name="{name}" type="grid" dim="3" count="{count}" spacing="{block.spacing:g} {block.spacing:g}
              {block.spacing:g}" pos="{p}" radius="{block.radius:g}" mass="{block.mass:g}" rgba="{_rgba(block.rgba)}">
      <edge equality="false"/>
      <elasticity young="{block.young * block.stiffness_scale:g}" poisson="{block.poisson:g}"
                  damping="{block.damping:g}"/>
      <contact selfcollide="none"/>{pin}
    </flexcomp>"""


def nearest_vertices(positions: np.ndarray, points: np.ndarray) -> list[int]:
    """Index of the vertex of ``positions`` (V, 3) nearest each of ``points`` (k, 3)."""
    d = np.linalg.norm(positions[None, :, :] - np.asarray(points, float)[:, None, :], axis=2)
    return [int(i) for i in np.argmin(d, axis=1)]
