"""TSDF fusion of depth images through a deformation (000 VI-B), and the virtual camera that makes
depth images out of the point clouds the tracker receives.

A :class:`TSDFVolume` V = {D(x), Omega(x)} lives on a regular voxel grid in the *reference* frame.
When a depth image I arrives, every voxel centre x is moved into the live frame by the current
deformation (x~ = W(x; G), 000 (6), given by the caller as the warped centres), projected into I at
the pixel u nearest to its image, and

    d(x) = max(min((I(u) - z(x~)) / tau, 1), -1)                                   (000 (8))

with z(x~) the depth of x~ along the camera's optical axis, then

    D(x) <- (D(x) Omega(x) + d(x) w) / (Omega(x) + w),   Omega(x) <- min(Omega(x) + w, Omega_max).

As in KinectFusion, a voxel is left alone where it projects outside the image or behind the camera,
where I(u) is 0 or not finite (no return), and where I(u) - z < -tau: it lies behind the observed
surface (occluded, or inside the object), so the image says nothing about it. Voxels in front of
the surface are updated with d = 1 (free space), which carves away surface that is no longer seen.
The reference surface is extracted by marching cubes over the cubes whose eight corners have all
been observed (Omega > 0), so unobserved space yields no surface.

:func:`zbuffer` turns a cloud into a depth image (each point splatted on a small pixel square so
that a cloud sampled about once per pixel leaves no holes; a pixel keeps the nearest surface, the
splats on it within a slope of the nearest depth, averaged by their distance in the image), and
:func:`look_at_camera` makes a pinhole camera at the cloud's viewpoint just large enough to see it;
a :class:`DepthView` (such an image with its camera) says which points the camera saw, the
projective visibility test of DynamicFusion's data association.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from shapeservo.errors import BadInput
from shapeservo.perception.backproject import project
from shapeservo.types import CameraIntrinsics, as_array, check_number

# a voxel closer to the optical centre than this (m) along the optical axis is not projected
_MIN_DEPTH = 1e-6
# look_at_camera refuses an image wider or taller than this many pixels (a bad pixel_m or viewpoint)
_MAX_IMAGE_SIDE = 8192
# zbuffer: a splatted point within this slope (depth per image distance, tan ~70 degrees) of the
# nearest depth on a pixel belongs to the same surface
_SPLAT_SLOPE = 3.0
# zbuffer: a splat's weight falls off as a Gaussian of this many pixels times radius_px
_SPLAT_SIGMA = 0.7


@dataclass(frozen=True)
class TSDFConfig:
    """voxel m: the grid's spacing; truncation m: tau of 000 (8), at least one voxel so that every
    zero crossing has an observed voxel on each side; max_weight: Omega_max; margin m: the free space
    :meth:`TSDFVolume.around` adds around the points on every side; max_voxels: a grid with more
    voxels than this is refused (BadInput), a guard against a bad bound."""

    voxel: float = 0.005
    truncation: float = 0.015
    max_weight: float = 50.0
    margin: float = 0.03
    max_voxels: int = 4_000_000

    def __post_init__(self) -> None:
        for name in ("voxel", "truncation", "max_weight"):
            check_number(f"tsdf.{name}", getattr(self, name), above=0)
        check_number("tsdf.margin", self.margin, at_least=0)
        check_number("tsdf.max_voxels", self.max_voxels, integer=True, at_least=8)
        if self.truncation < self.voxel:
            raise BadInput(f"tsdf.truncation ({self.truncation} m) must be at least one voxel ({self.voxel} m)")


def _rigid(name: str, T: Any) -> np.ndarray:
    """T (4, 4) as a float array; BadInput unless finite with an orthonormal rotation (det +1) and
    last row (0, 0, 0, 1)."""
    T = as_array(name, T, (4, 4), finite=True)
    R = T[:3, :3]
    if (np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9 or np.abs(R.T @ R - np.eye(3)).max() > 1e-6
            or np.linalg.det(R) < 0):
        raise BadInput(f"{name}: not a rigid transform (rotation and translation, last row 0 0 0 1)")
    return T


def _check_intrinsics(name: str, intrinsics: Any) -> CameraIntrinsics:
    if not isinstance(intrinsics, CameraIntrinsics):
        raise BadInput(f"{name}: expected CameraIntrinsics, got {type(intrinsics).__name__}")
    return intrinsics


class TSDFVolume:
    """A TSDF volume on the axis-aligned box [lower, upper] (3,) m of the reference frame.

    The grid has ``shape`` = (X, Y, Z) voxels of edge ``cfg.voxel``, X = max(2, ceil((upper_x -
    lower_x) / voxel)) and so on; voxel (i, j, k) has its centre at lower + ((i, j, k) + 0.5) voxel,
    so the grid covers [lower, upper'] with ``upper`` = lower + shape * voxel, at least the box asked
    for. ``tsdf`` (X, Y, Z) holds D in [-1, 1] (1 where unobserved), ``weight`` (X, Y, Z) holds
    Omega (0 where unobserved). Besides D and Omega (16 bytes a voxel), the first ``integrate`` keeps
    the voxel centres and a work space (about 100 bytes a voxel, 13 MB for 128k voxels).
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray, cfg: TSDFConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else TSDFConfig()
        if not isinstance(self.cfg, TSDFConfig):
            raise BadInput(f"tsdf: cfg must be a TSDFConfig, got {type(self.cfg).__name__}")
        lower = as_array("tsdf lower", lower, (3,), finite=True)
        upper = as_array("tsdf upper", upper, (3,), finite=True)
        if np.any(lower >= upper):
            raise BadInput(f"tsdf: lower {lower} must lie below upper {upper} on every axis")
        voxel = self.cfg.voxel
        counts = [max(2, math.ceil((float(b) - float(a)) / voxel - 1e-9)) for a, b in zip(lower, upper)]
        total = counts[0] * counts[1] * counts[2]
        if total > self.cfg.max_voxels:
            raise BadInput(f"tsdf: a {counts[0]} x {counts[1]} x {counts[2]} grid ({total} voxels) exceeds "
                           f"max_voxels = {self.cfg.max_voxels}")
        self.shape: tuple[int, int, int] = (counts[0], counts[1], counts[2])
        self.lower = lower
        self.upper = as_array("tsdf upper", lower + np.array(self.shape) * voxel, (3,))
        self._tsdf = np.ones(self.shape)
        self._weight = np.zeros(self.shape)
        self._centres: np.ndarray | None = None
        self._rows: np.ndarray | None = None
        self._work: np.ndarray | None = None

    @classmethod
    def around(cls, points: np.ndarray, cfg: TSDFConfig | None = None) -> TSDFVolume:
        """The volume over the bounding box of ``points`` (N, 3), N >= 1, widened by ``cfg.margin`` on
        every side (and to at least two voxels on every axis)."""
        cfg = cfg if cfg is not None else TSDFConfig()
        if not isinstance(cfg, TSDFConfig):
            raise BadInput(f"tsdf: cfg must be a TSDFConfig, got {type(cfg).__name__}")
        points = as_array("tsdf.around points", points, (None, 3), finite=True)
        if len(points) == 0:
            raise BadInput("tsdf.around: needs at least one point")
        lower, upper = points.min(axis=0) - cfg.margin, points.max(axis=0) + cfg.margin
        half = np.maximum(upper - lower, 2 * cfg.voxel) / 2.0
        mid = (lower + upper) / 2.0
        return cls(mid - half, mid + half, cfg)

    @property
    def voxel(self) -> float:
        return self.cfg.voxel

    @property
    def tsdf(self) -> np.ndarray:
        """(X, Y, Z) D: a read-only view that follows later updates (copy it to keep a snapshot)."""
        view = self._tsdf.view()
        view.flags.writeable = False
        return view

    @property
    def weight(self) -> np.ndarray:
        """(X, Y, Z) Omega: a read-only view that follows later updates (copy it to keep a snapshot)."""
        view = self._weight.view()
        view.flags.writeable = False
        return view

    def centres(self) -> np.ndarray:
        """(V, 3) voxel centres in the reference frame, V = X Y Z, in the C order of ``tsdf.ravel()``;
        read-only."""
        if self._centres is None:
            axes = [self.lower[a] + (np.arange(n) + 0.5) * self.cfg.voxel for a, n in enumerate(self.shape)]
            grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            grid.setflags(write=False)
            self._centres = grid
        return self._centres

    def reset(self) -> None:
        """Forget every observation: all voxels unobserved (D = 1, Omega = 0)."""
        self._tsdf.fill(1.0)
        self._weight.fill(0.0)

    def _centres_rows(self) -> np.ndarray:
        """(3, V) the voxel centres, one contiguous row per axis."""
        if self._rows is None:
            self._rows = np.ascontiguousarray(self.centres().T)
            self._rows.setflags(write=False)
        return self._rows

    @property
    def _scratch(self) -> np.ndarray:
        """(7, V) work space of integrate: the camera-frame points, 1 / z, the warped centres."""
        if self._work is None:
            self._work = np.empty((7, self._tsdf.size))
        return self._work

    def _warped(self, warped: np.ndarray | Callable[[np.ndarray], np.ndarray] | None,
                voxels: np.ndarray | None) -> np.ndarray:
        """(3, V) the warped centres (of ``voxels`` alone when given), one contiguous row per axis."""
        if warped is None:
            rows = self._centres_rows()
            return rows if voxels is None else rows[:, voxels]
        if callable(warped):
            warped = warped(self.centres() if voxels is None else self.centres()[voxels])
        n = self._tsdf.size if voxels is None else len(voxels)
        try:
            pts = np.asarray(warped, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise BadInput(f"tsdf.integrate warped: cannot convert to float64 array ({exc})") from exc
        if pts.shape != (n, 3):
            raise BadInput(f"tsdf.integrate warped: expected shape ({n}, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise BadInput("tsdf.integrate warped: contains non-finite values")
        if voxels is not None:
            return np.ascontiguousarray(pts.T)
        rows = self._scratch[4:]
        np.copyto(rows, pts.T)
        return rows

    def integrate(
        self,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        T_world_cam: np.ndarray,
        warped: np.ndarray | Callable[[np.ndarray], np.ndarray] | None = None,
        weight: float = 1.0,
        voxels: np.ndarray | None = None,
    ) -> int:
        """Fuse one depth image by 000 (8) and the weighted update; returns how many voxels it updated.

        depth: (H, W) m along the optical axis of the camera ``intrinsics`` (0 or NaN: no return);
        T_world_cam: (4, 4) the camera's pose (OpenCV axes) in the live frame. warped: (V, 3) the
        voxel centres ``centres()`` moved into the live frame by the current deformation, x~ = W(x),
        or a callable mapping the (V, 3) centres to them; None: the identity (live = reference).
        weight: w > 0, the new observation's weight. voxels: (V',) flat indices (into
        ``tsdf.ravel()``) of the only voxels to update, ``warped`` then (V', 3) theirs: a tracker
        updates the band around its surface alone.
        """
        check_number("tsdf.integrate weight", weight, above=0)
        intrinsics = _check_intrinsics("tsdf.integrate intrinsics", intrinsics)
        h, w = intrinsics.height, intrinsics.width
        image = as_array("tsdf.integrate depth", depth, (h, w))
        T = _rigid("tsdf.integrate T_world_cam", T_world_cam)
        if voxels is not None:
            voxels = np.asarray(voxels)
            if voxels.ndim != 1 or voxels.dtype.kind not in "iu" or (
                    len(voxels) and not (0 <= voxels.min() and voxels.max() < self._tsdf.size)):
                raise BadInput(f"tsdf.integrate voxels: expected 1-d indices below {self._tsdf.size}")
        pts = self._warped(warped, voxels)  # (3, V) contiguous rows
        image = np.where(np.isfinite(image) & (image > 0), image, 0.0).ravel()

        # the camera-frame points R^T (p - t), one contiguous row per axis; einsum rather than a
        # (3, 3) @ (3, V) product, which a multithreaded BLAS on a busy machine can make 20x slower
        Rt = T[:3, :3].T
        count = pts.shape[1]
        cam = self._scratch[:3, :count]
        np.einsum("ij,jk->ik", Rt, pts, out=cam)
        cam -= (Rt @ T[:3, 3])[:, None]
        x, y, z = cam
        inv = self._scratch[3, :count]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            np.divide(1.0, z, out=inv)  # z <= 0 gives inf or negative: culled below with z itself
            x *= inv
            x *= intrinsics.fx
            x += intrinsics.cx + 0.5  # u + 1/2: its floor is the nearest pixel column
            y *= inv
            y *= intrinsics.fy
            y += intrinsics.cy + 0.5
            inside = (z > _MIN_DEPTH) & (x >= 0.0) & (x < w) & (y >= 0.0) & (y < h)
        idx = np.flatnonzero(inside)
        pix = y[idx].astype(np.intp)  # truncation is floor here: both are >= 0
        pix *= w
        pix += x[idx].astype(np.intp)
        measured = image[pix]
        sdf = measured - z[idx]
        tau = self.cfg.truncation
        keep = (measured > 0) & (sdf >= -tau)
        idx = idx[keep] if voxels is None else voxels[idx[keep]]
        d = np.minimum(sdf[keep] / tau, 1.0)  # >= -1 already: sdf >= -tau

        D = self._tsdf.reshape(-1)
        Om = self._weight.reshape(-1)
        old_w = Om[idx]
        D[idx] = (D[idx] * old_w + d * weight) / (old_w + weight)
        Om[idx] = np.minimum(old_w + weight, self.cfg.max_weight)
        return int(len(idx))

    def surface(self) -> tuple[np.ndarray, np.ndarray]:
        """The reference surface D = 0 by marching cubes: (P, 3) vertices in the reference frame and
        (P, 3) unit normals pointing to the observed free-space side (D > 0). Only cubes whose eight
        corners are all observed are meshed; (0, 3) arrays when there is no surface yet."""
        empty = (np.zeros((0, 3)), np.zeros((0, 3)))
        observed = self._weight > 0
        band = observed & (np.abs(self._tsdf) < 1.0)
        box = []
        for axis in range(3):
            others = tuple(a for a in range(3) if a != axis)
            hit = np.flatnonzero(band.any(axis=others))
            if len(hit) == 0:
                return empty
            # one voxel more on each side: the cubes that hold a crossing next to a band voxel
            box.append(slice(max(int(hit[0]) - 1, 0), min(int(hit[-1]) + 2, self.shape[axis])))
        sl = tuple(box)
        obs = observed[sl]
        if min(obs.shape) < 2:
            return empty
        # skimage's mask[i, j, k] enables the cube whose far corner is (i, j, k)
        cubes = obs[1:, 1:, 1:] & obs[:-1, 1:, 1:] & obs[1:, :-1, 1:] & obs[1:, 1:, :-1]
        cubes &= obs[:-1, :-1, 1:] & obs[:-1, 1:, :-1] & obs[1:, :-1, :-1] & obs[:-1, :-1, :-1]
        if not cubes.any():
            return empty
        mask = np.zeros(obs.shape, dtype=bool)
        mask[1:, 1:, 1:] = cubes
        vol = self._tsdf[sl].astype(np.float32)
        if not (vol.min() <= 0.0 <= vol.max()):
            return empty
        from skimage.measure import marching_cubes  # deferred: a heavy import that only fusion needs

        try:
            verts, faces, grad_normals, _ = marching_cubes(vol, 0.0, mask=mask)
        except RuntimeError:  # no crossing in the masked cubes
            return empty
        verts = verts.astype(np.float64)
        normals = _vertex_normals(verts, faces)
        # skimage's own normals point down the gradient: fall back to them, reversed, where a vertex
        # touches only degenerate faces
        flat = ~np.isfinite(normals).all(axis=1)
        if flat.any():
            g = -grad_normals[flat].astype(np.float64)
            normals[flat] = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        offset = self.lower + (np.array([s.start for s in sl]) + 0.5) * self.cfg.voxel
        return verts * self.cfg.voxel + offset, normals


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(P, 3) unit area-weighted face normals summed at each vertex (NaN where they cancel or all
    faces are degenerate). skimage's default (descent) winding makes them point up the gradient."""
    a = verts[faces[:, 0]]
    e1, e2 = verts[faces[:, 1]] - a, verts[faces[:, 2]] - a
    fn = np.empty_like(e1)  # e1 x e2, written out (np.cross is several times slower on short rows)
    fn[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    fn[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    fn[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    p = len(verts)
    bins = (faces[:, :, None] * 3 + np.arange(3)).ravel()  # (F, corner, axis) -> vertex * 3 + axis
    acc = np.bincount(bins, weights=np.repeat(fn[:, None, :], 3, axis=1).ravel(), minlength=3 * p)
    acc = acc.reshape(p, 3)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 1e-12, acc / norm, np.nan)


def zbuffer(
    points: np.ndarray, intrinsics: CameraIntrinsics, T_world_cam: np.ndarray, radius_px: int = 1
) -> np.ndarray:
    """(H, W) depth image (m along the optical axis, 0 where no point lands) of the cloud ``points``
    (N, 3, world) seen by the camera ``intrinsics`` at ``T_world_cam`` (4, 4, OpenCV axes).

    Every point in front of the camera is splatted with its depth z on the (2 radius_px + 1)^2 pixel
    square around the pixel nearest its image. A pixel keeps the nearest surface: the points
    splatted on it within ``_SPLAT_SLOPE`` 2 radius_px pixel widths (z_min / f) of the nearest
    depth z_min there (a surface up to ~70 degrees oblique spans less than that across a splat),
    and their depths averaged with weights exp(-e^2 / 2 s^2), e the distance (pixels) from the
    pixel's centre to the point's image and s = ``_SPLAT_SIGMA`` radius_px. Taking the nearest depth
    alone would erode the image: on an oblique surface it lifts it toward the camera by about
    radius_px pixel widths times the slope (2.5 mm at 5 mm pixels and 30 degrees); the average is
    unbiased inside the surface. radius_px = 0: each pixel keeps the nearest point landing on it.
    """
    intrinsics = _check_intrinsics("zbuffer intrinsics", intrinsics)
    points = as_array("zbuffer points", points, (None, 3), finite=True)
    T = _rigid("zbuffer T_world_cam", T_world_cam)
    check_number("zbuffer radius_px", radius_px, integer=True, at_least=0)
    h, w = intrinsics.height, intrinsics.width
    depth = np.zeros(h * w)
    R, t = T[:3, :3], T[:3, 3]
    cam = (points - t) @ R
    cam = cam[cam[:, 2] > _MIN_DEPTH]
    z = cam[:, 2]
    uf = intrinsics.fx * cam[:, 0] / z + intrinsics.cx
    vf = intrinsics.fy * cam[:, 1] / z + intrinsics.cy
    r = int(radius_px)
    near = (uf > -r - 0.5) & (uf < w - 0.5 + r) & (vf > -r - 0.5) & (vf < h - 0.5 + r)
    uf, vf, z = uf[near], vf[near], z[near]
    u, v = np.rint(uf).astype(np.intp), np.rint(vf).astype(np.intp)
    du, dv = (o.ravel() for o in np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)))
    us, vs = (u[:, None] + du).ravel(), (v[:, None] + dv).ravel()
    ok = (us >= 0) & (us < w) & (vs >= 0) & (vs < h)
    src = np.repeat(np.arange(len(z)), len(du))[ok]  # the point of each splat
    us, vs = us[ok], vs[ok]
    pix, zs = vs * w + us, z[src]
    if len(pix) == 0:
        return depth.reshape(h, w)
    nearest = np.full(h * w, np.inf)
    np.minimum.at(nearest, pix, zs)
    if r == 0:
        hit = np.isfinite(nearest)
        depth[hit] = nearest[hit]
        return depth.reshape(h, w)
    zmin = nearest[pix]
    front = zs <= zmin * (1.0 + _SPLAT_SLOPE * 2 * r / min(intrinsics.fx, intrinsics.fy))
    pix, zs, src, us, vs = pix[front], zs[front], src[front], us[front], vs[front]
    wgt = np.exp(-((uf[src] - us) ** 2 + (vf[src] - vs) ** 2) / (2 * (_SPLAT_SIGMA * r) ** 2))
    total = np.bincount(pix, weights=wgt, minlength=h * w)
    depth = np.bincount(pix, weights=wgt * zs, minlength=h * w).astype(np.float64)
    np.divide(depth, total, out=depth, where=total > 0)
    return depth.reshape(h, w)


@dataclass(frozen=True)
class DepthView:
    """A depth image ``depth`` (H, W) (m along the optical axis, 0 where nothing was seen, as
    :func:`zbuffer` makes) taken by the camera ``intrinsics`` at ``T_world_cam`` (4, 4, OpenCV axes)."""

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_cam: np.ndarray

    def __post_init__(self) -> None:
        intr = _check_intrinsics("DepthView intrinsics", self.intrinsics)
        object.__setattr__(self, "T_world_cam", _rigid("DepthView T_world_cam", self.T_world_cam))
        depth = as_array("DepthView depth", self.depth, (intr.height, intr.width))
        # no return where the depth is not a positive number (NaN, inf, 0), as integrate reads it
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0)
        depth.setflags(write=False)
        object.__setattr__(self, "depth", depth)

    @classmethod
    def of(cls, points: np.ndarray, viewpoint: np.ndarray, pixel_m: float, radius_px: int = 1) -> DepthView:
        """The view of the cloud ``points`` (N, 3) from ``viewpoint`` (3,): :func:`look_at_camera`
        at its centroid, pixels ``pixel_m`` wide there, and its :func:`zbuffer` with ``radius_px`` splats."""
        intrinsics, pose = look_at_camera(viewpoint, np.mean(points, axis=0), points, pixel_m)
        return cls(zbuffer(points, intrinsics, pose, radius_px), intrinsics, pose)

    def widened(self, pixels: int) -> DepthView:
        """The view with its seen region grown by ``pixels``: the image padded by that many pixels
        on every side (the camera's principal point moved with it), and each unseen pixel given the
        largest depth within ``pixels`` of it (a grey dilation over a (2 pixels + 1)^2 square); a
        seen pixel keeps its own depth."""
        check_number("DepthView.widened pixels", pixels, integer=True, at_least=0)
        if pixels == 0:
            return self
        p = int(pixels)
        depth = np.pad(self.depth, p)
        grown = ndimage.grey_dilation(depth, size=2 * p + 1)
        intr = self.intrinsics
        wider = CameraIntrinsics(intr.width + 2 * p, intr.height + 2 * p, intr.fx, intr.fy, intr.cx + p, intr.cy + p)
        return DepthView(np.where(depth > 0, depth, grown), wider, self.T_world_cam)

    def shows(self, points: np.ndarray, behind: float) -> np.ndarray:
        """(P,) whether each of ``points`` (P, 3, world) lies where the image saw a surface that
        does not hide it: in front of the camera, on a pixel with depth (the nearest to its image),
        and at most ``behind`` m behind that depth. A point on an empty pixel (an occluder or
        nothing there) or farther behind the seen surface is not shown."""
        check_number("DepthView.shows behind", behind, at_least=0)
        u, v, z = project(as_array("DepthView points", points, (None, 3), finite=True), self.intrinsics,
                          self.T_world_cam)
        h, w = self.depth.shape
        front = z > _MIN_DEPTH
        col = np.rint(np.where(front, u, -1.0)).astype(np.intp)
        row = np.rint(np.where(front, v, -1.0)).astype(np.intp)
        inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        seen = np.zeros(len(z))
        seen[inside] = self.depth[row[inside], col[inside]]
        return inside & (seen > 0) & (z - seen <= behind)


def look_at_camera(
    viewpoint: np.ndarray, target: np.ndarray, points: np.ndarray, pixel_m: float
) -> tuple[CameraIntrinsics, np.ndarray]:
    """A virtual pinhole camera at ``viewpoint`` (3,) looking at ``target`` (3,): (intrinsics,
    T_world_cam (4, 4), OpenCV axes, camera to world).

    The optical axis z points from the viewpoint to the target; x is z x up (world up (0, 0, 1), or
    (0, 1, 0) when z is nearly vertical), y = z x x points down. Square pixels of f = distance /
    pixel_m, so a pixel is ``pixel_m`` m wide at the target's distance; the image has odd sides with
    the target at its centre pixel ((W - 1) / 2, (H - 1) / 2), just large enough to hold every one of
    ``points`` (N, 3), all of which must lie in front of the viewpoint, plus a two-pixel border.
    """
    viewpoint = as_array("look_at_camera viewpoint", viewpoint, (3,), finite=True)
    target = as_array("look_at_camera target", target, (3,), finite=True)
    points = as_array("look_at_camera points", points, (None, 3), finite=True)
    check_number("look_at_camera pixel_m", pixel_m, above=0)
    axis = target - viewpoint
    dist = float(np.linalg.norm(axis))
    if not dist > 1e-9:
        raise BadInput("look_at_camera: viewpoint and target coincide")
    z = axis / dist
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, viewpoint
    f = dist / float(pixel_m)
    cam = (points - viewpoint) @ T[:3, :3]
    if len(cam) and not np.all(cam[:, 2] > _MIN_DEPTH):
        raise BadInput("look_at_camera: some points lie at or behind the viewpoint")
    if len(cam):
        reach = f * np.abs(cam[:, :2] / cam[:, 2:3]).max(axis=0)  # pixels from the centre on x, y
    else:
        reach = np.zeros(2)
    if not np.all(reach < _MAX_IMAGE_SIDE):
        raise BadInput(f"look_at_camera: the image would exceed {_MAX_IMAGE_SIDE} pixels a side "
                       f"(pixel_m {pixel_m} m at {dist:.3g} m)")
    half = np.ceil(reach + 0.5).astype(int) + 2
    width, height = 2 * int(half[0]) + 1, 2 * int(half[1]) + 1
    if max(width, height) > _MAX_IMAGE_SIDE:
        raise BadInput(f"look_at_camera: the image would be {width} x {height} pixels, over "
                       f"{_MAX_IMAGE_SIDE} a side (pixel_m {pixel_m} m at {dist:.3g} m)")
    intr = CameraIntrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)
    return intr, T
