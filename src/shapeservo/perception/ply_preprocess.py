"""The depth preprocessing of 003 III-B: segment the carbon-fibre ply, crop, resize, average.

003 III-B: pixels deeper than a threshold are set to zero, a hue range on the HSV image separates the
ply from the background and the human co-worker (the online phase), the depth image is cropped and
rescaled to 128 x 128, and online "the last three depth images are averaged" to reduce the noise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.sparse as sparse

from shapeservo import config
from shapeservo.errors import BadInput, ConfigError
from shapeservo.perception.masks import depth_range_mask, hsv_depth_mask
from shapeservo.types import Frame, check_number, check_numbers


@dataclass(frozen=True)
class PlyPreprocessConfig:
    """depth_max: m, deeper pixels are no return (003 III-B's depth threshold); 0 or NaN depth is no
    return too. hue_range: (lo, hi) degrees in [0, 360], wrapping through 0 when lo > hi, with
    saturation >= ``min_saturation`` and value >= ``min_value`` (both in [0, 1]); None segments by
    depth alone. crop: (top, bottom, left, right) fractions of the image height / width, top < bottom,
    left < right. size: the side of the square output image in pixels (003 III-B: 128). average: how
    many consecutive frames the online average takes (003 III-B: three)."""

    depth_max: float = 1.2
    hue_range: tuple[float, float] | None = (200.0, 260.0)
    min_saturation: float = 0.2
    min_value: float = 0.03
    crop: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)
    size: int = 128
    average: int = 3

    def __post_init__(self) -> None:
        check_number("ply_preprocess.depth_max", self.depth_max, above=0)
        if self.hue_range is not None:
            hue = check_numbers("ply_preprocess.hue_range", self.hue_range, 2)
            for i, h in enumerate(hue):
                check_number(f"ply_preprocess.hue_range[{i}]", h, at_least=0, at_most=360)
            object.__setattr__(self, "hue_range", hue)
        check_number("ply_preprocess.min_saturation", self.min_saturation, at_least=0, at_most=1)
        check_number("ply_preprocess.min_value", self.min_value, at_least=0, at_most=1)
        crop = check_numbers("ply_preprocess.crop", self.crop, 4)
        for i, c in enumerate(crop):
            check_number(f"ply_preprocess.crop[{i}]", c, at_least=0, at_most=1)
        top, bottom, left, right = crop
        if not (top < bottom and left < right):
            raise BadInput(f"ply_preprocess.crop = (top, bottom, left, right) needs top < bottom and left < right, "
                           f"got {crop}")
        check_number("ply_preprocess.size", self.size, integer=True, at_least=1)
        check_number("ply_preprocess.average", self.average, integer=True, at_least=1)
        # plain Python numbers, so to_dict() is JSON as it stands
        for name in ("depth_max", "min_saturation", "min_value"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "crop", crop)
        object.__setattr__(self, "size", int(self.size))
        object.__setattr__(self, "average", int(self.average))

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain JSON types (tuples as lists), for a dataset's or checkpoint's metadata."""
        return config.to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PlyPreprocessConfig:
        """The config ``to_dict`` wrote, every key there (:func:`~shapeservo.config.from_saved`);
        BadInput for a missing, unknown or ill-typed key."""
        if not isinstance(data, Mapping) or not all(isinstance(k, str) for k in data):
            raise BadInput(f"ply_preprocess config must be a mapping with str keys, got {data!r}")
        try:
            return config.from_saved(cls, data, path="ply_preprocess")
        except ConfigError as exc:
            raise BadInput(str(exc)) from exc


def _check_frame(frame: Any) -> Frame:
    if not isinstance(frame, Frame):
        raise BadInput(f"ply preprocessing needs a Frame, got {type(frame).__name__}")
    return frame


def ply_mask(frame: Frame, cfg: PlyPreprocessConfig) -> np.ndarray:
    """(H, W) bool: the ply's pixels, depth in (0, depth_max] and, with a hue range, the colour in it
    (003 III-B). May be all False; ``preprocess`` refuses that."""
    frame = _check_frame(frame)
    if cfg.hue_range is None:
        in_range = depth_range_mask(frame.depth, (0.0, cfg.depth_max))
    else:
        if frame.rgb is None:
            raise BadInput(f"ply mask: hue_range {cfg.hue_range} is configured but the frame carries no RGB image "
                           "(set hue_range=None to segment by depth alone)")
        in_range = hsv_depth_mask(frame, cfg.hue_range, cfg.min_saturation, cfg.min_value, (0.0, cfg.depth_max))
    return in_range & (frame.depth > 0)  # depth 0 is no return, not a ply pixel at the camera


def crop_box(height: int, width: int, cfg: PlyPreprocessConfig) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1): rows r0:r1 and columns c0:c1 of a ``height`` x ``width`` image that ``cfg.crop``
    selects, each fraction rounded to the nearest pixel edge, at least one pixel each way."""
    check_number("crop_box height", height, integer=True, at_least=1)
    check_number("crop_box width", width, integer=True, at_least=1)
    top, bottom, left, right = cfg.crop

    def edges(lo: float, hi: float, n: int) -> tuple[int, int]:
        start = min(round(lo * n), n - 1)
        return start, max(round(hi * n), start + 1)

    return (*edges(top, bottom, int(height)), *edges(left, right, int(width)))


@lru_cache(maxsize=64)
def _axis_weights(n: int, size: int) -> sparse.csr_array:
    """(size, n) rows summing to 1 that resample a line of ``n`` pixels to ``size``: the area each
    output pixel covers (a box filter, anti-aliased) when shrinking, linear interpolation between the
    pixel centres (clamped at the ends) when enlarging, as OpenCV's INTER_AREA does."""
    if n >= size:
        edges = np.arange(size + 1) * n / size
        j = np.arange(n)
        overlap = np.minimum(j + 1, edges[1:, None]) - np.maximum(j, edges[:-1, None])
        weights = np.clip(overlap, 0.0, None) * (size / n)
    else:
        x = np.clip((np.arange(size) + 0.5) * n / size - 0.5, 0.0, n - 1)  # output centres in input pixels
        j0 = np.floor(x).astype(int)
        frac = x - j0
        weights = np.zeros((size, n))
        rows = np.arange(size)
        weights[rows, j0] = 1.0 - frac
        weights[rows, np.minimum(j0 + 1, n - 1)] += frac
    return sparse.csr_array(weights)


def crop_resize(image: np.ndarray, box: tuple[int, int, int, int], size: int) -> np.ndarray:
    """(H, W) float -> (size, size) float32: rows r0:r1, columns c0:c1 of ``image`` (box = (r0, r1, c0,
    c1)) resampled separably, per axis by area averaging when the crop is larger than ``size``
    (anti-aliased, each output pixel the mean of the input area it covers) and by linear
    interpolation when smaller (see ``_axis_weights``). Deterministic; under 1 ms for 480 x 640 to 128."""
    if not isinstance(image, np.ndarray) or image.ndim != 2 or not np.issubdtype(image.dtype, np.floating):
        got = f"{image.shape} {image.dtype}" if isinstance(image, np.ndarray) else type(image).__name__
        raise BadInput(f"crop_resize: image must be an (H, W) float array, got {got}")
    check_number("crop_resize size", size, integer=True, at_least=1)
    if not (isinstance(box, tuple | list) and len(box) == 4):
        raise BadInput(f"crop_resize: box must be (r0, r1, c0, c1), got {box!r}")
    for i, b in enumerate(box):
        check_number(f"crop_resize box[{i}]", b, integer=True)
    r0, r1, c0, c1 = (int(b) for b in box)
    h, w = image.shape
    if not (0 <= r0 < r1 <= h and 0 <= c0 < c1 <= w):
        raise BadInput(f"crop_resize: box {tuple(box)} must satisfy 0 <= r0 < r1 <= {h} and 0 <= c0 < c1 <= {w}")
    crop = image[r0:r1, c0:c1]
    rows = _axis_weights(r1 - r0, int(size)) @ crop  # (size, c1 - c0)
    out = (_axis_weights(c1 - c0, int(size)) @ rows.T).T  # (size, size)
    if not np.all(np.isfinite(out)):
        raise BadInput(f"crop_resize: image has non-finite values inside the box {tuple(box)}")
    return np.ascontiguousarray(out, dtype=np.float32)


def preprocess(frame: Frame, cfg: PlyPreprocessConfig) -> np.ndarray:
    """(size, size) float32: the frame's depth (m) on the ply mask, 0 elsewhere, cropped and resized
    (003 III-B). BadInput when no ply pixel lies inside the crop."""
    mask = ply_mask(frame, cfg)
    r0, r1, c0, c1 = box = crop_box(*mask.shape, cfg)
    if not mask[r0:r1, c0:c1].any():
        raise BadInput(f"ply preprocessing: the mask has no ply pixel inside the crop box {box} (depth in "
                       f"(0, {cfg.depth_max}] m, hue in {cfg.hue_range})")
    return crop_resize(np.where(mask, frame.depth, 0.0), box, cfg.size)


def average_images(images: Sequence[np.ndarray]) -> np.ndarray:
    """K images of one shape (S, S) -> (S, S) float32, their pixel-wise mean."""
    arrays = [np.asarray(im) for im in images]
    if not arrays:
        raise BadInput("average_images: needs at least one image")
    shape = arrays[0].shape
    for k, a in enumerate(arrays):
        if a.ndim != 2 or a.shape != shape or not np.issubdtype(a.dtype, np.floating):
            raise BadInput(f"average_images: image {k} is {a.shape} {a.dtype}, expected a {shape} float image")
    return np.mean(arrays, axis=0, dtype=np.float64).astype(np.float32)


class PlyPreprocessor:
    """Frame -> (size, size) float32, the online input of 003's CNNs: the mean of the preprocessed
    ``frame`` and the first ``average - 1`` of ``frame.history``, which the camera fills with the
    previous frames of its 30 Hz stream, newest first (003 III-B: "the last three depth images are
    averaged"); with fewer earlier frames it averages what there is."""

    def __init__(self, cfg: PlyPreprocessConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else PlyPreprocessConfig()

    def single(self, frame: Frame) -> np.ndarray:
        """(size, size) float32: ``frame`` alone, unaveraged (the dataset's images)."""
        return preprocess(frame, self.cfg)

    def __call__(self, frame: Frame) -> np.ndarray:
        """(size, size) float32: the average over ``frame`` and its latest ``average - 1`` earlier frames."""
        frame = _check_frame(frame)
        frames = (frame, *frame.history[: self.cfg.average - 1])
        for k, view in enumerate(frames[1:]):
            if view.depth.shape != frame.depth.shape:
                raise BadInput(f"ply preprocessor: view {k} is {view.depth.shape}, the frame {frame.depth.shape}; "
                               "the history must hold earlier frames of the same camera")
        return average_images([preprocess(f, self.cfg) for f in frames])
