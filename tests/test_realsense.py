"""RealSenseCamera on recordings made from rendered frames: a pyrealsense2 software device fed with
MuJoCo depth + colour, recorded to .db3 with rs.recorder and played back through the camera."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from shapeservo.errors import BadInput, CorruptFile, FrameDropped, StaleFrame
from shapeservo.perception.backproject import backproject
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.robots.realsense import RealSenseCamera, RealSenseConfig
from shapeservo.sim.camera import CameraConfig, SimCamera, camera_xml
from shapeservo.sim.world import SimWorld
from shapeservo.types import Frame

rs = pytest.importorskip("pyrealsense2")
# librealsense's native playback threads have crashed a test worker under a loaded clean-clone run
# (once, in test_frames_out_of_order_are_stale_naming_file_and_stream) and drop framesets under
# load: a test that fails or crashes is run again, twice at most (pytest-rerunfailures, which also
# reschedules a test whose xdist worker died); one that fails three times is a failure
pytestmark = [pytest.mark.sim, pytest.mark.flaky(reruns=2)]

UNITS = 0.001  # m per z16 step, as a D4xx records by default
N_FRAMES = 4
STAMPS_MS = [100.0 + 33.3 * i for i in range(N_FRAMES)]
CAMERA = CameraConfig(width=160, height=120, fovy=50.0, position=(0.05, -0.45, 0.55), lookat=(0.0, 0.0, 0.05),
                      max_range=2.0, rgb=True)
# a red ball (what the colour mask selects) beside a blue box on a grey floor
SCENE = f"""<mujoco><visual><global offwidth="{CAMERA.width}" offheight="{CAMERA.height}"/>
  <quality shadowsize="0"/></visual>
  <worldbody><light pos="0 -0.3 1.5" dir="0 0.2 -1"/>
    <geom type="plane" size="1 1 0.01" rgba="0.6 0.6 0.6 1"/>
    <geom type="box" size="0.04 0.04 0.04" pos="0.1 0.06 0.04" rgba="0.2 0.3 0.8 1"/>
    <body name="ball" pos="-0.03 0 0.06"><freejoint/><geom type="sphere" size="0.05" rgba="0.85 0.15 0.1 1"/></body>
    {camera_xml(CAMERA)}
  </worldbody></mujoco>"""
PERCEPTION = DepthPerceptionConfig(mask="hsv", hue_range=(0.0, 30.0), depth_range=(0.2, 2.0), num_points=512,
                                   sampling="stride")


@pytest.fixture(scope="module")
def rendered() -> list[Frame]:
    """N_FRAMES (120, 160) frames of the ball moving 1 cm along x per frame."""
    world = SimWorld(mujoco.MjModel.from_xml_string(SCENE))
    camera = SimCamera(world, CAMERA)
    frames = []
    for i in range(N_FRAMES):
        world.data.qpos[0] = 0.01 * i
        mujoco.mj_forward(world.model, world.data)
        frames.append(camera.capture())
    camera.close()
    return frames


def _rs_intrinsics(frame: Frame, width: int, height: int) -> rs.intrinsics:
    k, out = frame.intrinsics, rs.intrinsics()
    out.width, out.height, out.fx, out.fy, out.ppx, out.ppy = width, height, k.fx, k.fy, k.cx, k.cy
    out.model, out.coeffs = rs.distortion.none, [0.0] * 5
    return out


def _bytes_per_pixel(image: np.ndarray) -> int:
    return image.itemsize * (image.shape[2] if image.ndim == 3 else 1)


def _stream(kind: str, uid: int, encoding: str, image: np.ndarray, frame: Frame) -> rs.video_stream:
    s = rs.video_stream()
    s.type, s.index, s.uid = getattr(rs.stream, kind), 0, uid
    s.width, s.height, s.fps = image.shape[1], image.shape[0], 30
    s.bpp, s.fmt = _bytes_per_pixel(image), getattr(rs.format, encoding)
    s.intrinsics = _rs_intrinsics(frame, s.width, s.height)
    return s


def to_z16(depth: np.ndarray) -> np.ndarray:
    """(H, W) m -> (H, W) uint16 steps of UNITS, 0 where there is no return."""
    return np.clip(np.round(depth / UNITS), 0, 65535).astype(np.uint16)


def record(path: Path, frames: list[Frame], stamps_ms: list[float] = STAMPS_MS, depth: str | None = "z16",
           colour: str | None = "rgb8") -> Path:
    """Record ``frames`` to ``path`` through a software device: depth as ``depth`` ("z16", or a wrong
    encoding reinterpreting the same bytes), colour as ``colour`` ("rgb8", "bgr8", "yuyv"); None
    leaves that stream out."""
    device = rs.software_device()
    images = {"depth": [to_z16(f.depth) for f in frames]}
    if colour is not None:
        rgb = [np.ascontiguousarray(f.rgb[..., ::-1] if colour == "bgr8" else f.rgb) for f in frames]
        images["color"] = [c[..., :2].copy() for c in rgb] if colour == "yuyv" else rgb
    encodings = {"depth": depth, "color": colour}
    sensors, profiles = [], []
    for uid, kind in enumerate(k for k in images if encodings[k] is not None):
        sensor = device.add_sensor(kind.capitalize())
        profiles.append(sensor.add_video_stream(_stream(kind, uid, encodings[kind], images[kind][0], frames[0])))
        if kind == "depth":
            sensor.add_read_only_option(rs.option.depth_units, UNITS)
        sensors.append((kind, sensor))
    if len(profiles) == 2:
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        profiles[0].register_extrinsics_to(profiles[1], identity)
    recorder = rs.recorder(str(path), device)
    queue = rs.frame_queue(16)  # never read: the recorder takes the frames on their way there
    for (_, sensor), profile in zip(sensors, profiles):
        sensor.open(profile)
        sensor.start(queue)
    for i, stamp in enumerate(stamps_ms):
        for (kind, sensor), profile in zip(sensors, profiles):
            image = images[kind][i]
            f = rs.software_video_frame()
            f.pixels, f.bpp = image, _bytes_per_pixel(image)
            f.stride, f.timestamp, f.frame_number = f.bpp * image.shape[1], stamp, i
            f.domain, f.profile = rs.timestamp_domain.system_time, profile.as_video_stream_profile()
            sensor.on_video_frame(f)
    for _, sensor in sensors:
        sensor.stop()
        sensor.close()
    del recorder  # the file is complete once the recorder is gone
    return path


@pytest.fixture(scope="module")
def recording(rendered, tmp_path_factory) -> Path:
    return record(tmp_path_factory.mktemp("rs") / "scene.db3", rendered)


def play_all(cfg: RealSenseConfig, **kwargs) -> list[Frame]:
    """Every frame of a recording, up to the end (FrameDropped naming the file)."""
    camera = RealSenseCamera(cfg, **kwargs)
    frames = []
    try:
        while True:
            try:
                frames.append(camera.capture())
            except FrameDropped as exc:
                assert "end of the recording" in str(exc) and cfg.recording in str(exc)
                return frames
    finally:
        camera.close()


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a) + len(b),) distance of every point of each cloud to the other cloud."""
    return np.concatenate([cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]])


def assert_same_cloud(frame: Frame, truth: Frame, exact: bool = False) -> None:
    """The loop's perception sees the same object in ``frame`` as in the rendered ``truth``;
    ``exact``: the very cloud of ``truth`` as the camera would have given it."""
    perception = DepthPerception(PERCEPTION)
    mask = perception.mask(frame)
    np.testing.assert_array_equal(mask, perception.mask(truth))  # colour is stored losslessly
    assert mask.sum() > 200
    # pixel by pixel, back-projection moves each point by the depth quantisation along its ray only
    offsets = backproject(frame.depth, frame.intrinsics, frame.T_world_cam, mask) - \
        backproject(truth.depth, truth.intrinsics, truth.T_world_cam, mask)
    assert np.max(np.linalg.norm(offsets, axis=1)) < 1e-3
    # the whole pipeline: the outlier filter can decide one borderline silhouette pixel the other
    # way (here 1 of about 280), which also moves the centroid of the voxel it shared
    gap = nearest_distances(perception(frame).points, DepthPerception(PERCEPTION)(truth).points)
    assert np.median(gap) < UNITS / 2 and np.mean(gap < 1e-3) > 0.95
    if exact:  # the rendered frame as the camera gives it: z16 steps of the depth units (float32 in
        # librealsense, as are the intrinsics: the points agree to 2e-9 m, point for point)
        quantised = dataclasses.replace(truth, depth=to_z16(truth.depth) * float(np.float32(UNITS)))
        np.testing.assert_allclose(DepthPerception(PERCEPTION)(frame).points,
                                   DepthPerception(PERCEPTION)(quantised).points, rtol=0, atol=1e-8)


def play_complete(cfg: RealSenseConfig, tries: int = 3) -> list[Frame]:
    """The first of up to ``tries`` playbacks of a recording that delivers all N_FRAMES frames (the
    longest one otherwise, for the caller's count to fail on). librealsense's pipeline may drop
    framesets while a loaded machine starves its threads (seen in two full parallel test runs: 1 of
    4 frames, then the end of the recording); each replay starts a new pipeline."""
    longest: list[Frame] = []
    for _ in range(tries):
        played = play_all(cfg)
        if len(played) == N_FRAMES:
            return played
        longest = max(longest, played, key=len)
    return longest


def test_a_recording_of_rendered_frames_plays_back_the_same_depth_colour_and_cloud(rendered, recording):
    T = rendered[0].T_world_cam
    played = play_complete(RealSenseConfig(recording=str(recording), align_to_colour=False,
                                           T_world_cam=tuple(map(tuple, T))))
    assert len(played) == N_FRAMES
    k, k0 = played[0].intrinsics, rendered[0].intrinsics
    assert (k.width, k.height) == (k0.width, k0.height)
    assert [k.fx, k.fy, k.cx, k.cy] == pytest.approx([k0.fx, k0.fy, k0.cx, k0.cy], rel=1e-6)  # float32 in rs
    for frame, truth, stamp in zip(played, rendered, STAMPS_MS):
        assert frame.stamp == pytest.approx(stamp / 1e3) and frame.segmentation is None
        np.testing.assert_array_equal(frame.rgb, truth.rgb)
        np.testing.assert_array_equal(frame.depth > 0, truth.depth > 0)
        assert np.max(np.abs(frame.depth - truth.depth)) <= UNITS / 2 + 1e-6
        np.testing.assert_allclose(frame.T_world_cam, T)
        assert_same_cloud(frame, truth, exact=True)


def test_depth_aligned_to_an_identical_colour_camera_gives_the_same_cloud(rendered, recording):
    """rs.align splats every depth pixel's footprint into the colour image: with identical cameras
    it leaves a few holes and swaps depth at silhouettes (about 3% of the pixels here), no more."""
    played = play_complete(RealSenseConfig(recording=str(recording),
                                           T_world_cam=tuple(map(tuple, rendered[0].T_world_cam))))
    assert len(played) == N_FRAMES
    for frame, truth in zip(played, rendered):
        assert np.mean(np.abs(frame.depth - truth.depth) <= UNITS / 2 + 1e-6) > 0.95
        assert_same_cloud(frame, truth)


def test_filters_run_on_playback(recording):
    cfg = RealSenseConfig(recording=str(recording), spatial_filter=True, temporal_filter=True, hole_filling=True)
    frames = play_all(cfg)  # ends with the recording's end (play_all checks)
    # librealsense's playback may drop framesets while a slow reader lags (seen once under a loaded
    # CI run: 1 of 4 frames with the three filters), so only what arrives is checked here
    assert 1 <= len(frames) <= N_FRAMES and all(f.depth.shape == (CAMERA.height, CAMERA.width) for f in frames)
    assert all(np.isfinite(f.depth).all() and (f.depth > 0).any() for f in frames)


def test_eye_in_hand_pose_is_the_tool_pose_times_the_hand_eye_transform(recording):
    hand_eye = np.array([[1, 0, 0, 0.02], [0, -1, 0, 0.0], [0, 0, -1, 0.05], [0, 0, 0, 1.0]])  # looks down
    poses = iter([np.eye(4), np.array([[0, -1, 0, 0.4], [1, 0, 0, -0.1], [0, 0, 1, 0.6], [0, 0, 0, 1.0]])])
    camera = RealSenseCamera(RealSenseConfig(recording=str(recording), hand_eye=tuple(map(tuple, hand_eye))),
                             tool_pose=lambda: next(poses))
    try:  # a playback that drops a frameset fails here and the module's flaky marker runs it again
        first, second = camera.capture(), camera.capture()
    finally:
        camera.close()
    np.testing.assert_allclose(first.T_world_cam, hand_eye)
    expected = np.array([[0, 1, 0, 0.4], [1, 0, 0, -0.08], [0, 0, -1, 0.65], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(second.T_world_cam, expected, atol=1e-12)


def test_a_depth_only_recording_plays_without_colour(rendered, tmp_path):
    path = record(tmp_path / "depth_only.db3", rendered, colour=None)
    frames = play_complete(RealSenseConfig(recording=str(path), colour=False, align_to_colour=False))
    assert len(frames) == N_FRAMES and all(f.rgb is None for f in frames)


def test_bgr_colour_comes_out_as_rgb(rendered, tmp_path):
    path = record(tmp_path / "bgr.db3", rendered, colour="bgr8")
    frames = play_complete(RealSenseConfig(recording=str(path), align_to_colour=False))
    assert frames  # a playback that dropped framesets: each frame that came is compared with its own
    for frame in frames:
        truth = rendered[STAMPS_MS.index(pytest.approx(frame.stamp * 1e3))]
        np.testing.assert_array_equal(frame.rgb, truth.rgb)


def test_a_missing_or_truncated_recording_is_a_corrupt_file(recording, tmp_path):
    missing = tmp_path / "missing.db3"
    with pytest.raises(CorruptFile, match="missing.db3"):
        RealSenseCamera(RealSenseConfig(recording=str(missing)))
    data = recording.read_bytes()
    for name, content in (("truncated.db3", data[: len(data) * 9 // 10]), ("junk.db3", b"not a recording" * 64)):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CorruptFile, match=name):
            RealSenseCamera(RealSenseConfig(recording=str(tmp_path / name)))


@pytest.mark.parametrize(("streams", "cfg", "message"), [
    ({"colour": None}, {}, "no colour stream"),
    ({"depth": None}, {"colour": False, "align_to_colour": False}, "no depth stream"),
    ({"colour": "yuyv"}, {}, "colour stream is encoded yuyv"),
    ({"depth": "y16"}, {}, "depth stream is encoded y16"),
])
def test_missing_streams_and_wrong_encodings_are_bad_input_naming_file_and_stream(rendered, tmp_path, streams, cfg,
                                                                                 message):
    path = record(tmp_path / "odd.db3", rendered, **streams)
    with pytest.raises(BadInput, match=f"odd.db3: {message}"):
        RealSenseCamera(RealSenseConfig(recording=str(path), **cfg))


def test_frames_out_of_order_are_stale_naming_file_and_stream(rendered, tmp_path):
    # depth alone: with a colour stream beside it, how the pipeline's syncer pairs frames whose
    # stamps run backwards is librealsense's to decide, and on a loaded machine it has delivered
    # only the first frameset (on CI and in a clean-clone make test); the check is per stream either way
    path = record(tmp_path / "shuffled.db3", rendered, stamps_ms=[0.0, 33.0, 100.0, 66.0], colour=None)
    camera = RealSenseCamera(RealSenseConfig(recording=str(path), colour=False, align_to_colour=False))
    try:
        for _ in range(3):
            camera.capture()
        with pytest.raises(StaleFrame, match=r"shuffled.db3: depth frame 3 at 0.0660 s is older"):
            camera.capture()
    finally:
        camera.close()


class LatePipeline:
    """A pipeline whose frames reach the reader ``delay_s`` late, as under a loaded machine: the
    playback has read the whole file ahead and stopped while its frames are still on their way."""

    def __init__(self, pipeline, delay_s: float) -> None:
        self._pipeline, self._delay_s = pipeline, delay_s
        self.waits = 0

    def try_wait_for_frames(self, timeout_ms: int):
        self.waits += 1
        time.sleep(min(timeout_ms / 1e3, self._delay_s))
        if timeout_ms / 1e3 <= self._delay_s:
            return False, None
        return self._pipeline.try_wait_for_frames(int(timeout_ms - 1e3 * self._delay_s))

    def __getattr__(self, name):
        return getattr(self._pipeline, name)


def test_frames_late_after_the_playback_stopped_are_still_delivered(rendered, recording):
    pose = tuple(map(tuple, rendered[0].T_world_cam))
    camera = RealSenseCamera(RealSenseConfig(recording=str(recording), T_world_cam=pose, timeout_ms=2000))
    camera._pipeline = late = LatePipeline(camera._pipeline, delay_s=0.3)
    try:
        for truth in rendered:
            assert_same_cloud(camera.capture(), truth)
        with pytest.raises(FrameDropped, match=r"scene.db3: end of the recording after 4 frames"):
            camera.capture()
        waits = late.waits
        with pytest.raises(FrameDropped, match="end of the recording after 4 frames"):
            camera.capture()
        assert late.waits == waits  # once the end is known, a capture does not wait again
    finally:
        camera.close()


class UnpluggedPipeline(LatePipeline):
    """A pipeline whose camera was unplugged: librealsense stopped it during a wait, so stop() raises."""

    def stop(self):
        raise RuntimeError("stop() cannot be called before start()")


def test_closing_a_camera_whose_pipeline_is_gone_does_not_raise(recording, caplog):
    # the review's case: an unplugged camera's pipeline is stopped by librealsense itself, and stop()
    # then raised out of LabTask.close and goal capture's finally, hiding the fault that ended the run
    camera = RealSenseCamera(RealSenseConfig(recording=str(recording)))
    real = camera._pipeline
    camera._pipeline = UnpluggedPipeline(real, 0.0)
    with caplog.at_level("WARNING", logger="shapeservo.robots.realsense"):
        camera.close()
    assert "could not be stopped" in caplog.text
    real.stop()
    with pytest.raises(BadInput, match="after close"):
        camera.capture()


def test_capture_after_close_is_bad_input(recording):
    camera = RealSenseCamera(RealSenseConfig(recording=str(recording)))
    camera.close()
    camera.close()
    with pytest.raises(BadInput, match="after close"):
        camera.capture()


@pytest.mark.parametrize(("fields", "message"), [
    ({"serial": "123", "recording": "a.db3"}, "not both"),
    ({"colour": False}, "align_to_colour needs the colour stream"),
    ({"width": 0}, "realsense.width"),
    ({"T_world_cam": np.eye(3)}, r"expected shape \(4, 4\)"),
    ({"T_world_cam": 2 * np.eye(4)}, "rigid transform"),
    ({"T_world_cam": np.eye(4), "hand_eye": np.eye(4)}, "not both"),
])
def test_bad_configs_are_refused(fields, message):
    with pytest.raises(BadInput, match=message):
        RealSenseConfig(**fields)


def test_eye_in_hand_needs_both_halves_and_a_rigid_tool_pose(recording):
    with pytest.raises(BadInput, match="needs both cfg.hand_eye and tool_pose"):
        RealSenseCamera(RealSenseConfig(recording=str(recording)), tool_pose=lambda: np.eye(4))
    camera = RealSenseCamera(RealSenseConfig(recording=str(recording), hand_eye=np.eye(4)), tool_pose=lambda: np.eye(3))
    try:
        with pytest.raises(BadInput, match=r"scene.db3: tool_pose\(\): expected shape \(4, 4\)"):
            camera.capture()
    finally:
        camera.close()


def test_without_pyrealsense2_the_camera_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(ImportError, match=r"pip install 'shapeservo\[hardware\]'"):
        RealSenseCamera(RealSenseConfig())
