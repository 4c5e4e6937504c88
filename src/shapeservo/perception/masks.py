"""Object masks: from a segmentation render (simulation) or colour + depth ranges (real cameras)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import Frame


def segmentation_mask(frame: Frame, label: int) -> np.ndarray:
    """(H, W) bool: pixels whose segmentation label equals ``label``."""
    if frame.segmentation is None:
        raise BadInput("segmentation mask: the frame carries no segmentation image")
    return frame.segmentation == label


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) float32 HSV with hue in degrees [0, 360), s and v in [0, 1]."""
    return np.stack(hsv_channels(rgb), axis=-1)


def hsv_channels(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 RGB -> hue (degrees), saturation, value, (H, W) float32 each; float32 all
    through, about 1 ms for 256 x 256."""
    c = np.asarray(rgb, dtype=np.float32) * np.float32(1 / 255)
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    v = np.maximum(np.maximum(r, g), b)
    span = v - np.minimum(np.minimum(r, g), b)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(v > 0, span / v, np.float32(0))
        inverse = np.where(span > 0, np.float32(1) / span, np.float32(0))  # grey: hue 0
    red, green = v == r, v == g
    sector = np.where(red, ((g - b) * inverse) % 6, np.where(green, (b - r) * inverse + 2, (r - g) * inverse + 4))
    return sector * np.float32(60), s, v


def depth_range_mask(depth: np.ndarray, depth_range: tuple[float, float]) -> np.ndarray:
    """(H, W) bool: finite depth within ``depth_range`` = (lo, hi) m, 0 <= lo < hi; anything else
    (0, NaN, inf, negative, beyond the camera's range) is no return."""
    lo, hi = depth_range
    if not (0 <= lo < hi < np.inf):
        raise BadInput(f"depth mask: depth_range must satisfy 0 <= lo < hi < inf, got {depth_range}")
    return np.isfinite(depth) & (depth >= lo) & (depth <= hi)


def hsv_depth_mask(
    frame: Frame,
    hue_range: tuple[float, float],
    min_saturation: float,
    min_value: float,
    depth_range: tuple[float, float],
) -> np.ndarray:
    """(H, W) bool: colour within the hue range (degrees, wrapping when lo > hi), saturation and
    value above their floors, and depth within ``depth_range`` m (001 V-C uses 0.2-0.6 m)."""
    if frame.rgb is None:
        raise BadInput("colour mask: the frame carries no RGB image")
    in_depth = depth_range_mask(frame.depth, depth_range)
    rgb = np.asarray(frame.rgb)
    index = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
    table = colour_table(tuple(map(float, hue_range)), float(min_saturation), float(min_value))
    return table[index] & in_depth


def in_colour_range(h: np.ndarray, s: np.ndarray, v: np.ndarray, hue_range: tuple[float, float],
                    min_saturation: float, min_value: float) -> np.ndarray:
    """Whether hue (degrees) is within ``hue_range`` (wrapping when lo > hi) and saturation and
    value are at least their floors; arrays of one shape in, bool of that shape out."""
    h_lo, h_hi = hue_range
    in_hue = (h >= h_lo) & (h <= h_hi) if h_lo <= h_hi else (h >= h_lo) | (h <= h_hi)
    return in_hue & (s >= min_saturation) & (v >= min_value)


@lru_cache(maxsize=8)
def colour_table(hue_range: tuple[float, float], min_saturation: float, min_value: float) -> np.ndarray:
    """(2^24,) bool: ``in_colour_range`` of every 8-bit RGB colour, indexed by r << 16 | g << 8 | b.
    The same answer as converting each pixel, 5-10x faster per frame; built once per range (0.5 s,
    16 MB)."""
    table = np.empty(1 << 24, dtype=bool)
    gb = np.arange(1 << 16, dtype=np.uint32)
    rgb = np.empty((1 << 16, 3), dtype=np.uint8)
    rgb[:, 1], rgb[:, 2] = gb >> 8, gb & 0xFF
    for r in range(256):
        rgb[:, 0] = r
        table[r << 16:(r + 1) << 16] = in_colour_range(*hsv_channels(rgb), hue_range, min_saturation, min_value)
    table.setflags(write=False)
    return table
