"""Session recording (``run --record``) and open-loop replay (``shapeservo replay``): a simulated
episode replayed with its own stages reads the same features; the bag holds what the loop saw, in
order; bad recordings give typed errors naming the file and the topic."""

import dataclasses
import itertools
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from shapeservo.bench.runner import keep_beside_recording, run_dir, run_one
from shapeservo.builder import Method, recorded, resolve
from shapeservo.errors import BadInput, ConfigError, CorruptFile, PlanFailed, SingularJacobian
from shapeservo.recording import FRAMES_TOPIC, RUN_TOPIC, SESSION, Session, read_session
from shapeservo.replay import goal_frames, max_abs_difference, replay, summary, write
from shapeservo.robots.rosbag import BagWriter, read_texts
from tests.conftest import SMALL_SIM

pytestmark = pytest.mark.sim

EXPLORE = 8
LABELS = ("left_x", "left_y", "left_z", "right_x", "right_y", "right_z")
SETTINGS = (*SMALL_SIM, f"loop.explore_samples={EXPLORE}", "success.max_time_s=4.0", "loop.min_time_s=3.0",
            "model.step=0.4")


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> tuple[Path, Path, dict]:
    """A recorded rope-reshape episode: (the --record folder, its results folder, its metrics)."""
    root = tmp_path_factory.mktemp("session")
    run = resolve("rope-reshape-v0", Method("broyden", "rope-curve", "gain-servo"), 5, SETTINGS)
    metrics = run_one(run, root / "out", record=root / "rec")
    return root / "rec", run_dir(root / "out", run), metrics


def test_a_replay_with_the_recorded_stages_reads_the_live_features(session, tmp_path):
    rec, results, metrics = session
    live = np.load(results / "trajectory.npz")
    result = replay(rec / SESSION)
    assert result.run.method.name == "broyden+rope-curve+gain-servo" and result.run.seed == 5
    assert result.s.shape == live["s"].shape and len(result.s) > 20
    assert np.array_equal(result.s, live["s"])  # 64FC1 depth, exact stamps and poses: bit for bit
    assert np.array_equal(result.s_goal, live["s_goal"])
    assert np.array_equal(result.t, live["t"]) and np.array_equal(result.u, live["u"])
    assert np.array_equal(result.q, live["q"])
    # broyden learns online from the recorded motions; its one-tick prediction is finite after the first tick
    assert np.isfinite(result.model_error[1:]).mean() > 0.9
    brief = summary(result)
    assert brief["ticks"] == len(live["t"]) and brief["bad_servo_frames"] == 0
    assert set(brief["latency_ms"]) == {"perception", "feature", "model"}
    out = write(result, tmp_path / "replay")
    assert {p.name for p in out.iterdir()} == {"trajectory.npz", "replay.json", "features.png"}
    assert json.loads((out / "replay.json").read_text())["method"] == "broyden+rope-curve+gain-servo"
    assert json.loads((rec / "metrics.json").read_text())["success"] == metrics["success"]
    assert max_abs_difference(result, rec / "trajectory.npz") == 0.0  # run --record's copy of the live s


def test_the_bag_holds_every_capture_in_the_loops_order(session):
    rec, results, _ = session
    s = read_session(rec / SESSION)
    roles = [f.role for f in s.frames]
    assert roles[: EXPLORE + 1] == ["explore"] * (EXPLORE + 1)  # the start, then each sample, all readable
    assert roles[EXPLORE + 1] == "servo start" and set(roles[EXPLORE + 2:]) <= {"servo"}
    assert roles.count("servo") == len(s.tick_t) - 1  # the first tick reads the servo start's frame
    stamps = [f.stamp for f in s.frames]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert s.labels == LABELS and s.tick_q.shape == s.tick_u.shape == (len(s.tick_t), 6)
    assert s.run["task"] == s.object_info.task == "rope-reshape-v0" and s.object_info.kind == "rope"
    # the servo frames' robot clock is their tick's
    servo_clocks = [f.clock for f in s.frames if f.role == "servo"]
    assert np.allclose(servo_clocks, s.tick_t[1:], atol=1e-9)


def test_another_stage_on_the_same_frames_and_a_recorded_stage_keeps_its_config(session):
    rec, _, _ = session
    s = read_session(rec / SESSION)
    same = recorded(s.run, Method())
    assert same.configs["model"].step == 0.4  # the recorded --set
    other = recorded(s.run, Method(model="linear"))
    assert other.method.model == "linear" and other.configs["feature"] == same.configs["feature"]
    assert recorded(s.run, Method(tracker="cpd")).method.tracker == "cpd"
    assert recorded(s.run, Method(tracker="none")).method.tracker is None
    with pytest.raises(ConfigError, match="a replay runs only the"):
        recorded(s.run, Method(), ("object.length=1.0",))
    result = replay(rec / SESSION, Method(model="linear"))
    assert np.abs(result.s - replay(rec / SESSION).s).max() < 1e-12  # the features do not depend on the model


def test_a_stage_named_anew_in_a_replay_takes_the_tasks_settings_of_it():
    """A replay's new stage is configured as ``resolve`` would configure it on the recorded task:
    its defaults, then the task's ``stage_overrides`` of it (cloth-occluded-v0's fpfh-pca: 10
    components), then the replay's overrides."""
    run = resolve("cloth-occluded-v0", Method(feature="oracle-vertices"), 0).as_dict()
    fresh = recorded(run, Method(feature="fpfh-pca"))
    assert fresh.configs["feature"].components == 10
    assert recorded(run, Method(feature="fpfh-pca"), ("feature.components=20",)).configs["feature"].components == 20
    assert recorded(resolve("sheet-bend-v0", Method(feature="oracle-vertices"), 0).as_dict(),
                    Method(feature="fpfh-pca")).configs["feature"].components == 30
    del run["config"]["perception"]["seed"]  # a recording that lacks a stage's setting replays no default for it
    with pytest.raises(ConfigError, match=r"missing field\(s\) \['perception.seed'\]"):
        recorded(run, Method())


def _copy(rec: Path, tmp_path: Path) -> tuple[Path, Path]:
    bag = tmp_path / SESSION
    shutil.copytree(rec / SESSION, bag)
    return bag, next(bag.glob("*.mcap"))


def test_a_truncated_recording_is_a_corrupt_file_naming_it(session, tmp_path):
    bag, data = _copy(session[0], tmp_path)
    os.truncate(data, data.stat().st_size // 2)
    with pytest.raises(CorruptFile, match=str(bag)):
        replay(bag)


def test_a_bag_without_the_sessions_topics_names_the_missing_one(session, tmp_path):
    bag = tmp_path / "plain"
    with BagWriter(bag) as writer:
        writer.write_text("/other", 0.0, "{}")
    with pytest.raises(BadInput, match=f"no topic '{RUN_TOPIC}'"):
        read_session(bag)
    with pytest.raises(CorruptFile, match="format"):
        _session_with(tmp_path / "old", session[0], lambda header: {**header, "format": 0})
    with pytest.raises(CorruptFile, match="incomplete run description"):
        _session_with(tmp_path / "broken", session[0], lambda header: {k: v for k, v in header.items()
                                                                        if k != "object_info"})
    with pytest.raises(CorruptFile, match="q must be 6 finite numbers"):
        _session_with(tmp_path / "short", session[0], lambda header: header)  # its one entry has q (1,)


def _session_with(path: Path, rec: Path, change, q=(0.0,)) -> Session:
    """A bag with the recorded session's run description changed and one frames entry whose robot
    coordinate is ``q``, read back."""
    header = json.loads(read_texts(rec / SESSION, RUN_TOPIC)[0])
    with BagWriter(path) as writer:
        writer.write_text(RUN_TOPIC, 0.0, json.dumps(change(header)))
        writer.write_text(FRAMES_TOPIC, 0.0, json.dumps({"stamp": 0.0, "pose": np.eye(4).tolist(), "role": "explore",
                                                         "q": list(q), "clock": 0.0, "refused": None,
                                                         "repeat": False}))
    return read_session(path)


def test_a_format_1_bag_has_a_goal_without_a_path_and_format_2_lists_it(session, tmp_path):
    """Bags recorded before goal paths were kept (format 1) read with an empty path; from format 2
    on the path is listed (empty without a tracker, which keeps none)."""
    def old(header):
        goal = {k: v for k, v in header["goal"].items() if k != "path"}
        return {**header, "format": 1, "goal": goal}
    assert _session_with(tmp_path / "v1", session[0], old, q=[0.0] * 6).goal["path"] == []
    listed = {"stamp": 0.5, "pose": np.eye(4).tolist()}  # the first bags with paths said format 1
    with_path = _session_with(tmp_path / "v1p", session[0], lambda header: {
        **old(header), "goal": {**header["goal"], "path": [listed]}}, q=[0.0] * 6)
    assert [f["stamp"] for f in with_path.goal["path"]] == [0.5]
    assert read_session(session[0] / SESSION).goal["path"] == []
    with pytest.raises(CorruptFile, match="incomplete run description"):
        _session_with(tmp_path / "v2", session[0], lambda header: {**old(header), "format": 2}, q=[0.0] * 6)


def test_a_tracked_session_holds_the_frames_the_tracker_followed_and_replays_exactly(tmp_path):
    """With a tracker the task keeps its goal's path (goal.keep_path): the bag holds those frames
    before the goal's, and the replay tracks them again into the live goal feature."""
    run = resolve("rope-reshape-v0", Method("broyden", "rope-curve", "gain-servo", tracker="cpd"), 5, SETTINGS)
    assert run.configs["task"].goal.keep_path
    run_one(run, tmp_path / "out", record=tmp_path / "rec")
    session = read_session(tmp_path / "rec" / SESSION)
    roles = [f.role for f in session.frames]
    assert roles.count("explore") == EXPLORE + 1 and roles.count("follow") > EXPLORE
    assert "follow" not in roles[roles.index("servo start"):]
    stamps = [f["stamp"] for f in session.goal["path"]] + [session.goal["stamp"]]
    assert len(stamps) > 10 and np.all(np.diff(stamps) > 0)  # the goal's motion, tick by tick, then its frame
    assert stamps[0] == session.frames[0].stamp  # from the start, where the exploration's first frame is taken
    result = replay(tmp_path / "rec" / SESSION)  # the followed frames tracked again: the same features
    assert len(result.s) > 20 and max_abs_difference(result, tmp_path / "rec" / "trajectory.npz") == 0.0
    assert np.array_equal(result.s_goal, np.load(run_dir(tmp_path / "out", run) / "trajectory.npz")["s_goal"])
    # a goal's stream with fewer frames than its run description lists, or other ones, is a corrupt file
    goal = session.goal
    longer = dataclasses.replace(session, goal={**goal, "stamp": goal["stamp"] + 1.0, "path": [*goal["path"], goal]})
    with pytest.raises(CorruptFile, match=f"the goal's stream ends after {len(stamps)} of the {len(stamps) + 1}"):
        goal_frames(longer, keep_path=True)
    shifted = dataclasses.replace(session, goal={**goal, "path": goal["path"][1:]})
    with pytest.raises(CorruptFile, match="frame 0 of the goal's stream is stamped"):
        goal_frames(shifted, keep_path=False)
    path, frame = goal_frames(session, keep_path=False)  # read past, not kept: a replay without a tracker
    assert path == [] and frame.stamp == goal["stamp"]
    path, frame = goal_frames(session, keep_path=True)
    assert [f.stamp for f in path] == stamps[:-1] and frame.stamp == stamps[-1]


def test_frames_the_loops_gate_refused_are_bad_frames_in_the_replay_too(tmp_path):
    """A frozen camera (the loop's frame gate refuses its repeats) recorded and replayed alike."""
    run = resolve("rope-reshape-v0", Method("broyden", "rope-curve", "gain-servo"), 3,
                  (*SETTINGS, "faults.freeze_prob=0.3"))
    run_one(run, tmp_path / "out", record=tmp_path / "rec")
    s = read_session(tmp_path / "rec" / SESSION)
    refused = [f for f in s.frames if f.refused is not None]
    assert refused and all("not newer" in f.refused and f.repeat for f in refused)
    result = replay(tmp_path / "rec" / SESSION)
    assert max_abs_difference(result, tmp_path / "rec" / "trajectory.npz") == 0.0
    assert sum("not newer" in text for _, text in result.events) == len(refused)


def test_only_the_replayed_stages_settings_may_change(session):
    with pytest.raises(ConfigError, match="a replay runs only the"):
        replay(session[0] / SESSION, overrides=("faults.drop_prob=0.5",))


def test_the_cli_replays_the_record_folder_or_the_bags_file_alike(session, tmp_path):
    from click.testing import CliRunner

    from shapeservo.cli import cli

    rec = session[0]
    for target in (rec, next((rec / SESSION).glob("*.mcap"))):
        result = CliRunner().invoke(cli, ["replay", str(target), "--out", str(tmp_path / target.name)])
        assert result.exit_code == 0, result.output
        assert '"max_abs_diff_to_live_s": 0.0' in result.output  # the live trajectory beside the bag found


class _PairStages:
    """The replay's stages, as far as ``_online`` reads them: a model keeping its pairs, whose
    Jacobian (ds = 10 du along the first axis) raises ``refusal`` at tick 6's state."""

    def __init__(self, refusal: type[Exception] = SingularJacobian) -> None:
        self.pairs: list[tuple[np.ndarray, np.ndarray]] = []
        self.model = self
        self.refusal = refusal

    def observe(self, s, q, ds, du) -> None:
        self.pairs.append((ds, du))

    def jacobian(self, s, q):
        if np.isclose(q[0], 0.018):
            raise self.refusal("at tick 6")
        return np.array([[10.0, 0.0]])

    def timed(self, name, fn, *args, **kwargs):
        return fn(*args, **kwargs)


def test_the_replay_sums_slow_ticks_and_rides_through_refused_predictions_as_the_loop():
    """3 mm ticks, a bad third tick: with learn_min_motion 5 mm the replayed model gets the secants
    from tick 3 to 5 and 5 to 7; with 0 one pair per readable consecutive pair (ticks 1, 4-7). A
    Jacobian refused with any typed error leaves that tick's prediction out, as in the loop."""
    from types import SimpleNamespace

    from shapeservo.loop import MotionSum
    from shapeservo.replay import _learn_min_motion, _online

    q = np.array([[0.003 * k, 0.0] for k in range(8)])
    s = q[:, :1] * 10.0
    s[2] = np.nan
    s[4, 0] += 0.01  # tick 4 off the model's prediction by 1 cm, tick 5 back on it
    cases = [(0.005, [(3, 5), (5, 7)]), (0.0, [(0, 1), (3, 4), (4, 5), (5, 6), (6, 7)])]
    refusals = [(SingularJacobian, "model: at tick 6"), (PlanFailed, "model: at tick 6"),
                (ValueError, "model: ValueError: at tick 6")]  # a fault in the model: StageFailed, as in the loop
    for (threshold, pairs), (refusal, text) in itertools.product(cases, refusals):
        stages, events = _PairStages(refusal), []
        error = _online(stages, np.arange(8.0), s, q, events, MotionSum(threshold))
        np.testing.assert_allclose([du for _, du in stages.pairs], [q[b] - q[a] for a, b in pairs])
        np.testing.assert_allclose([ds for ds, _ in stages.pairs], [s[b] - s[a] for a, b in pairs])
        # predicted where tick and tick before are readable and J exists (not at 7, from tick 6's state)
        np.testing.assert_allclose(error, [np.nan, 0, np.nan, np.nan, 0.01, 0.01, 0, np.nan], atol=1e-12)
        assert events == [(7.0, text)]
    assert _learn_min_motion(SimpleNamespace(run={"config": {"loop": {"learn_min_motion": 0.002}}})) == 0.002
    assert _learn_min_motion(SimpleNamespace(run={"config": {"loop": {}}})) == 0.0  # recorded before it existed
    for bad in (-1, float("inf"), "1"):
        with pytest.raises(CorruptFile, match="learn_min_motion"):
            _learn_min_motion(SimpleNamespace(run={"config": {"loop": {"learn_min_motion": bad}}}))
    for config in ({}, [("loop", {})], {"loop": None}):
        with pytest.raises(CorruptFile, match="no loop settings"):
            _learn_min_motion(SimpleNamespace(run={"config": config}))


def test_run_record_into_the_runs_own_folder_keeps_its_files_and_copies_nothing(tmp_path):
    results, record = tmp_path / "results", tmp_path / "rec"
    results.mkdir(), record.mkdir()
    (results / "trajectory.npz").write_bytes(b"live")
    (results / "metrics.json").write_text("written atomically by the run\n")
    keep_beside_recording(results, {"success": True}, results)  # the same folder: shutil would raise SameFileError
    assert (results / "metrics.json").read_text() == "written atomically by the run\n"
    assert (results / "trajectory.npz").read_bytes() == b"live"
    keep_beside_recording(tmp_path / "results" / ".." / "results", {"success": True}, results)  # spelt otherwise
    assert (results / "metrics.json").read_text() == "written atomically by the run\n"
    keep_beside_recording(record, {"success": True}, results)
    assert json.loads((record / "metrics.json").read_text()) == {"success": True}
    assert (record / "trajectory.npz").read_bytes() == b"live"
    keep_beside_recording(tmp_path, {"success": False}, None)  # no results folder: the metrics alone
    assert json.loads((tmp_path / "metrics.json").read_text()) == {"success": False}
    assert not (tmp_path / "trajectory.npz").exists()
