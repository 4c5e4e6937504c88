"""Object masks: from a segmentation render (simulation) or colour + depth ranges (real cameras)."""

from __future__ import annotations

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import Frame


def segmentation_mask(frame: Frame, label: int) -> np.ndarray:
    """(H, W) bool: pixels whose segmentation label equals ``label``."""
    if frame.segmentation is None:
        raise BadInput("segmentation mask: the frame carries no segmentation image")
    return frame.segmentation == label


def rgb_to_hsv(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W, 3) float HSV with hue in degrees [0, 360), s and v in [0, 1]."""
    c = rgb.astype(np.float64) / 255.0
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    v = c.max(axis=-1)
    span = v - c.min(axis=-1)
    s = np.where(v > 0, span / np.where(v > 0, v, 1), 0.0)
    safe = np.where(span > 0, span, 1.0)
    h = np.select(
        [span == 0, v == r, v == g],
        [0.0, ((g - b) / safe) % 6.0, (b - r) / safe + 2.0],
        default=(r - g) / safe + 4.0,
    )
    return np.stack([h * 60.0, s, v], axis=-1)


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
    hsv = rgb_to_hsv(frame.rgb)
    h = hsv[..., 0]
    h_lo, h_hi = hue_range
    in_hue = (h >= h_lo) & (h <= h_hi) if h_lo <= h_hi else (h >= h_lo) | (h <= h_hi)
    return in_hue & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= min_value) & in_depth
