"""URRobot against the in-process ur_rtde fake: a short servo run within the limits, protective and
emergency stops as RobotFault and a stopped episode, the RTDE watchdog on a stale command stream,
dry run, bad config and bad commands, lazy import. One opt-in test drives URSim
(SHAPESERVO_URSIM_HOST=<its IP>, needs ur_rtde; see shapeservo/robots/ur.py)."""

import dataclasses
import os
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from shapeservo.control.gain_servo import GainServo
from shapeservo.errors import BadInput, RobotFault
from shapeservo.loop import LoopConfig, run_episode
from shapeservo.models.broyden import BroydenJacobian
from shapeservo.perception.depth_pipeline import DepthPerception, DepthPerceptionConfig
from shapeservo.robots.safety import Safety, angular_velocity, rotation_vector_rate, turned
from shapeservo.robots.ur import URConfig, URRobot
from shapeservo.tasks import Goal, SuccessConfig
from shapeservo.types import ObjectInfo
from tests.conftest import PlaneCamera, plane_frame
from tests.fake_rtde import (
    HOME_Q,
    HOME_TCP,
    PROTECTIVE_STOP,
    ROBOT_EMERGENCY_STOP,
    SAFEGUARD_STOP,
    FakeController,
    FakeRTDEControl,
    FakeRTDEReceive,
    fake_modules,
)

MOTIONS = ("speedJ", "speedL", "speedStop")
BOX = 0.2  # half-width of the position limits around the start (rad, or m and rad)
LIMIT = {"joint_velocity": (0.3,) * 6, "tool_twist": (0.05,) * 3 + (0.2,) * 3}
START = {"joint_velocity": HOME_Q, "tool_twist": HOME_TCP}


def config(kind: str = "joint_velocity", **overrides) -> URConfig:
    start = np.array(START[kind])
    fields = {"host": "192.168.56.101", "kind": kind, "velocity_limit": LIMIT[kind],
              "position_lower": tuple(start - BOX), "position_upper": tuple(start + BOX), **overrides}
    return URConfig(**fields)


def make_robot(kind: str = "joint_velocity", **overrides) -> tuple[URRobot, FakeController]:
    cfg = config(kind, **overrides)
    controller = FakeController()
    control = FakeRTDEControl(cfg.host, cfg.frequency, controller=controller)
    robot = URRobot(cfg, control, FakeRTDEReceive(cfg.host, cfg.frequency, controller=controller),
                    sleep=controller.advance)
    return robot, controller


def arm_position(controller: FakeController, kind: str) -> np.ndarray:
    return controller.q if kind == "joint_velocity" else controller.tcp


def servo(robot: Safety, target: np.ndarray, ticks: int, dt: float = 0.1, gain: float = 2.0) -> list[np.ndarray]:
    """A proportional controller toward ``target`` through Safety; q after every tick."""
    visited = []
    for _ in range(ticks):
        robot.apply(gain * (target - robot.state().q), dt)
        visited.append(robot.state().q)
    return visited


@pytest.mark.parametrize("kind", ["joint_velocity", "tool_twist"])
def test_a_short_servo_run_sends_only_commands_within_the_limits(kind):
    robot, controller = make_robot(kind)
    space = robot.command_space
    start = arm_position(controller, kind).copy()
    target = start + np.array([0.5, -0.5, 0.1, -0.05, 0.3, 0.0])  # four axes beyond the box
    visited = servo(Safety(robot), target, ticks=50)
    function = "speedJ" if kind == "joint_velocity" else "speedL"
    sent = controller.calls_to(*MOTIONS)
    assert {c.name for c in sent} == {function}
    assert len(sent) == 50 * 50  # one command per 2 ms control period of each 0.1 s tick
    for call in sent:
        velocity, acceleration, period = call.args  # ur_rtde's (qd | xd, acceleration, time)
        assert np.all(np.abs(velocity) <= space.velocity_limit * (1 + 1e-12))
        assert (acceleration, period) == (robot.cfg.acceleration, 1 / 500)
    visited = np.array(visited)
    assert np.all(visited >= space.position_lower - 1e-9) and np.all(visited <= space.position_upper + 1e-9)
    reachable = np.clip(target, space.position_lower, space.position_upper)
    np.testing.assert_allclose(visited[-1], reachable, atol=1e-3)  # it got there: at the goal or the wall
    assert len(controller.calls_to("kickWatchdog")) == len(sent)
    assert controller.events == []  # a steady stream never trips the watchdog
    assert controller.time == pytest.approx(5.0, abs=1e-3)  # each apply returned after its dt


@pytest.mark.parametrize("mode, reason", [(PROTECTIVE_STOP, "protective stop"),
                                          (ROBOT_EMERGENCY_STOP, "emergency stop"),
                                          (SAFEGUARD_STOP, "safeguard stop")])
def test_a_safety_stop_mid_run_raises_robot_fault_and_stop_calls_speed_stop(mode, reason):
    robot, controller = make_robot()
    controller.schedule_stop(at=1.05, mode=mode)
    safe = Safety(robot)
    target = controller.q + 0.1
    with pytest.raises(RobotFault, match=reason):
        servo(safe, target, ticks=50)
    assert 1.05 <= controller.time < 1.1  # the tick that met the stop ended at once
    refused = [c for c in controller.calls_to("speedJ") if c.time >= 1.05]
    assert len(refused) == 1  # the refused command is the last one sent
    q_stopped = controller.q.copy()
    safe.stop()
    assert controller.calls[-1].name == "speedStop" and controller.calls[-1].args == (robot.cfg.deceleration,)
    with pytest.raises(RobotFault, match=reason):
        robot.state()
    np.testing.assert_array_equal(controller.q, q_stopped)


def test_a_stale_command_stream_trips_the_watchdog():
    robot, controller = make_robot(watchdog_hz=10.0)
    controller.advance(1.0)  # the lab opens its camera, reads the goal and the first frame: no watchdog yet
    assert controller.events == [] and not controller.calls_to("setWatchdog")
    robot.apply(np.full(6, 0.1), 0.1)  # the first motion arms it
    assert controller.calls_to("setWatchdog")[0].args == (10.0,)
    assert controller.events == []
    controller.advance(0.05)  # within the 0.1 s watchdog period: still running
    robot.apply(np.full(6, 0.1), 0.1)
    controller.advance(0.11)  # a stalled loop: the arm keeps its last speed until the watchdog trips
    assert [text for _, text in controller.events] == ["watchdog: no command for more than 0.1 s"]
    np.testing.assert_array_equal(controller.joint_velocity, np.zeros(6))
    with pytest.raises(RobotFault, match="control script is not running"):
        robot.apply(np.zeros(6), 0.1)
    with pytest.raises(RobotFault, match="control script is not running"):
        robot.state()
    assert controller.calls_to("speedJ")[-1].time < controller.events[0][0]  # nothing sent after the trip


def test_dry_run_sends_nothing_and_logs_the_commands(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # a dry run never opens a control interface
    robot, controller = make_robot(dry_run=True)
    q0 = controller.q.copy()
    safe = Safety(robot)
    servo(safe, q0 + 0.1, ticks=10)
    # the state is where the arm would be: the measured q plus the commands' integral, so the
    # servo converges on its target without the arm moving (10 ticks of gain 2 at 0.1 s)
    np.testing.assert_allclose(robot.state().q, q0 + 0.1 * (1 - 0.8**10), atol=1e-9)
    safe.stop()
    robot.close()
    assert [c for c in controller.calls if c.interface == "control"] == []
    np.testing.assert_array_equal(controller.q, q0)
    assert len(robot.commands) == 10 and not any(c.sent for c in robot.commands)
    assert robot.commands[0].function == "speedJ"
    np.testing.assert_allclose(robot.commands[0].velocity, 0.2)  # gain 2 x 0.1 rad, within the 0.3 rad/s limit
    assert controller.time == pytest.approx(1.0)  # each apply still takes its dt


def test_the_tool_pose_is_the_tcp_position_and_rotation_vector_as_a_transform():
    robot, _ = make_robot()
    T = robot.tool_pose()
    expected = Rotation.from_rotvec(HOME_TCP[3:]).as_matrix()
    np.testing.assert_allclose(T[:3, :3], expected, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], HOME_TCP[:3])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


@pytest.mark.parametrize("overrides", [
    {"host": ""}, {"host": None}, {"kind": "cartesian_velocity"}, {"dry_run": 1},
    {"acceleration": 0.0}, {"acceleration": float("nan")}, {"deceleration": -1.0},
    {"watchdog_hz": 0.0}, {"watchdog_hz": 1000.0}, {"frequency": 0.0}, {"frequency": 1000.0},
    {"velocity_limit": (0.3,) * 5}, {"velocity_limit": (0.3,) * 5 + (0.0,)},
    {"velocity_limit": (0.3,) * 5 + (float("inf"),)}, {"position_lower": (10.0,) * 6},
    {"position_upper": (float("nan"),) * 6}, {"velocity_limit": ("fast",) * 6},
])
def test_bad_config_values_raise_bad_input(overrides):
    with pytest.raises(BadInput):
        dataclasses.replace(config(), **overrides)


def test_a_tool_twist_robot_needs_its_workspace_box():
    with pytest.raises(BadInput, match="workspace box"):
        URConfig(host="ur", kind="tool_twist")
    space = URConfig(host="ur").command_space()  # joints default to +-2 pi and 0.5 rad/s
    assert space.kind == "joint_velocity" and np.all(space.position_upper == 2 * np.pi)


@pytest.mark.parametrize("u", [[np.nan] * 6, [0.1, 0.1, np.inf, 0.1, 0.1, 0.1], [0.1] * 5, "fast",
                               [0.31, 0, 0, 0, 0, 0]])
def test_a_bad_command_never_reaches_the_arm(u):
    robot, controller = make_robot()
    with pytest.raises(BadInput):
        robot.apply(u, 0.1)
    assert controller.calls_to(*MOTIONS) == []
    Safety(robot).apply(u, 0.1)  # Safety sends zero (or saturates), never what it was given
    for call in controller.calls_to("speedJ"):
        assert np.all(np.isfinite(call.args[0])) and np.all(np.abs(call.args[0]) <= 0.3)


def test_a_command_leaving_the_position_limits_is_cut_at_them_over_the_tick_and_the_coast_after_it():
    robot, controller = make_robot(watchdog_hz=10.0)
    upper = robot.command_space.position_upper
    controller.q = upper - 0.01
    robot.apply(np.full(6, 0.3), 0.1)  # would go 0.02 past the limit in its 0.1 s
    np.testing.assert_allclose(controller.calls_to("speedJ")[0].args[0], 0.05)  # 1 cm over 0.1 + 0.1 s
    np.testing.assert_allclose(controller.q, upper - 0.005)
    controller.advance(0.1)  # the arm goes on at its last speed until the next command or the watchdog,
    # which trips 0.1 s after the last period's kick, one 2 ms period before the end of this wait
    assert np.all(controller.q <= upper + 1e-12) and np.all(controller.q >= upper - 0.05 * 0.002 - 1e-12)
    assert [text for _, text in controller.events] == ["watchdog: no command for more than 0.1 s"]


@pytest.mark.parametrize("dt", [0.0031, 0.0005, 0.1])
def test_the_limits_hold_over_the_whole_control_periods_streamed(dt):
    # the review's case: 0.0031 s streams two 2 ms periods, 0.0005 s one; the limits held over dt only
    robot, controller = make_robot(watchdog_hz=10.0)
    upper = robot.command_space.position_upper
    controller.q = upper - 1e-4
    safe = Safety(robot)
    sent = safe.apply(np.full(6, 10.0), dt)
    periods = max(1, round(dt * 500))
    assert len(controller.calls_to("speedJ")) == periods
    assert np.all(controller.q <= upper + 1e-12)
    controller.advance(0.1)  # and the coast until the watchdog
    assert np.all(controller.q <= upper + 1e-12)
    assert np.all(sent <= robot.command_space.velocity_limit)
    assert robot.commands[0].dt == pytest.approx(periods / 500)


def test_a_tool_spin_keeps_every_rotation_component_in_its_box():
    # the review's case: a spin about the base's z at the tests' TCP (|r| = 2 rad) drove rx 0.11 rad
    # out of its box when the limits read r as moving at w; here each tick asks for the rate of r
    # that such a spin gives, the fake turns the pose exactly and the arm coasts 50 ms on each
    # command while the loop reads its frame
    robot, controller = make_robot("tool_twist")
    space = robot.command_space
    safe = Safety(robot)
    for _ in range(40):
        r = robot.state().q[3:]
        safe.apply(np.r_[0.0, 0.0, 0.0, rotation_vector_rate(r) @ np.array([0.0, 0.0, 0.2])], 0.1)
        sent = controller.calls_to("speedL")[-1].args[0]  # the twist ur_rtde got
        assert np.all(np.abs(sent) <= space.velocity_limit * (1 + 1e-12))
        controller.advance(0.05)
        assert np.all(controller.tcp >= space.position_lower - 1e-9)
        assert np.all(controller.tcp <= space.position_upper + 1e-9)
    assert any(e.kind == "workspace_limited" for e in safe.events)


def test_safety_s_own_commands_are_never_refused_by_the_arm():
    # the second review's case: Safety scaled a rate so that |w| met its limit, the arm's own check
    # found it 2.8e-17 over and raised BadInput (51 of 300 such commands; every one on a real arm,
    # whose pose moves on between the two readings)
    tcp = np.array(HOME_TCP)
    robot, controller = make_robot("tool_twist", velocity_limit=(0.05,) * 3 + (0.2,) * 3,
                                   position_lower=tuple(np.r_[tcp[:3] - 0.2, tcp[3:] - 3.3]),
                                   position_upper=tuple(np.r_[tcp[:3] + 0.2, tcp[3:] + 3.3]))
    safe = Safety(robot)
    rng = np.random.default_rng(7)
    safe.apply(np.array([0.0, 0.0, 0.0, 0.2133, 0.4590, 0.0872]), 0.1)  # the review's command
    for _ in range(100):
        safe.apply(np.r_[rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.5, 0.5, 3)], 0.1)
        controller.advance(0.002)  # the pose moves on between Safety's reading and the arm's
    for call in controller.calls_to("speedL"):
        assert np.all(np.abs(call.args[0]) <= robot.command_space.velocity_limit * (1 + 1e-9))
    assert any(e.kind == "velocity_saturated" for e in safe.events)


def test_the_limit_audit_measures_the_angular_velocity_the_arm_turns_at():
    from shapeservo.robots.audit import LimitAudit
    tcp = np.array(HOME_TCP)
    robot, controller = make_robot("tool_twist", position_lower=tuple(np.r_[tcp[:3] - 0.2, -np.pi, -np.pi, -np.pi]),
                                   position_upper=tuple(np.r_[tcp[:3] + 0.2, np.pi, np.pi, np.pi]))
    r = np.array([0.0, 0.0, 1.0])
    controller.tcp = np.r_[tcp[:3], r]
    audit = LimitAudit(robot)
    rate = np.array([0.2, 0.2, 0.0])  # within the rates' limit; J_l(r) turns it into w = (0.08, 0.26, 0)
    audit.apply(np.r_[0.0, 0.0, 0.0, rate], 0.1)  # no Safety above it: the audit sees w over its limit
    sent = np.abs(controller.calls_to("speedL")[-1].args[0])
    np.testing.assert_array_less(sent, 0.2 * (1 + 1e-9))  # which the arm cut
    assert audit.max_velocity_ratio == pytest.approx(np.max(np.abs(angular_velocity(r, rate))) / 0.2)
    assert audit.max_velocity_ratio > 1.25 and not audit.within_limits


def test_a_tool_twist_command_is_the_rate_of_the_pose_and_speedl_gets_the_twist_that_gives_it():
    robot, controller = make_robot("tool_twist")
    r0 = controller.tcp[3:].copy()
    rate = np.array([0.02, -0.03, 0.04])
    robot.apply(np.r_[0.01, 0.0, 0.0, rate], 0.1)
    twist = np.array(controller.calls_to("speedL")[0].args[0])
    np.testing.assert_allclose(twist[3:], angular_velocity(r0, rate))
    np.testing.assert_allclose(controller.tcp[3:], r0 + rate * 0.1, atol=2e-4)  # to first order: it moved so
    np.testing.assert_allclose(controller.tcp[3:], turned(r0, twist[3:], 0.1), atol=1e-12)


def test_a_lost_connection_raises_robot_fault():
    robot, controller = make_robot()
    robot._receive.disconnect()
    with pytest.raises(RobotFault, match="connection is lost"):
        robot.state()
    assert controller.calls_to(*MOTIONS) == []


def test_the_interfaces_are_imported_lazily_and_opened_to_the_host(monkeypatch):
    controller = FakeController()
    for name, module in fake_modules(controller).items():
        monkeypatch.setitem(sys.modules, name, module)
    robot = URRobot(config("tool_twist", frequency=125.0))
    assert robot._control.hostname == robot._receive.hostname == "192.168.56.101"
    assert robot._control.frequency == 125.0
    robot.apply(np.array([0.01, 0, 0, 0, 0, 0]), 0.1)
    assert len(controller.calls_to("speedL")) == round(0.1 * 125)
    robot.close()
    assert [c.name for c in controller.calls[-4:]] == ["speedStop", "stopScript", "disconnect", "disconnect"]


def test_without_ur_rtde_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_receive", None)
    with pytest.raises(ImportError, match=r"pip install 'shapeservo\[hardware\]'"):
        URRobot(config())


class VertexFeature:
    """s = the task's ground-truth vertices, stacked (an oracle for loop tests)."""

    dim, point_dim, unit = 24, 3, "m"

    def reset(self, info):
        pass

    def fit(self, percepts):
        pass

    def __call__(self, percept):
        return np.asarray(percept.gt_vertices).ravel()


class URPlantTask:
    """A Task around a URRobot on the fake: 8 'object' vertices that move linearly with the joints."""

    def __init__(self, robot: URRobot, controller: FakeController, seed: int = 7) -> None:
        rng = np.random.default_rng(seed)
        self.config = None
        self.robot, self.controller = robot, controller
        self.camera = PlaneCamera(clock=controller)
        self.success = SuccessConfig(tolerance=1e-4, hold_s=0.5, max_time_s=5.0)
        self.object_info = ObjectInfo(kind="plane")
        self.q_start = controller.q.copy()
        self.J = rng.normal(size=(24, 6)) * 0.1
        q_goal = self.q_start + rng.uniform(-0.05, 0.05, size=6)
        self.goal = Goal(frame=plane_frame(), vertices=self.vertices(q_goal), q=q_goal)

    def vertices(self, q: np.ndarray) -> np.ndarray:
        return (self.J @ (q - self.q_start)).reshape(-1, 3) + np.arange(8)[:, None] * [0.05, 0, 0]

    def ground_truth(self) -> np.ndarray:
        return self.vertices(self.controller.q)

    def reset(self) -> None:
        pass  # the arm starts where it is

    def close(self) -> None:
        pass


class StopDuringServo:
    """A fault hook: a protective stop ``after_s`` into the servo phase."""

    def __init__(self, controller: FakeController, after_s: float) -> None:
        self.controller, self.after_s = controller, after_s

    def arm(self, t0: float) -> None:
        self.controller.schedule_stop(t0 + self.after_s, PROTECTIVE_STOP)


def test_a_protective_stop_stops_the_episode_with_a_robot_fault():
    robot, controller = make_robot(frequency=100.0)
    task = URPlantTask(robot, controller)
    cfg = LoopConfig(explore_samples=8, explore_settle_s=0.1, return_settle_s=0.1, min_time_s=4.0,
                     max_feature_jump_m=None, watchdog_s=None)
    log = run_episode(task, DepthPerception(DepthPerceptionConfig(num_points=256, voxel=0.01)), VertexFeature(),
                      BroydenJacobian(), GainServo(), cfg, faults=StopDuringServo(controller, 0.55))
    assert log.failure_reason.startswith("robot_fault: ") and "protective stop" in log.failure_reason
    assert 0 < len(log.t) and log.t[-1] <= 0.55  # the rows end at the stop
    assert np.all(np.abs(log.u) <= robot.command_space.velocity_limit)
    assert controller.calls[-1].name == "speedStop"  # the loop stopped the robot after the fault
    assert [text for _, text in controller.events] == [f"safety mode {PROTECTIVE_STOP}"]


URSIM_HOST = os.environ.get("SHAPESERVO_URSIM_HOST")


@pytest.mark.skipif(URSIM_HOST is None, reason="set SHAPESERVO_URSIM_HOST to a running URSim's IP")
def test_ursim_a_short_joint_motion():
    pytest.importorskip("rtde_control")
    robot = URRobot(URConfig(host=URSIM_HOST, velocity_limit=(0.1,) * 6))
    try:
        q0 = robot.state().q
        with Safety(robot) as safe:
            for _ in range(10):
                safe.apply(np.array([0.05, 0, 0, 0, 0, 0]), 0.1)
        q1 = robot.state().q
    finally:
        robot.close()
    assert 0.02 < q1[0] - q0[0] < 0.08  # about 0.05 rad on the base joint


def test_a_refused_watchdog_stops_the_first_motion_and_a_failed_control_link_closes_the_receive_one(monkeypatch):
    robot, controller = make_robot()
    monkeypatch.setattr(robot._control, "setWatchdog", lambda hz: False)
    with pytest.raises(RobotFault, match=r"setWatchdog\(10.0\) refused"):
        robot.apply(np.zeros(6), 0.1)
    assert not controller.calls_to("speedJ")  # nothing moved
    link = FakeController()
    modules = fake_modules(link)

    def unreachable(host, frequency):
        raise RuntimeError("no route to host")

    modules["rtde_control"].RTDEControlInterface = unreachable
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    with pytest.raises(RobotFault, match="cannot open RTDEControlInterface"):
        URRobot(config("joint_velocity"))
    assert [(c.interface, c.name) for c in link.calls_to("disconnect")] == [("receive", "disconnect")]
