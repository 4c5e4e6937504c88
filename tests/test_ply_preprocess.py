"""003 III-B's ply depth preprocessing on synthetic frames with known answers: mask, crop, resize, average."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shapeservo.errors import BadInput
from shapeservo.perception.ply_preprocess import (
    PlyPreprocessConfig,
    PlyPreprocessor,
    average_images,
    crop_box,
    crop_resize,
    ply_mask,
    preprocess,
)
from shapeservo.types import CameraIntrinsics, Frame

BLUE, RED = (0, 0, 255), (255, 0, 0)  # hue 240 (inside the default 200-260) and hue 0
H, W = 48, 64
RECT = (slice(12, 30), slice(20, 44))  # the ply: rows 12:30, columns 20:44


def ply_frame(depth: float = 0.8, history: tuple[Frame, ...] = (), size: tuple[int, int] = (H, W),
              rect: tuple[slice, slice] = RECT, far: float = 2.0) -> Frame:
    """A blue rectangle at ``depth`` m; red background at 0.9 m on the left half (inside depth_max, wrong
    hue), blue background at ``far`` m on the right half (right hue, beyond depth_max)."""
    h, w = size
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : w // 2] = RED
    rgb[:, w // 2:] = BLUE
    z = np.full((h, w), far)
    z[:, : w // 2] = 0.9
    rgb[rect] = BLUE
    z[rect] = depth
    return Frame(depth=z, intrinsics=CameraIntrinsics.from_fovy(w, h, 60.0), T_world_cam=np.eye(4), rgb=rgb,
                 history=history)


def rect_mask(size: tuple[int, int] = (H, W), rect: tuple[slice, slice] = RECT) -> np.ndarray:
    mask = np.zeros(size, bool)
    mask[rect] = True
    return mask


def edit(frame: Frame, depth: dict | None = None, rgb: dict | None = None) -> Frame:
    """``frame`` with pixels {(r, c): value} of depth / rgb replaced."""
    z, colour = np.array(frame.depth), np.array(frame.rgb)
    for px, v in (depth or {}).items():
        z[px] = v
    for px, v in (rgb or {}).items():
        colour[px] = v
    return Frame(depth=z, intrinsics=frame.intrinsics, T_world_cam=frame.T_world_cam, rgb=colour)


# --- the mask ---------------------------------------------------------------------------------------------


def test_mask_is_exactly_the_rectangle():
    np.testing.assert_array_equal(ply_mask(ply_frame(), PlyPreprocessConfig()), rect_mask())


def test_mask_drops_far_no_return_dark_and_grey_pixels():
    frame = edit(ply_frame(), depth={(12, 20): 1.3, (13, 21): np.nan, (14, 22): 0.0, (15, 23): -0.5},
                 rgb={(16, 24): (0, 0, 5), (17, 25): (230, 230, 255)})  # value 0.02 < 0.03, saturation 0.1 < 0.2
    expected = rect_mask()
    for px in ((12, 20), (13, 21), (14, 22), (15, 23), (16, 24), (17, 25)):
        expected[px] = False
    np.testing.assert_array_equal(ply_mask(frame, PlyPreprocessConfig()), expected)
    cfg = PlyPreprocessConfig(depth_max=1.3)  # depth_max itself is in
    assert ply_mask(frame, cfg)[12, 20]


def test_mask_hue_range_wraps_through_zero():
    # hue 340-20 takes the red pixels: the rectangle no more, the near red background instead
    mask = ply_mask(ply_frame(), PlyPreprocessConfig(hue_range=(340.0, 20.0)))
    expected = np.zeros((H, W), bool)
    expected[:, : W // 2] = True
    expected[RECT] = False
    np.testing.assert_array_equal(mask, expected)


def test_depth_alone_without_hue_range_needs_no_rgb():
    frame = ply_frame()
    depth_only = Frame(depth=frame.depth, intrinsics=frame.intrinsics, T_world_cam=frame.T_world_cam)
    expected = rect_mask()
    expected[:, : W // 2] = True  # the red background at 0.9 m is a return within 1.2 m
    np.testing.assert_array_equal(ply_mask(depth_only, PlyPreprocessConfig(hue_range=None)), expected)
    with pytest.raises(BadInput, match="hue_range .* no RGB image"):
        ply_mask(depth_only, PlyPreprocessConfig())


# --- crop and resize --------------------------------------------------------------------------------------


def test_crop_box_rounds_fractions_to_pixel_edges():
    cfg = PlyPreprocessConfig(crop=(0.1, 0.9, 0.2, 0.84))
    assert crop_box(80, 100, cfg) == (8, 72, 20, 84)
    assert crop_box(80, 100, PlyPreprocessConfig()) == (0, 80, 0, 100)
    # a sliver narrower than a pixel still keeps one, inside the image
    assert crop_box(10, 10, PlyPreprocessConfig(crop=(0.99, 1.0, 0.0, 0.01))) == (9, 10, 0, 1)


def test_resize_by_four_is_the_block_mean(rng):
    image = rng.uniform(0.0, 3.0, size=(512, 512))
    image[64:192, 100:300] = 0.8  # rows on block edges, columns 100 and 300 on block edges too
    out = crop_resize(image, (0, 512, 0, 512), 128)
    assert out.shape == (128, 128) and out.dtype == np.float32
    np.testing.assert_allclose(out, image.reshape(128, 4, 128, 4).mean(axis=(1, 3)), rtol=1e-6)
    np.testing.assert_allclose(out[16:48, 25:75], 0.8, rtol=1e-6)


def test_preprocess_crops_then_averages_blocks():
    # crop rows 8:72, columns 20:84 of an 80 x 100 image: 64 x 64 -> 16 x 16, 4 x 4 blocks
    rect = (slice(20, 42), slice(28, 60))  # rows 12:34 and columns 8:40 of the crop
    frame = ply_frame(0.8, size=(80, 100), rect=rect)
    cfg = PlyPreprocessConfig(crop=(0.1, 0.9, 0.2, 0.84), size=16)
    out = preprocess(frame, cfg)
    assert out.shape == (16, 16) and out.dtype == np.float32
    np.testing.assert_allclose(out[3:8, 2:10], 0.8, rtol=1e-6)  # blocks inside the ply
    np.testing.assert_allclose(out[8, 2:10], 0.4, rtol=1e-6)  # rows 32:36 of the crop: half ply
    out[3:9, 2:10] = 0.0
    np.testing.assert_array_equal(out, 0.0)  # masked background (red and far blue) is 0


def test_area_resize_keeps_the_mean_and_suppresses_aliasing():
    # 240 x 320 -> 128: 1.875 and 2.5 input pixels per output pixel
    checker = (np.indices((240, 320)).sum(axis=0) % 2).astype(float)
    out = crop_resize(checker, (0, 240, 0, 320), 128)
    assert abs(out.mean() - 0.5) < 1e-6  # every input pixel weighs the same
    assert 0.45 < out.min() <= out.max() < 0.55  # a point sample would give 0s and 1s
    np.testing.assert_allclose(crop_resize(np.full((240, 320), 0.7), (0, 240, 0, 320), 128), 0.7, rtol=1e-6)


def test_small_crop_is_interpolated_linearly():
    image = np.zeros((6, 6))
    image[2:4, 3:5] = [[0.0, 1.0], [2.0, 3.0]]
    out = crop_resize(image, (2, 4, 3, 5), 4)
    # output centres at 0, 0.25, 0.75, 1 input pixels (clamped at the ends), both axes
    t = np.array([0.0, 0.25, 0.75, 1.0])
    np.testing.assert_allclose(out, 2.0 * t[:, None] + t[None, :], atol=1e-7)
    # one pixel fills the whole output
    np.testing.assert_allclose(crop_resize(image, (3, 4, 4, 5), 5), 3.0)


def test_mixed_crop_shrinks_one_axis_and_enlarges_the_other():
    ramp = np.tile(np.arange(8.0), (20, 1))  # (20, 8): constant down the rows, a ramp across the columns
    out = crop_resize(ramp, (0, 20, 0, 8), 10)
    np.testing.assert_allclose(out, np.tile(np.clip((np.arange(10) + 0.5) * 0.8 - 0.5, 0, 7), (10, 1)),
                               atol=1e-6)


# --- averaging --------------------------------------------------------------------------------------------


def test_average_images_is_the_mean():
    out = average_images([np.full((4, 4), 1.0), np.full((4, 4), 2.0, np.float32), np.full((4, 4), 3.0)])
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, 2.0)


def ply_values(image: np.ndarray, cfg: PlyPreprocessConfig) -> tuple[float, float]:
    """(value over the rectangle's fully covered pixels, largest value elsewhere) of a preprocessed image."""
    s = cfg.size
    inner = image[s * 12 // H + 1: s * 30 // H - 1, s * 20 // W + 1: s * 44 // W - 1]
    assert np.ptp(inner) < 1e-6
    outside = np.array(image)
    outside[s * 12 // H - 1: s * 30 // H + 1, s * 20 // W - 1: s * 44 // W + 1] = 0.0
    return float(inner[0, 0]), float(np.abs(outside).max())


def test_preprocessor_averages_the_last_three_frames():
    cfg = PlyPreprocessConfig(depth_max=5.0, size=32)
    frame = ply_frame(1.0, far=6.0, history=(ply_frame(2.0, far=6.0), ply_frame(3.0, far=6.0)))
    assert ply_values(PlyPreprocessor(cfg)(frame), cfg) == pytest.approx((2.0, 0.0))
    assert ply_values(PlyPreprocessor(cfg).single(frame), cfg)[0] == pytest.approx(1.0)


def test_preprocessor_takes_the_newest_earlier_frames_and_what_there_is():
    cfg = PlyPreprocessConfig(size=32)
    one_view = ply_frame(0.5, history=(ply_frame(1.0),))
    image = PlyPreprocessor(cfg)(one_view)  # average = 3 with one view: two frames
    assert image.shape == (32, 32) and image.dtype == np.float32
    assert ply_values(image, cfg) == pytest.approx((0.75, 0.0))
    newest_first = ply_frame(0.5, history=(ply_frame(1.0), ply_frame(0.3)))
    assert ply_values(PlyPreprocessor(PlyPreprocessConfig(size=32, average=2))(newest_first), cfg)[0] == \
        pytest.approx(0.75)
    assert ply_values(PlyPreprocessor(PlyPreprocessConfig(size=32, average=1))(newest_first), cfg)[0] == \
        pytest.approx(0.5)


# --- config -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cfg", [
    PlyPreprocessConfig(),
    PlyPreprocessConfig(depth_max=0.9, hue_range=(340, 20), min_saturation=0.5, min_value=0.1,
                        crop=(0.1, 0.9, 0.25, 0.75), size=64, average=1),
    PlyPreprocessConfig(hue_range=None, crop=[0, 0.5, 0.5, 1]),
])
def test_config_round_trips_through_json(cfg):
    data = json.loads(json.dumps(cfg.to_dict()))
    assert data == cfg.to_dict()
    assert PlyPreprocessConfig.from_dict(data) == cfg


def test_config_from_dict_refuses_unknown_missing_and_wrong_keys():
    full = PlyPreprocessConfig().to_dict()
    with pytest.raises(BadInput, match=r"missing field\(s\) \['ply_preprocess.size'\]"):
        PlyPreprocessConfig.from_dict({k: v for k, v in full.items() if k != "size"})
    with pytest.raises(BadInput, match="missing"):
        PlyPreprocessConfig.from_dict({})
    with pytest.raises(BadInput, match="unknown field.*'depth_mx'"):
        PlyPreprocessConfig.from_dict({"depth_mx": 1.0})
    with pytest.raises(BadInput, match="size"):
        PlyPreprocessConfig.from_dict({**full, "size": 12.5})
    with pytest.raises(BadInput, match="crop"):
        PlyPreprocessConfig.from_dict({**full, "crop": [0, 1, 0]})
    with pytest.raises(BadInput, match="mapping"):
        PlyPreprocessConfig.from_dict([("size", 64)])


@pytest.mark.parametrize("kwargs, match", [
    ({"depth_max": 0.0}, "depth_max"),
    ({"depth_max": float("nan")}, "depth_max"),
    ({"hue_range": (200.0, 400.0)}, r"hue_range\[1\]"),
    ({"hue_range": (200.0,)}, "hue_range"),
    ({"hue_range": "blue"}, "hue_range"),
    ({"min_saturation": 1.5}, "min_saturation"),
    ({"min_value": -0.1}, "min_value"),
    ({"crop": (0.5, 0.5, 0.0, 1.0)}, "top < bottom"),
    ({"crop": (0.0, 1.0, 0.8, 0.2)}, "left < right"),
    ({"crop": (0.0, 1.5, 0.0, 1.0)}, r"crop\[1\]"),
    ({"size": 0}, "size"),
    ({"size": 64.0}, "size"),
    ({"average": 0}, "average"),
    ({"average": True}, "average"),
])
def test_bad_config_values_are_refused(kwargs, match):
    with pytest.raises(BadInput, match=match):
        PlyPreprocessConfig(**kwargs)


GARBAGE = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=4), st.lists(st.floats(-2, 400), max_size=5), st.dictionaries(st.text(max_size=3), st.none()),
)
FIELDS = ("depth_max", "hue_range", "min_saturation", "min_value", "crop", "size", "average", "bogus")


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(FIELDS), GARBAGE, max_size=4))
def test_garbage_configs_raise_bad_input_or_are_valid(data):
    try:
        cfg = PlyPreprocessConfig.from_dict({**PlyPreprocessConfig().to_dict(), **data})
    except BadInput:
        return
    assert cfg.depth_max > 0 and 0 <= cfg.min_saturation <= 1 and 0 <= cfg.min_value <= 1
    assert cfg.hue_range is None or all(0 <= h <= 360 for h in cfg.hue_range)
    top, bottom, left, right = cfg.crop
    assert 0 <= top < bottom <= 1 and 0 <= left < right <= 1
    assert isinstance(cfg.size, int) and cfg.size >= 1 and isinstance(cfg.average, int) and cfg.average >= 1
    assert PlyPreprocessConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


# --- bad input --------------------------------------------------------------------------------------------


def test_depth_and_rgb_of_different_sizes_are_refused():
    with pytest.raises(BadInput, match="Frame.rgb"):
        Frame(depth=np.ones((H, W)), intrinsics=CameraIntrinsics.from_fovy(W, H, 60.0), T_world_cam=np.eye(4),
              rgb=np.zeros((H, W + 1, 3), np.uint8))


def test_empty_mask_is_refused():
    with pytest.raises(BadInput, match="no ply pixel"):
        preprocess(ply_frame(1.5), PlyPreprocessConfig())  # the rectangle beyond depth_max
    # a ply outside the crop is no ply either
    with pytest.raises(BadInput, match="no ply pixel inside the crop box"):
        preprocess(ply_frame(), PlyPreprocessConfig(crop=(0.0, 0.2, 0.0, 1.0)))
    with pytest.raises(BadInput, match="no ply pixel"):
        PlyPreprocessor()(ply_frame(0.8, history=(ply_frame(1.5),)))  # a view without ply


def test_not_a_frame_and_a_view_of_another_size_are_refused():
    with pytest.raises(BadInput, match="needs a Frame"):
        preprocess(np.ones((H, W)), PlyPreprocessConfig())
    with pytest.raises(BadInput, match="needs a Frame"):
        PlyPreprocessor()(np.ones((H, W)))
    with pytest.raises(BadInput, match="view 0"):
        PlyPreprocessor()(ply_frame(history=(ply_frame(size=(H, W + 4), rect=RECT),)))


@pytest.mark.parametrize("image, box, size, match", [
    (np.ones((8, 8), np.int64), (0, 8, 0, 8), 4, "float array"),
    (np.ones((8, 8, 1)), (0, 8, 0, 8), 4, "float array"),
    ([[1.0, 2.0]], (0, 1, 0, 2), 4, "float array"),
    (np.ones((8, 8)), (0, 9, 0, 8), 4, "box"),
    (np.ones((8, 8)), (4, 4, 0, 8), 4, "box"),
    (np.ones((8, 8)), (0, 8, 0), 4, "box"),
    (np.ones((8, 8)), (0, 8.0, 0, 8), 4, r"box\[1\]"),
    (np.ones((8, 8)), (0, 8, 0, 8), 0, "size"),
    (np.where(np.eye(8) > 0, np.nan, 1.0), (0, 8, 0, 8), 4, "non-finite"),
])
def test_bad_crop_resize_input_is_refused(image, box, size, match):
    with pytest.raises(BadInput, match=match):
        crop_resize(image, box, size)


@pytest.mark.parametrize("images, match", [
    ([], "at least one"),
    ([np.ones((4, 4)), np.ones((4, 5))], "image 1"),
    ([np.ones((4, 4), np.int32)], "image 0"),
    ([np.ones(4)], "image 0"),
])
def test_bad_average_input_is_refused(images, match):
    with pytest.raises(BadInput, match=match):
        average_images(images)


def test_bad_crop_box_size_is_refused():
    with pytest.raises(BadInput, match="height"):
        crop_box(0, 10, PlyPreprocessConfig())
    with pytest.raises(BadInput, match="width"):
        crop_box(10, 2.5, PlyPreprocessConfig())
