"""Hypothesis strategies of bad input for the stage fuzz harness (tests/test_fuzz.py).

Each strategy draws its structure (kind, sizes, special values) from hypothesis and the bulk of
its numbers from a NumPy generator seeded by hypothesis, so examples stay fast and reproducible.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shapeservo.types import OBJECT_LABEL

NAN, INF = float("nan"), float("inf")
SPECIAL_FLOATS = (NAN, INF, -INF, 0.0, -0.0, 5e-324, -1e-300, 1e300, -1e300, 1.7976931348623157e308, -1.7e308)
# no return, negative, sub-range, the range's edges and just beyond, far beyond any camera
SPECIAL_DEPTHS = (NAN, INF, -INF, 0.0, -0.5, -1e30, 5e-324, 1e-3, 0.2, 3.0, 3.0000001, 1e6, 1e7, 1e30, 1e300)
SCALES = (1e-300, 1e-12, 1e-3, 1.0, 1e3, 1e6, 1e7, 1e12, 1e100, 1e200, 1e300)
WRONG_TYPES: tuple[Any, ...] = ("abc", None, [[1.0, 2.0], [3.0]], {"a": 1}, np.array(["x", "y"]),
                                np.array([1 + 2j, 3j]), [None, 1.0], object())
ROPE_COLOUR = (200, 60, 20)  # hue 11 deg, saturation 0.9, value 0.78: inside the default HSV mask
seeds = st.integers(0, 2**32 - 1)


def _wrong_shapes(shape: tuple[int, ...]) -> list[tuple[int, ...]]:
    out = [(), (0,), (*shape, 2)]
    if shape:
        out += [(shape[0] + 1, *shape[1:]), shape[1:] or (2, 2)]
    return [s for s in out if s != shape]


@st.composite
def float_arrays(draw: st.DrawFn, shape: tuple[int, ...], scale: float = 0.01) -> Any:
    """Mostly a float array of ``shape`` (N(0, scale), zeros, any power of ten, with NaN, inf and
    overflow-sized entries, ints, bools); sometimes the wrong shape or not an array of numbers."""
    kind = draw(st.sampled_from(["normal"] * 4 + ["zeros", "scaled", "special", "hypothesis", "int", "bool",
                                                  "wrong shape", "wrong type"]))
    rng = np.random.default_rng(draw(seeds))
    size = int(np.prod(shape))
    if kind == "normal":
        return rng.normal(0.0, scale, shape)
    if kind == "zeros":
        return np.zeros(shape)
    if kind == "scaled":
        return rng.normal(size=shape) * draw(st.sampled_from(SCALES))
    if kind == "special" and size:
        a = rng.normal(0.0, scale, shape)
        flat = a.reshape(-1)
        k = draw(st.integers(1, size))
        flat[rng.choice(size, k, replace=False)] = rng.choice(SPECIAL_FLOATS, k)
        return a
    if kind == "hypothesis" and size <= 64:
        return draw(arrays(np.float64, shape, elements=st.floats(width=64)))
    if kind == "int":
        return rng.integers(-5, 5, size=shape)
    if kind == "bool":
        return rng.random(shape) < 0.5
    if kind == "wrong shape":
        return rng.normal(0.0, scale, draw(st.sampled_from(_wrong_shapes(shape))))
    return draw(st.sampled_from(WRONG_TYPES))


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _sim_camera() -> np.ndarray:
    """The rope-reshape camera: at (0, -1.15, 0.72) looking at (0, 0, 0.55), OpenCV axes."""
    position, lookat = np.array([0.0, -1.15, 0.72]), np.array([0.0, 0.0, 0.55])
    z = (lookat - position) / np.linalg.norm(lookat - position)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = position
    return T


def pick(draw: st.DrawFn, hostile: bool, good: list[Any], bad: list[Any]) -> Any:
    """One of ``good``, or, in a hostile example, one of ``good + bad``: half the examples stay
    plausible enough to reach the deep code, the other half try everything."""
    return draw(st.sampled_from(good + bad if hostile else good))


@st.composite
def poses(draw: st.DrawFn, hostile: bool = True) -> np.ndarray:
    """T_world_cam: (4, 4) rigid, or with a translation past any workspace, a rotation scaled by
    1e200, a collapsed rotation, or non-finite entries."""
    kind = pick(draw, hostile, ["identity", "sim", "rigid"], ["far", "scaled", "collapsed", "nan"])
    rng = np.random.default_rng(draw(seeds))
    T = np.eye(4)
    if kind == "sim":
        T = _sim_camera()
    elif kind == "rigid":
        T[:3, :3], T[:3, 3] = _rotation(rng), rng.normal(0.0, 1.0, 3)
    elif kind == "far":
        T[:3, 3] = rng.choice([-1.0, 1.0], 3) * draw(st.sampled_from([1e5, 1e6, 1e7, 1e300]))
    elif kind == "scaled":
        T[:3, :3] = _rotation(rng) * draw(st.sampled_from([1e-300, 1e200, 1e300]))
    elif kind == "collapsed":
        T[:3, :3] = 0.0
    elif kind == "nan":
        T[rng.integers(0, 4), rng.integers(0, 4)] = draw(st.sampled_from([NAN, INF]))
    return T


@st.composite
def depth_images(draw: st.DrawFn, h: int, w: int, hostile: bool) -> np.ndarray:
    """(h, w) depth: a plane or a tilted plane with a few small holes; hostile: also noise or one
    value throughout, and rectangles and sprinkled pixels of NaN, inf, zero, negative and huge depths."""
    rng = np.random.default_rng(draw(seeds))
    kind = pick(draw, hostile, ["plane", "tilted"], ["noise", "constant"])
    if kind == "plane":
        depth = np.full((h, w), draw(st.floats(0.25, 2.9)))
    elif kind == "tilted":
        v, u = np.mgrid[0:h, 0:w]
        depth = draw(st.floats(0.3, 2.0)) + draw(st.floats(-0.02, 0.02)) * u + draw(st.floats(-0.02, 0.02)) * v
    elif kind == "noise":
        lo = draw(st.floats(-1.0, 4.0))
        depth = rng.uniform(lo, lo + draw(st.floats(1e-6, 5.0)), (h, w))
    else:
        depth = np.full((h, w), draw(st.sampled_from(SPECIAL_DEPTHS)))
    size = (h // 2 + 2, w // 2 + 2) if hostile else (3, 3)
    for _ in range(draw(st.integers(0, 3))):
        r0, c0 = rng.integers(0, h), rng.integers(0, w)
        rows, cols = slice(r0, r0 + rng.integers(1, size[0])), slice(c0, c0 + rng.integers(1, size[1]))
        depth[rows, cols] = draw(st.sampled_from(SPECIAL_DEPTHS))
    if hostile and draw(st.booleans()):
        hit = rng.random((h, w)) < draw(st.sampled_from([0.01, 0.1, 0.5]))
        depth[hit] = rng.choice(SPECIAL_DEPTHS, int(hit.sum()))
    return depth


@st.composite
def object_masks(draw: st.DrawFn, h: int, w: int, hostile: bool) -> np.ndarray:
    """(h, w) bool: full, a rectangle or a band; hostile: also random pixels, one pixel or none."""
    rng = np.random.default_rng(draw(seeds))
    kind = pick(draw, hostile, ["full", "rect", "band"], ["random", "single", "empty"])
    mask = np.zeros((h, w), bool)
    if kind == "single":
        mask[rng.integers(0, h), rng.integers(0, w)] = True
    elif kind == "full":
        mask[:] = True
    elif kind == "rect":
        r0, c0 = rng.integers(0, h // 2 + 1), rng.integers(0, w // 2 + 1)
        mask[r0:r0 + rng.integers(h // 4 + 1, h + 1), c0:c0 + rng.integers(w // 4 + 1, w + 1)] = True
    elif kind == "band":
        mask[max(0, h // 2 - 3):h // 2 + 3] = True
    elif kind == "random":
        mask = rng.random((h, w)) < draw(st.floats(0.0, 1.0))
    return mask


@st.composite
def frame_inputs(draw: st.DrawFn) -> dict[str, Any]:
    """Keyword arguments of CameraIntrinsics.from_fovy (``size``, ``fovy``) and of Frame (depth,
    T_world_cam, stamp, rgb, segmentation): an object mask labelled OBJECT_LABEL and coloured
    like the rope; hostile: other labels and colours, missing images, tiny images, extreme fields
    of view, wrong shapes and types."""
    hostile = draw(st.booleans())
    w, h = draw(st.tuples(st.integers(16, 64), st.integers(12, 48)))
    if hostile and draw(st.integers(0, 9)) == 0:
        w, h = draw(st.sampled_from([(1, 1), (3, 2)]))
    rng = np.random.default_rng(draw(seeds))
    mask = draw(object_masks(h, w, hostile))
    seg_kind = pick(draw, hostile, ["labels"], ["other labels", "none"])
    seg: Any = None
    if seg_kind != "none":
        seg = np.where(mask, OBJECT_LABEL, rng.choice([0, 2], (h, w))).astype(np.int32)
        if seg_kind == "other labels":
            seg[rng.random((h, w)) < 0.3] = rng.choice([-1, 3, 2**31 - 1, -(2**31)])
    rgb_kind = pick(draw, hostile, ["rope"], ["random", "constant", "none"])
    rgb: Any = None
    if rgb_kind != "none":
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        if rgb_kind == "constant":
            rgb[:] = rng.integers(0, 256, 3)
        elif rgb_kind == "rope":
            rgb[mask] = ROPE_COLOUR
    depth: Any = draw(depth_images(h, w, hostile))
    wrong = pick(draw, hostile, [None] * 4, ["depth shape", "rgb shape", "segmentation shape", "depth type"])
    if wrong == "depth shape":
        depth = np.ones((h + 1, w))
    elif wrong == "rgb shape":
        rgb = np.zeros((h, w, 4), np.uint8)
    elif wrong == "segmentation shape":
        seg = np.ones((w, h) if w != h else (h + 1, w), np.int32)
    elif wrong == "depth type":
        depth = draw(st.sampled_from(WRONG_TYPES))
    fovy = pick(draw, hostile, [45.0, 60.0], [1e-3, 179.9, 180.0, 0.0, -10.0])
    return {"size": (w, h), "fovy": fovy, "depth": depth, "T_world_cam": draw(poses(hostile)),
            "stamp": draw(st.floats(0.0, 1e3)), "rgb": rgb, "segmentation": seg}


def rope_surface(rng: np.random.Generator, n: int = 300, per_point: int = 8) -> np.ndarray:
    """(n * per_point, 3) points around a hanging rope's centre line 0.8 m in front of the origin,
    with a random sag, wiggle, radius and noise, sometimes with an occluded gap."""
    x = np.linspace(-0.3, 0.3, n)
    sag, wiggle = rng.uniform(0.0, 0.3), rng.uniform(0.0, 0.05)
    centre = np.stack([x, wiggle * np.sin(rng.uniform(3, 15) * x), 0.8 - sag * (1 - (x / 0.3) ** 2)], axis=1)
    pts = centre[:, None] + rng.uniform(0.002, 0.01) * rng.normal(size=(n, per_point, 3))
    pts = pts.reshape(-1, 3)
    if rng.random() < 0.3:
        pts = pts[np.abs(pts[:, 0] - rng.uniform(-0.3, 0.3)) > rng.uniform(0.005, 0.05)]
    return pts


@st.composite
def cloud_points(draw: st.DrawFn) -> Any:
    """What a PointCloud is built from: a rope surface (plain or duplicated), collinear or
    coplanar points, a blob; hostile: 0-3 points, one point repeated, a rope scaled by powers of
    ten, separate clumps, non-finite coordinates, the wrong shape or not numbers."""
    rng = np.random.default_rng(draw(seeds))
    kind = pick(draw, draw(st.booleans()), ["rope", "duplicated", "collinear", "coplanar", "blob"],
                ["few", "identical", "scaled", "clumps", "non-finite", "wrong"])
    if kind == "few":
        return rng.normal(0.0, 0.1, (draw(st.integers(0, 3)), 3))
    if kind == "identical":
        return np.tile(rng.normal(0.0, 1.0, (1, 3)), (draw(st.integers(4, 3000)), 1))
    if kind == "rope":
        return rope_surface(rng, draw(st.integers(20, 400)), draw(st.integers(1, 10)))
    if kind == "duplicated":
        return np.repeat(rope_surface(rng, 200, 5), draw(st.integers(2, 4)), axis=0)
    if kind == "scaled":
        return rope_surface(rng, 100, 5) * draw(st.sampled_from(SCALES))
    n = draw(st.integers(4, 3000))
    if kind == "collinear":
        return rng.normal(size=3) + np.outer(rng.uniform(0, draw(st.sampled_from([1e-6, 0.01, 1.0, 100.0])), n),
                                             rng.normal(size=3))
    if kind == "coplanar":
        a, b = _rotation(rng)[:, :2].T
        uv = rng.uniform(-1, 1, (n, 2)) * draw(st.sampled_from([1e-4, 0.05, 1.0]))
        return uv[:, :1] * a + uv[:, 1:] * b + [0.0, 0.0, 0.8]
    if kind == "blob":
        return rng.normal(0.0, draw(st.sampled_from([1e-9, 1e-3, 0.05, 1.0])), (n, 3))
    if kind == "clumps":
        count = draw(st.integers(2, 200))
        return (rng.uniform(-1, 1, (count, 1, 3)) * draw(st.sampled_from([0.05, 1.0, 10.0]))
                + rng.uniform(0, 0.03, (count, 20, 3))).reshape(-1, 3)
    if kind == "non-finite":
        pts = rope_surface(rng, 50, 4)
        pts[rng.integers(0, len(pts)), rng.integers(0, 3)] = draw(st.sampled_from([NAN, INF, -INF]))
        return pts
    return draw(st.sampled_from([np.zeros((5, 2)), np.zeros((4, 3, 1)), np.zeros(3), *WRONG_TYPES]))
