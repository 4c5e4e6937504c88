"""The Tracker stage of the loop: its order (the goal's sequence, then the episode's), its output
reaching the feature, its latency, a lost track as zero commands; and the names that select it
(builder, bench plan, CLI)."""

import dataclasses

import numpy as np
import pytest

from shapeservo.bench.sweep import plan_methods
from shapeservo.builder import Method, build, resolve
from shapeservo.control.gain_servo import GainServo
from shapeservo.errors import BadInput, ConfigError, TrackLost
from shapeservo.loop import LoopConfig, TrackerStage, perceive_goal, run_episode
from shapeservo.metrics import latency_table
from shapeservo.models.broyden import BroydenJacobian
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.tasks import Goal
from shapeservo.tracking.cpd_tracker import CPDTracker
from shapeservo.types import PointCloud
from tests.conftest import plane_frame
from tests.test_loop import EXPLORE, VertexFeature, make_task

MARK = 0.125  # the recording tracker shifts every cloud by this in x: the feature must see it


class RecordingTracker:
    """Answers each cloud shifted by MARK in x; records resets and calls by the cloud's stamp;
    loses track (TrackLost) for the calls whose index ``lost`` admits, and calls a cloud bad
    (BadInput) for those ``bad`` admits."""

    def __init__(self, lost=lambda i: False, bad=lambda i: False):
        self.resets, self.calls, self.lost, self.bad = [], [], lost, bad
        self.received = {}  # id of each answer -> (the answer, the mean x of the cloud it answered)

    def reset(self, cloud):
        self.resets.append((len(self.calls), cloud.stamp))

    def __call__(self, cloud):
        i = len(self.calls)
        self.calls.append(cloud.stamp)
        answer = PointCloud(cloud.points + [MARK, 0.0, 0.0], frame=cloud.frame, stamp=cloud.stamp)
        self.received[id(answer)] = (answer, float(cloud.points[:, 0].mean()))
        if self.lost(i):
            raise TrackLost("recording tracker: lost track")
        if self.bad(i):
            raise BadInput("recording tracker: a bad cloud")
        return answer


class CloudCheckingFeature(VertexFeature):
    """The vertex oracle, which also records, for every cloud it is handed, its mean x less that of
    the cloud ``tracker`` answered with it."""

    def __init__(self, tracker):
        super().__init__()
        self.tracker, self.offsets = tracker, []

    def __call__(self, percept):
        answer, received_x = self.tracker.received[id(percept.cloud)]
        assert answer is percept.cloud
        self.offsets.append(float(percept.cloud.points[:, 0].mean()) - received_x)
        return super().__call__(percept)


def run(tracker, feature=None, **loop):
    task, plant = make_task()
    return run_on(task, tracker, feature, **loop)[0], plant


def run_on(task, tracker, feature=None, **loop):
    """An episode of ``task`` with ``tracker`` (None: without one); (its log, the task)."""
    cfg = LoopConfig(**{"explore_samples": EXPLORE, "explore_settle_s": 0.1, "return_settle_s": 0.1,
                        "min_time_s": 10.0, **loop})
    perception = DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01))
    log = run_episode(task, perception, feature or VertexFeature(), BroydenJacobian(), GainServo(), cfg,
                      tracker=tracker)
    return log, task


def test_the_goal_is_a_sequence_of_its_own_then_the_episode_starts_a_new_one():
    tracker = RecordingTracker()
    log, _ = run(tracker)
    assert log.failure_reason is None
    # reset on the goal's cloud (stamp 0, call 0), then on the exploration's first cloud (call 1)
    assert tracker.resets[0] == (0, 0.0)
    assert tracker.resets[1][0] == 1 and len(tracker.resets) == 2
    # every live cloud after the goal's is tracked, in time order
    live = tracker.calls[1:]
    assert len(live) >= EXPLORE + 1 + len(log.t) - 1 and np.all(np.diff(live) > 0)


def test_a_goal_with_a_path_is_tracked_from_the_paths_first_frame_then_the_episode_starts_anew():
    """Goal.path (the frames on the goal's way) begins the goal's sequence: the tracker is reset on
    its first cloud and answers every one, a bad frame on the way passed over, then the goal's;
    the exploration's first cloud starts a new sequence. Without a tracker the path is not read."""
    task, _ = make_task()
    path = (plane_frame(stamp=-0.3), plane_frame(np.nan, stamp=-0.2), plane_frame(stamp=-0.1))
    task.goal = dataclasses.replace(task.goal, path=path)
    tracker = RecordingTracker()
    log, _ = run_on(task, tracker)
    assert log.failure_reason is None
    assert tracker.calls[:3] == [-0.3, -0.1, 0.0]  # the bad frame never reaches the tracker
    assert tracker.resets[:2] == [(0, -0.3), (3, tracker.calls[3])] and len(tracker.resets) == 2
    untracked, _ = run_on(task, None)
    assert untracked.failure_reason is None  # the bad frame on the way, perceived, would have failed the goal


def test_the_goals_path_leaves_the_perceptions_random_draws_as_they_are_without_a_tracker():
    """With random resampling, a tracker that answers every cloud unchanged and a goal with a path
    see the goal's cloud and the first cloud after it drawn as they are without a tracker: the path
    is perceived by a copy of the perception."""
    class Unchanged:
        def reset(self, cloud):
            pass

        def __call__(self, cloud):
            return cloud

    def clouds(tracker, path):
        perception = DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01, sampling="random"))
        goal, _ = perceive_goal(perception, plane_frame(stamp=0.0), None, tracker, path)
        return goal.cloud.points, perception(plane_frame(1.05, stamp=0.1)).points

    path = (plane_frame(1.02, stamp=-0.2), plane_frame(1.01, stamp=-0.1))
    alone, tracked = clouds(None, ()), clouds(TrackerStage(Unchanged()), path)
    assert all(np.array_equal(a, b) for a, b in zip(alone, tracked))
    again = DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01, sampling="random"))
    assert not np.array_equal(again(plane_frame(1.05, stamp=0.1)).points, alone[1])  # the draws move on


def goal_run(**tracker):
    """An episode whose goal has a path of three frames (stamps -0.3, -0.2 bad, -0.1) before the
    goal's (0.0), with a RecordingTracker(**tracker): (its log, the tracker)."""
    task, _ = make_task()
    path = (plane_frame(stamp=-0.3), plane_frame(np.nan, stamp=-0.2), plane_frame(stamp=-0.1))
    task.goal = dataclasses.replace(task.goal, path=path)
    recorder = RecordingTracker(**tracker)
    return run_on(task, recorder)[0], recorder


def test_a_track_lost_on_the_goals_path_is_passed_over_and_on_its_frame_starts_over_there():
    """Lost on the path's second cloud: the goal's starts a new sequence (the path's bad frame and
    the lost one passed over, the episode says so); lost on the goal's own cloud after the path:
    the tracker starts over on it, and says that; lost again there, or lost on a goal's cloud that
    began a sequence already, the episode fails in its goal phase (a retry would repeat it)."""
    log, tracker = goal_run(lost=lambda i: i == 1)
    assert log.failure_reason is None and tracker.resets[:2] == [(0, -0.3), (2, 0.0)]
    texts = [text for _, text in log.events]
    assert "goal: the tracker passed over 2 of the 3 frames of the goal's path (bad, or the track lost)" in texts
    assert not any("lost on the goal's frame" in text for text in texts)
    log, tracker = goal_run(lost=lambda i: i == 2)
    assert log.failure_reason is None and tracker.resets[:2] == [(0, -0.3), (3, 0.0)]
    texts = [text for _, text in log.events]
    assert "goal: the track was lost on the goal's frame; its cloud is a sequence of one frame" in texts
    assert "goal: the tracker passed over 1 of the 3 frames of the goal's path (bad, or the track lost)" in texts
    for lost in ((2, 3), (1, 2)):
        log, tracker = goal_run(lost=lambda i, lost=lost: i in lost)
        assert log.failure_reason.startswith("goal") and len(tracker.calls) == lost[1] + 1
    log, _ = goal_run(bad=lambda i: i == 2)  # a bad answer (not a lost track) on the goal's cloud: no retry
    assert log.failure_reason.startswith("goal")


def test_a_goal_path_must_lead_in_time_order_to_a_goal_frame():
    frames = (plane_frame(stamp=0.1), plane_frame(stamp=0.2))
    Goal(frame=plane_frame(stamp=0.3), vertices=None, path=frames)
    with pytest.raises(BadInput, match="time order"):
        Goal(frame=plane_frame(stamp=0.2), vertices=None, path=frames)
    with pytest.raises(BadInput, match="time order"):
        Goal(frame=plane_frame(stamp=0.3), vertices=None, path=frames[::-1])
    with pytest.raises(BadInput, match="a goal given as its feature has none"):
        Goal(frame=None, vertices=None, s=np.zeros(3), path=frames)


def servo_start_call():
    """The index of the tracker's call on the servo's first cloud (the goal's call is 0)."""
    tracker = RecordingTracker()
    log, _ = run(tracker)
    return len(tracker.calls) - len(log.t)


def test_the_tracker_follows_every_tick_from_the_exploration_on():
    tracker = RecordingTracker()
    log, _ = run(tracker)
    assert log.failure_reason is None
    # the exploration's moves and holds are tracked too, each instant once: the tracker never meets
    # the object an exploration offset away
    np.testing.assert_allclose(np.diff(tracker.calls[1:]), 0.1, atol=1e-9)
    assert not any("followed between readings" in text for _, text in log.events)
    # the feature still reads only the exploration's settled samples and the servo's ticks
    feature = VertexFeature()
    untracked, _ = run(None, feature=feature)
    assert len(log.t) == len(untracked.t)


def test_the_exploration_counts_the_frames_the_tracker_missed():
    # calls 2 and 3 follow the first offset (a move of more than one tick, then a hold of one)
    tracker = RecordingTracker(bad=lambda i: i in (2, 3))
    log, _ = run(tracker)
    assert any("2 frames followed between readings were bad" in text for _, text in log.events)
    assert log.failure_reason is None


def test_an_exploration_that_fails_still_counts_the_frames_the_tracker_missed():
    tracker = RecordingTracker(bad=lambda i: i >= 2)  # every cloud after the exploration's first
    log, _ = run(tracker, max_bad_frames=4)
    assert log.failure_reason == "bad_frames"
    assert any("frames followed between readings were bad" in text for _, text in log.events)


def test_a_camera_that_breaks_while_the_tracker_follows_fails_the_episode_naming_the_camera():
    task, plant = make_task()
    capture = task.camera.capture

    def breaking():
        if task.camera.calls == 1:  # after the exploration's start, a followed tick (the move's or the hold's)
            task.camera.calls += 1
            raise RuntimeError("camera unplugged")
        return capture()

    task.camera.capture = breaking
    cfg = LoopConfig(explore_samples=EXPLORE, explore_settle_s=0.1, return_settle_s=0.1)
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01)), VertexFeature(),
                      BroydenJacobian(), GainServo(), cfg, tracker=RecordingTracker())
    assert log.failure_reason.startswith("explore/camera: RuntimeError: camera unplugged"), log.failure_reason
    assert plant.stops >= 1


def test_the_feature_reads_the_trackers_cloud_and_the_tracker_is_timed():
    tracker = RecordingTracker()
    feature = CloudCheckingFeature(tracker)
    log, _ = run(tracker, feature=feature)
    assert len(feature.offsets) >= EXPLORE + 1 + len(log.t)  # the exploration's samples and every servo tick
    np.testing.assert_allclose(feature.offsets, MARK, atol=1e-9)
    assert "tracker" in log.latency_ms and np.all(np.isfinite(log.latency_ms["tracker"]))
    table = latency_table(dict(log.latency_ms))
    per_tick = sum(log.latency_ms[k] for k in ("perception", "tracker", "feature", "model", "control"))
    assert table["pipeline"]["p95"] == pytest.approx(np.percentile(per_tick, 95))
    assert "tracker" not in run(None)[0].latency_ms  # no tracker, no column


def test_a_lost_track_gives_zero_commands_and_an_event_never_a_jump():
    start = servo_start_call() + 9  # 9 servo ticks in
    tracker = RecordingTracker(lost=lambda i: start <= i < start + 5)
    log, plant = run(tracker)
    lost = np.isnan(log.s).any(axis=1)
    assert lost.sum() == 5
    np.testing.assert_array_equal(log.u[lost], 0.0)
    assert sum("lost track" in text for _, text in log.events) == 5
    # each lost track starts the tracker over on the next cloud
    assert [i for i, _ in tracker.resets[2:]] == list(range(start + 1, start + 6))
    assert all(np.all(np.isfinite(u)) for u in plant.sent)
    # the tick after the loss starts a new sequence: it holds, its reading the new baseline
    after = np.flatnonzero(lost)[-1] + 1
    assert np.isfinite(log.s[after]).all()
    np.testing.assert_array_equal(log.u[after], 0.0)
    assert sum("tracker restarted" in text for _, text in log.events) == 1
    # then the servo goes on, no larger than the commands before the loss (no catch-up jump)
    assert 0 < np.linalg.norm(log.u[after + 1]) <= np.linalg.norm(log.u[np.flatnonzero(lost)[0] - 1]) + 1e-9
    assert log.failure_reason is None and log.gt_error[-1] < 1e-3
    # a call that lost the track was timed too
    assert np.isfinite(log.latency_ms["tracker"][lost]).all()


def test_a_track_lost_during_the_exploration_is_an_event_naming_the_restart():
    tracker = RecordingTracker(lost=lambda i: i == 3)  # a frame followed between the exploration's readings
    log, _ = run(tracker)
    assert any("exploration: the tracker started over 1 times" in text for _, text in log.events)


def test_a_tracker_that_never_finds_the_object_ends_the_episode_as_bad_frames():
    start = servo_start_call()
    tracker = RecordingTracker(lost=lambda i: i >= start)  # from the servo's first cloud on
    log, plant = run(tracker, max_bad_frames=4)
    assert log.failure_reason == "bad_frames" and len(log.t) == 0
    assert any("servo start" in text for _, text in log.events)
    assert plant.stops >= 1


def test_a_tracker_returning_no_cloud_fails_the_episode_naming_it():
    class Broken(RecordingTracker):
        def __call__(self, cloud):
            return cloud.points

    log, plant = run(Broken())
    assert log.failure_reason.startswith("goal/tracker") and plant.stops >= 1


def test_the_cpd_tracker_runs_in_the_loop():
    log, _ = run(CPDTracker())
    assert log.failure_reason is None and log.gt_error[-1] < 1e-3


def test_a_named_tracker_gets_its_config_its_folder_name_and_is_built():
    plain = resolve("rope-reshape-v0", Method(), 0)
    assert "tracker" not in plain.configs and build(plain, "tracker") is None
    tracked = resolve("rope-reshape-v0", Method(tracker="cpd"), 0, ("tracker.points=120",))
    assert tracked.configs["tracker"].points == 120
    assert tracked.method.name == f"{plain.method.name}+track-cpd"
    assert isinstance(build(tracked, "tracker"), CPDTracker)
    with pytest.raises(ConfigError, match="no tracker stage"):
        resolve("rope-reshape-v0", Method(), 0, ("tracker.points=120",))


def test_a_run_with_a_tracker_keeps_the_goals_path_and_one_without_does_not():
    """goal.keep_path (some 4 MB a frame) is on only with a tracker, where the task has it and does
    not turn it off (cloth-occluded-v0's clean goal); the user's override wins; a task without it
    (the dough's press) resolves as before."""
    for task in ("rope-reshape-v0", "towel-fold-v0", "rope-docking-v0"):
        assert not resolve(task, Method(), 0).configs["task"].goal.keep_path
        assert resolve(task, Method(tracker="graph-tsdf"), 0).configs["task"].goal.keep_path
    off = resolve("towel-fold-v0", Method(tracker="cpd"), 0, ("goal.keep_path=false",))
    assert not off.configs["task"].goal.keep_path
    assert not hasattr(resolve("dough-indent-v0", Method(tracker="cpd"), 0).configs["task"].goal, "keep_path")
    # cloth-occluded-v0 records its goal with the box away: nothing hidden, so no path unless asked
    assert not resolve("cloth-occluded-v0", Method(tracker="graph-tsdf"), 0).configs["task"].goal.keep_path
    on = resolve("cloth-occluded-v0", Method(tracker="graph-tsdf"), 0, ("goal.keep_path=true",))
    assert on.configs["task"].goal.keep_path


def test_a_bench_plan_runs_the_same_method_with_and_without_a_tracker():
    plan = plan_methods(["rope-reshape-v0"], trackers=[None, "cpd"])
    assert [m.tracker for _, m in plan] == [None, "cpd"]
    assert plan[0][1].model == plan[1][1].model


def test_a_bad_cloud_is_a_bad_frame_but_keeps_the_tracker_going():
    start = servo_start_call() + 9
    tracker = RecordingTracker(bad=lambda i: start <= i < start + 3)
    log, _ = run(tracker)
    assert np.isnan(log.s).any(axis=1).sum() == 3
    assert len(tracker.resets) == 2  # no restart: only a lost track starts it over
    assert log.failure_reason is None
