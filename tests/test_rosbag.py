"""Bags: rendered frames written by BagWriter replay through RosbagCamera unchanged (ROS 1 and 2,
16UC1 and 32FC1), joint states round trip, and bad bags raise typed errors naming file and topic."""

import dataclasses
import os
import re
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from shapeservo.errors import BadInput, CorruptFile, FrameDropped, StaleFrame
from shapeservo.perception.backproject import backproject
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.robots.rosbag import (
    COLOR_TOPIC,
    DEPTH_TOPIC,
    INFO_TOPIC,
    POSE_TOPIC,
    SEGMENTATION_TOPIC,
    BagWriter,
    RosbagCamera,
    RosbagCameraConfig,
    decode_color,
    decode_depth,
    decode_intrinsics,
    encode_depth,
    read_joint_states,
    read_texts,
)
from shapeservo.sim.camera import CameraConfig, SimCamera, camera_xml
from shapeservo.sim.world import SimWorld
from shapeservo.types import Frame

pytest.importorskip("rosbags")
pytestmark = pytest.mark.sim

# the red objects on a grey table, seen at about 1 m: the default HSV mask finds them
PERCEPTION = DepthPerceptionConfig(mask="hsv", depth_range=(0.2, 3.0), num_points=256, sampling="stride")


def _scene(camera: CameraConfig) -> SimWorld:
    xml = f"""<mujoco><visual><global offwidth="{camera.width}" offheight="{camera.height}"/></visual>
      <worldbody><light pos="0 0 3" dir="0 0 -1"/>
      <geom type="box" size="1 1 0.05" pos="0 0 -0.05" rgba="0.6 0.6 0.6 1"/>
      <geom type="capsule" size="0.03 0.12" pos="-0.05 0 0.03" euler="0 90 30" rgba="0.9 0.15 0.1 1"/>
      {camera_xml(camera)}
      <body pos="0.12 0.05 0.3"><freejoint/><geom type="sphere" size="0.05" rgba="0.9 0.3 0.1 1"/></body>
      </worldbody></mujoco>"""
    return SimWorld(mujoco.MjModel.from_xml_string(xml))


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    """Four rendered 160x120 frames of a sphere falling beside a capsule, 0.1 s apart."""
    cfg = CameraConfig(width=160, height=120, position=(0.4, -0.8, 0.7), lookat=(0.0, 0.0, 0.05), rgb=True)
    world = _scene(cfg)
    camera = SimCamera(world, cfg)
    out = []
    for _ in range(4):
        world.step(50)
        out.append(camera.capture())
    camera.close()
    return out


def _write(path: Path, frames: list[Frame], **kwargs) -> Path:
    with BagWriter(path, **kwargs) as bag:
        for i, frame in enumerate(frames):
            bag.write_frame(frame)
            bag.write_joint_state("/robot/q", frame.stamp, np.array([0.1 * i, -0.2, 3.0]), ("x", "y", "z"))
    return path


def _replay(path: Path, **kwargs) -> list[Frame]:
    camera = RosbagCamera(RosbagCameraConfig(str(path), **kwargs))
    out = []
    try:
        while True:
            out.append(camera.capture())
    except FrameDropped as exc:
        assert "end of the bag" in str(exc) and str(path) in str(exc)
    finally:
        camera.close()
    return out


@pytest.mark.parametrize("name, storage, encoding", [
    ("mcap32", "mcap", "32FC1"), ("sqlite16", "sqlite3", "16UC1"), ("ros1.bag", "mcap", "32FC1"),
    ("mcap64", "mcap", "64FC1"),
])
def test_written_frames_replay_unchanged(frames, tmp_path, name, storage, encoding):
    path = _write(tmp_path / name, frames, storage=storage, depth_encoding=encoding)
    replay = _replay(path, pose_topic=POSE_TOPIC, pair_tolerance=0.0)
    assert len(replay) == len(frames)
    assert np.all(np.diff([f.stamp for f in replay]) > 0)
    tol = 5e-4 if encoding == "16UC1" else 0.0  # 16UC1 rounds to the millimetre
    for got, want in zip(replay, frames):
        assert got.intrinsics == want.intrinsics
        assert abs(got.stamp - want.stamp) < 1e-9
        assert np.array_equal(got.depth > 0, want.depth > 0)
        assert np.max(np.abs(got.depth - want.depth)) <= tol + 1e-9
        assert np.array_equal(got.rgb, want.rgb)
        np.testing.assert_allclose(got.T_world_cam, want.T_world_cam, atol=1e-9)


def test_replayed_frames_give_the_rendered_cloud(frames, tmp_path):
    exact = _replay(_write(tmp_path / "f32", frames), T_world_cam=tuple(map(tuple, frames[0].T_world_cam)))
    mm = _replay(_write(tmp_path / "u16", frames, depth_encoding="16UC1"), pose_topic=POSE_TOPIC)
    perception = DepthPerception(PERCEPTION)
    for want, got32, got16 in zip(frames, exact, mm):
        cloud = perception(want).points
        assert len(cloud) == PERCEPTION.num_points
        np.testing.assert_allclose(perception(got32).points, cloud, atol=1e-12)
        mask = perception.mask(want)
        assert mask.sum() > 300 and np.array_equal(perception.mask(got16), mask)
        pts16 = backproject(got16.depth, got16.intrinsics, got16.T_world_cam, mask)
        pts = backproject(want.depth, want.intrinsics, want.T_world_cam, mask)
        assert np.max(np.linalg.norm(pts16 - pts, axis=1)) < 1e-3
        # and the whole pipeline gives the cloud of the rendered frame rounded to the millimetre
        # (16UC1's step), point for point, up to the pose's quaternion rounding
        rounded = dataclasses.replace(want, depth=encode_depth(want.depth, "16UC1") * 1e-3)
        np.testing.assert_allclose(perception(got16).points, perception(rounded).points, rtol=0, atol=1e-12)


def test_depth_only_replay_with_a_fixed_pose_and_near_stamps(frames, tmp_path):
    path = tmp_path / "near"
    with BagWriter(path) as bag:
        for frame in frames:
            bag.write_frame(frame)
            bag.write_image("/rgb_late", frame.stamp + 0.004, frame.rgb, "rgb8")
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    depth_only = _replay(path, color_topic=None, T_world_cam=tuple(map(tuple, T)))
    assert len(depth_only) == len(frames) and all(f.rgb is None for f in depth_only)
    assert all(np.array_equal(f.T_world_cam, T) for f in depth_only)
    late = _replay(path, color_topic="/rgb_late", pair_tolerance=0.01)
    assert len(late) == len(frames) and all(np.array_equal(f.rgb, w.rgb) for f, w in zip(late, frames))
    camera = RosbagCamera(RosbagCameraConfig(str(path), color_topic="/rgb_late", pair_tolerance=0.0))
    with pytest.raises(FrameDropped, match="no message on /rgb_late within 0.0 s"):
        camera.capture()
    camera.close()


def test_joint_states_round_trip(frames, tmp_path):
    path = _write(tmp_path / "q", frames)
    stamps, q = read_joint_states(path, "/robot/q")
    np.testing.assert_allclose(stamps, [f.stamp for f in frames], atol=1e-9)
    assert np.array_equal(q, [[0.1 * i, -0.2, 3.0] for i in range(len(frames))])
    ros1 = _write(tmp_path / "q.bag", frames)
    assert np.array_equal(read_joint_states(ros1, "/robot/q")[1], q)


def test_a_missing_topic_names_the_file_the_topic_and_those_present(frames, tmp_path):
    path = _write(tmp_path / "bag", frames[:1])
    with pytest.raises(BadInput, match=r"no topic '/camera/ir'.*" + DEPTH_TOPIC) as err:
        RosbagCamera(RosbagCameraConfig(str(path), color_topic="/camera/ir"))
    assert str(path) in str(err.value) and COLOR_TOPIC in str(err.value)
    with pytest.raises(BadInput, match="no topic '/robot/u'"):
        read_joint_states(path, "/robot/u")
    with pytest.raises(BadInput, match=f"topic {COLOR_TOPIC} carries .*Image.*, expected .*PoseStamped"):
        RosbagCamera(RosbagCameraConfig(str(path), color_topic=None, pose_topic=COLOR_TOPIC))


@pytest.mark.parametrize("name, storage, keep", [
    ("mcap", "mcap", 0.5), ("sqlite", "sqlite3", 0.5), ("cut.bag", "mcap", 0.5),
    ("sqlite_tail", "sqlite3", 0.999),  # opens, and fails only when the last page is read
])
def test_a_truncated_bag_is_a_corrupt_file(frames, tmp_path, name, storage, keep):
    good = _write(tmp_path / name, frames, storage=storage)
    cut = tmp_path / "copy" / name
    cut.parent.mkdir()
    (shutil.copytree if good.is_dir() else shutil.copy)(good, cut)
    data = cut if cut.is_file() else next(p for p in cut.iterdir() if p.suffix in (".mcap", ".db3"))
    os.truncate(data, int(data.stat().st_size * keep))
    with pytest.raises(CorruptFile, match=re.escape(str(cut))):
        _replay(cut, segmentation_topic=SEGMENTATION_TOPIC)  # every image topic read
    if keep < 0.9:  # the tail's last page holds one topic's messages, which may not be the joint states'
        with pytest.raises(CorruptFile, match=re.escape(str(cut))):
            read_joint_states(cut, "/robot/q")


def test_a_missing_bag_is_a_corrupt_file(tmp_path):
    with pytest.raises(CorruptFile, match=f"{tmp_path / 'none'}: no such bag"):
        RosbagCamera(RosbagCameraConfig(str(tmp_path / "none")))
    with pytest.raises(CorruptFile, match="no such bag"):
        read_joint_states(tmp_path / "none.bag", "/robot/q")
    (tmp_path / "empty").mkdir()  # a folder, but no bag's: said so, not as a reader's missing-file error
    with pytest.raises(CorruptFile, match=f"{tmp_path / 'empty'}: no metadata.yaml: not a ROS 2 bag folder"):
        read_joint_states(tmp_path / "empty", "/robot/q")


def _raw_bag(path: Path, frame: Frame, encoding: str, stamps_s: list[float]) -> Path:
    """A ROS 2 bag as another recorder may write it: a CameraInfo, then depth images of 1000 in
    ``encoding`` (mono8: 100), logged 1 s apart whatever their header stamps."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    k = frame.intrinsics

    def header(stamp: float):
        sec, nsec = divmod(int(round(stamp * 1e9)), 1_000_000_000)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="cam")

    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    info = T["sensor_msgs/msg/CameraInfo"](header=header(0.0), height=k.height, width=k.width, distortion_model="",
                                           d=np.zeros(0), k=k.matrix.ravel(), r=np.eye(3).ravel(), p=np.zeros(12),
                                           binning_x=0, binning_y=0, roi=roi)
    with Writer(path, version=9) as writer:
        c_info = writer.add_connection(INFO_TOPIC, info.__msgtype__, typestore=store)
        writer.write(c_info, 1, store.serialize_cdr(info, info.__msgtype__))
        c_depth = writer.add_connection(DEPTH_TOPIC, "sensor_msgs/msg/Image", typestore=store)
        for i, stamp in enumerate(stamps_s):
            pixels = np.full((k.height, k.width), 100, np.uint8) if encoding == "mono8" else \
                np.full((k.height, k.width), 1000, np.uint16)
            img = T["sensor_msgs/msg/Image"](header=header(stamp), height=k.height, width=k.width, encoding=encoding,
                                             is_bigendian=0, step=pixels.strides[0], data=pixels.view(np.uint8).ravel())
            writer.write(c_depth, (i + 2) * 1_000_000_000, store.serialize_cdr(img, img.__msgtype__))
    return path


def test_a_wrong_depth_encoding_names_the_topic_and_encoding(frames, tmp_path):
    path = _raw_bag(tmp_path / "mono", frames[0], "mono8", [1.0])
    camera = RosbagCamera(RosbagCameraConfig(str(path), color_topic=None))
    with pytest.raises(BadInput, match=f"{re.escape(str(path))}: topic {DEPTH_TOPIC}: depth encoding 'mono8'"):
        camera.capture()
    camera.close()
    good = _write(tmp_path / "u16", frames[:1], depth_encoding="16UC1")
    camera = RosbagCamera(RosbagCameraConfig(str(good), depth_encodings=("32FC1",)))
    with pytest.raises(BadInput, match="depth encoding '16UC1', expected one of \\('32FC1',\\)"):
        camera.capture()
    camera.close()


def test_out_of_order_stamps_are_stale_frames(frames, tmp_path):
    path = _raw_bag(tmp_path / "late", frames[0], "16UC1", [2.0, 1.0, 3.0])
    camera = RosbagCamera(RosbagCameraConfig(str(path), color_topic=None))
    first = camera.capture()
    assert first.stamp == 2.0 and np.all(first.depth == 1.0)
    with pytest.raises(StaleFrame, match=f"{path}: topic {DEPTH_TOPIC}: stamp 1.000000000 s is not newer"):
        camera.capture()
    assert camera.capture().stamp == 3.0  # the stale image is dropped, the replay goes on
    camera.close()
    with BagWriter(tmp_path / "w") as bag, pytest.raises(StaleFrame, match="topic /robot/u"):
        bag.write_joint_state("/robot/u", 1.0, np.zeros(2), ("a", "b"))
        bag.write_joint_state("/robot/u", 1.0, np.zeros(2), ("a", "b"))


def _image(pixels: np.ndarray, encoding: str, big_endian: bool = False, pad: int = 0) -> SimpleNamespace:
    """An Image message of pixels (H, W[, C]), rows padded by ``pad`` bytes."""
    h, w = pixels.shape[:2]
    rows = pixels.astype(pixels.dtype.newbyteorder(">" if big_endian else "<")).view(np.uint8).reshape(h, -1)
    data = np.hstack([rows, np.zeros((h, pad), np.uint8)]).ravel()
    return SimpleNamespace(height=h, width=w, encoding=encoding, is_bigendian=int(big_endian),
                           step=rows.shape[1] + pad, data=data)


def test_decoders_read_padded_big_endian_and_bgr_images():
    mm = np.arange(12, dtype=np.uint16).reshape(3, 4) * 250
    np.testing.assert_allclose(decode_depth(_image(mm, "16UC1", big_endian=True, pad=6), "/d"), mm * 1e-3)
    metres = np.array([[1.5, np.nan], [-1.0, np.inf]], np.float32)
    assert np.array_equal(decode_depth(_image(metres, "32FC1", pad=3), "/d"), [[1.5, 0.0], [0.0, 0.0]])
    rgb = np.random.default_rng(0).integers(0, 255, (3, 4, 3), dtype=np.uint8)
    assert np.array_equal(decode_color(_image(rgb[..., ::-1], "bgr8"), "/c"), rgb)
    with pytest.raises(BadInput, match="topic /c: colour encoding 'rgba8'"):
        decode_color(_image(rgb, "rgba8"), "/c")
    short = _image(mm, "16UC1")
    short.data = short.data[:-1]
    with pytest.raises(BadInput, match="topic /d: 23 bytes with step 8 do not hold a 4x3 16UC1 image"):
        decode_depth(short, "/d")
    with pytest.raises(BadInput, match="topic /i: CameraInfo does not hold pinhole intrinsics"):
        decode_intrinsics(SimpleNamespace(width=4, height=3, k=np.zeros(9)), "/i")


def test_bad_configs_and_writer_arguments_are_refused(frames, tmp_path):
    with pytest.raises(BadInput, match="rosbag.path is empty"):
        RosbagCamera(RosbagCameraConfig())
    with pytest.raises(BadInput, match="topics must differ"):
        RosbagCameraConfig("x", pose_topic=DEPTH_TOPIC)
    with pytest.raises(BadInput, match="pair_tolerance"):
        RosbagCameraConfig("x", pair_tolerance=-1.0)
    with pytest.raises(BadInput, match="depth_encodings"):
        RosbagCameraConfig("x", depth_encodings=("mono8",))
    with pytest.raises(BadInput, match="rigid transform"):
        RosbagCameraConfig("x", T_world_cam=tuple(map(tuple, 2 * np.eye(4))))
    with pytest.raises(BadInput, match="storage"):
        BagWriter(tmp_path / "a", storage="db")
    existing = _write(tmp_path / "b", frames[:1])
    with pytest.raises(BadInput, match="exists already"):
        BagWriter(existing)
    with BagWriter(tmp_path / "c") as bag:
        with pytest.raises(BadInput, match="one label"):
            bag.write_joint_state("/robot/q", 0.0, np.zeros(3), ("a",))
        with pytest.raises(BadInput, match=r"/d: 16UC1 needs \(H, W\) uint16 pixels, got \(2, 2\) float64"):
            bag.write_image("/d", 0.0, np.zeros((2, 2)), "16UC1")


def test_rosbags_is_imported_only_when_a_bag_is_opened(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(ImportError, match=r"pip install 'shapeservo\[hardware\]'"):
        RosbagCamera(RosbagCameraConfig(str(tmp_path / "x")))
    with pytest.raises(ImportError, match="shapeservo"):
        BagWriter(tmp_path / "y")


def test_labels_text_and_a_second_stream_round_trip(frames, tmp_path):
    path = tmp_path / "bag"
    with BagWriter(path) as bag:
        for frame in frames:
            bag.write_frame(frame)
        bag.write_frame(frames[0], prefix="/goal")
        bag.write_text("/notes", 0.0, '{"role": "explore"}')
        bag.write_text("/notes", 0.5, "second")
    replayed = _replay(path, segmentation_topic=SEGMENTATION_TOPIC)
    assert all(np.array_equal(r.segmentation, f.segmentation) for r, f in zip(replayed, frames, strict=True))
    goal = _replay(path, depth_topic="/goal" + DEPTH_TOPIC, color_topic="/goal" + COLOR_TOPIC,
                   info_topic="/goal" + INFO_TOPIC, pose_topic="/goal" + POSE_TOPIC)
    assert len(goal) == 1 and np.array_equal(goal[0].depth, frames[0].depth)
    assert read_texts(path, "/notes") == ['{"role": "explore"}', "second"]


def test_a_compressed_bag_replays_the_same_and_only_mcap_compresses(frames, tmp_path):
    plain, packed = _write(tmp_path / "plain", frames), _write(tmp_path / "packed", frames, compress=True)
    size = {p: sum(f.stat().st_size for f in p.iterdir()) for p in (plain, packed)}
    assert size[packed] < size[plain] / 2  # the rendered frames' flat background packs well
    assert all(np.array_equal(a.depth, b.depth) and np.array_equal(a.rgb, b.rgb)
               for a, b in zip(_replay(plain), _replay(packed), strict=True))
    with pytest.raises(BadInput, match="mcap"):
        BagWriter(tmp_path / "db", storage="sqlite3", compress=True)


def test_a_closed_writer_and_a_stamp_beyond_int64_nanoseconds_are_bad_input(frames, tmp_path):
    bag = BagWriter(tmp_path / "bag")
    with pytest.raises(BadInput, match="<= 9.2e"):  # a stamp in nanoseconds passed as seconds
        bag.write_text("/t", 1.7e18, "x")
    bag.close()
    with pytest.raises(BadInput, match="closed"):
        bag.write_text("/t", 1.0, "x")
