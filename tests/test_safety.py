"""Safety never exceeds its velocity, workspace and separation limits, whatever it is asked (hypothesis);
bad input and bad states give zero and an event; the watchdog stops a robot nobody commands."""

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput
from shapeservo.robots.safety import Safety, angular_velocity, rotation_vector_rate, safe_command, turned
from shapeservo.types import CommandSpace, RobotState

LOWER, UPPER = np.array([-0.5, -0.3, 0.4] * 2), np.array([0.5, 0.3, 1.0] * 2)
LIMIT = np.array([0.1, 0.2, 0.05, 0.1, 0.15, 0.08])
SPACE = CommandSpace("cartesian_velocity", tuple("abcdef"), LIMIT, LOWER, UPPER)
SPACE_SEP = CommandSpace("cartesian_velocity", tuple("abcdef"), LIMIT, LOWER, UPPER, max_separation=0.5)
# a tool twist: a position and a rotation vector (a UR's getActualTCPPose) about |r| = 2 rad, which a
# base-frame angular velocity turns at J_l(r)^-1 w; the arm coasts 0.1 s on a command
TCP = np.array([0.4, -0.1, 0.3, 0.1, 2.0, 0.0])
TWIST = CommandSpace("tool_twist", ("x", "y", "z", "rx", "ry", "rz"), np.array([0.05] * 3 + [0.25] * 3),
                     TCP - 0.2, TCP + 0.2, rotation_axes=(3, 4, 5), coast_s=0.1)
anything = st.floats(allow_nan=True, allow_infinity=True, width=64)
spaces = st.sampled_from([SPACE, SPACE_SEP])
dts = st.floats(1e-3, 1.0)
# a point anywhere in the box or up to 20% of its size outside; a target leading it by up to 3 cm
fractions = arrays(np.float64, 6, elements=st.floats(-0.2, 1.2))
leads = st.one_of(st.none(), arrays(np.float64, 6, elements=st.floats(-0.03, 0.03)))


def check_invariants(sent, p, dt, space):
    """Everything Safety promises about ``sent`` (6,) from targets ``p`` (6,) over ``dt`` (the
    positions over dt + coast_s)."""
    assert np.all(np.isfinite(sent))
    assert np.all(np.abs(sent) <= space.velocity_limit)
    nxt = p + sent * (dt + space.coast_s)
    lo, hi = space.position_lower, space.position_upper
    inside = (p >= lo) & (p <= hi)
    assert np.all((nxt >= lo - 1e-12)[inside]) and np.all((nxt <= hi + 1e-12)[inside])
    below, above = p < lo, p > hi
    assert np.all(nxt[below] >= p[below]) and np.all(nxt[below] <= hi[below])
    assert np.all(nxt[above] <= p[above]) and np.all(nxt[above] >= lo[above])
    if space.max_separation is not None:
        before = np.linalg.norm(p[:3] - p[3:])
        assert np.linalg.norm(nxt[:3] - nxt[3:]) <= max(space.max_separation, before) + 1e-9


@settings(max_examples=300, deadline=None)
@given(u=arrays(np.float64, 6, elements=anything), frac=fractions, lead=leads, space=spaces, dt=dts)
def test_limits_hold_for_any_command_and_state(u, frac, lead, space, dt):
    q = LOWER + frac * (UPPER - LOWER)
    q_target = None if lead is None else q + lead
    sent, _ = safe_command(u, q, dt, space, q_target=q_target)
    check_invariants(sent, q if q_target is None else q_target, dt, space)


@settings(max_examples=300, deadline=None)
@given(u=arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)), frac=fractions, lead=leads, dt=dts)
def test_separation_never_grows_beyond_the_limit(u, frac, lead, dt):
    # commands inside the velocity limits moving the points apart or together: the limit is what acts
    q = LOWER + frac * (UPPER - LOWER)
    q_target = None if lead is None else q + lead
    sent, kinds = safe_command(u, q, dt, SPACE_SEP, q_target=q_target)
    p = q if q_target is None else q_target
    check_invariants(sent, p, dt, SPACE_SEP)
    if "separation_limited" not in kinds:
        free, _ = safe_command(u, q, dt, SPACE, q_target=q_target)
        assert np.array_equal(sent, free)


@settings(max_examples=300, deadline=None)
@given(u=arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)),
       q=arrays(np.float64, 6, elements=st.one_of(st.floats(-2.0, 2.0), st.just(np.nan), st.just(np.inf))),
       lead=leads, space=spaces, dt=dts)
def test_non_finite_states_give_zero_and_finite_ones_keep_the_limits(u, q, lead, space, dt):
    q_target = None if lead is None else q + lead
    sent, kinds = safe_command(u, q, dt, space, q_target=q_target)
    p = q if q_target is None else q_target
    if np.all(np.isfinite(q)) and np.all(np.isfinite(p)):
        check_invariants(sent, p, dt, space)
    else:
        assert np.array_equal(sent, np.zeros(6)) and kinds == ["non_finite_state"]


garbage = st.one_of(
    st.text(max_size=8), st.none(), st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
    st.lists(st.lists(st.floats(-1, 1), max_size=3), max_size=6),  # ragged or mis-shaped
    st.lists(st.integers(-(10**400), 10**400), min_size=6, max_size=6),  # ints beyond int64 and float
    st.lists(st.one_of(st.booleans(), st.complex_numbers()), min_size=6, max_size=6),
    arrays(np.float64, st.integers(0, 8)).filter(lambda a: a.shape != (6,)),
)


@settings(max_examples=300, deadline=None)
@given(u=garbage, dt=dts)
def test_any_bad_command_is_zero_and_an_event_never_an_exception(u, dt):
    q = 0.5 * (LOWER + UPPER)
    sent, kinds = safe_command(u, q, dt, SPACE_SEP)
    if kinds == ["non_finite_or_bad_shape"]:
        assert np.array_equal(sent, np.zeros(6))
    else:  # six int64 are a good command
        assert isinstance(u, list) and all(isinstance(x, int) and abs(x) < 2**63 for x in u)
        check_invariants(sent, q, dt, SPACE_SEP)


class FakeRobot:
    """Records commands and stops; ``apply`` advances a fake clock and may sleep (real seconds)."""

    def __init__(self, q=(0.0, 0.0, 0.7, 0.2, 0.0, 0.7), q_target=None, apply_s=0.0):
        self.command_space = SPACE_SEP
        self.q = np.array(q, dtype=float)
        self.q_target = q_target
        self.stamp = 1.5
        self.apply_s = apply_s
        self.sent: list[np.ndarray] = []
        self.stops = 0
        self.in_apply = False
        self.overlaps = 0
        self.now = 0.0

    def clock(self):
        return self.now

    def state(self):
        return RobotState(self.q, self.stamp, q_target=self.q_target)

    def apply(self, u, dt):
        self.in_apply = True
        time.sleep(self.apply_s)
        self.sent.append(np.array(u))
        self.in_apply = False

    def stop(self):
        self.overlaps += self.in_apply
        self.stops += 1


def test_non_finite_and_wrong_shape_become_zero_and_an_event():
    robot = FakeRobot()
    safety = Safety(robot)
    for u in ([np.nan, 0, 0, 0, 0, 0], np.zeros(5), "abc", [[1, 2], [3]], np.ones((6, 1)), None):
        assert np.array_equal(safety.apply(u, 0.1), np.zeros(6))
    assert all(np.array_equal(u, np.zeros(6)) for u in robot.sent) and len(robot.sent) == 6
    assert [e.kind for e in safety.events] == ["non_finite_or_bad_shape"] * 6
    assert safety.events[0].time == 1.5
    assert robot.stops == 0


@pytest.mark.parametrize("dt", [0.0, -0.1, np.nan, np.inf, None, "0.1"])
def test_bad_dt_is_a_typed_error(dt):
    with pytest.raises(BadInput, match="dt"):
        Safety(FakeRobot()).apply(np.zeros(6), dt)


@pytest.mark.parametrize("q, q_target", [
    ([np.nan, 0.0, 0.7, 0.2, 0.0, 0.7], None),
    ([0.0, 0.0, 0.7, 0.2, 0.0, 0.7], [0.0, np.inf, 0.7, 0.2, 0.0, 0.7]),
])
def test_non_finite_state_sends_zero_and_stops(q, q_target):
    sent, kinds = safe_command(np.full(6, 0.01), np.array(q), 0.1, SPACE, q_target=q_target)
    assert np.array_equal(sent, np.zeros(6)) and kinds == ["non_finite_state"]
    robot = FakeRobot(q, q_target)
    safety = Safety(robot)
    assert np.array_equal(safety.apply(np.full(6, 0.01), 0.1), np.zeros(6))
    assert robot.stops == 1 and [e.kind for e in safety.events] == ["non_finite_state"]
    assert robot.sent == []  # nothing is stepped from a non-finite state


def test_two_dimensional_nan_state_is_zero_not_nan():
    space = CommandSpace("joint_velocity", ("a", "b"), np.full(2, 0.1), np.full(2, -1.0), np.full(2, 1.0))
    sent, kinds = safe_command(np.array([0.0, -0.1]), np.array([np.nan, 0.0]), 0.1, space)
    assert np.array_equal(sent, np.zeros(2)) and kinds == ["non_finite_state"]


def test_the_box_holds_the_actuator_target_that_leads_the_measured_position():
    # the measured z is 2 mm below the 1.0 m limit but the target already sits on it
    q = np.array([0.0, 0.0, 0.998, 0.2, 0.0, 0.7])
    target = np.array([0.0, 0.0, 1.0, 0.2, 0.0, 0.7])
    up = np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    sent, kinds = safe_command(up, q, 0.1, SPACE, q_target=target)
    assert sent[2] == 0.0 and kinds == ["workspace_limited"]
    assert safe_command(up, q, 0.01, SPACE)[0][2] == 0.05  # without a target, q decides: 2 mm to go
    # the target outside the box already: only back in
    above = target + [0, 0, 0.01, 0, 0, 0]
    assert safe_command(up, q, 0.1, SPACE, q_target=above)[0][2] == 0.0
    assert safe_command(-up, q, 0.1, SPACE, q_target=above)[0][2] == -0.05


def test_separation_limit_removes_only_the_separating_motion():
    q = np.array([-0.2, 0.0, 0.7, 0.2, 0.0, 0.7])  # 0.4 m apart, limit 0.5 m
    apart_and_up = np.array([-0.1, 0.0, 0.05, 0.1, 0.0, 0.05])
    sent, kinds = safe_command(apart_and_up, q, 1.0, SPACE_SEP)
    nxt = q + sent
    assert kinds == ["separation_limited"]
    assert np.linalg.norm(nxt[:3] - nxt[3:]) == pytest.approx(0.5, abs=1e-12)
    assert sent[2] == sent[5] == 0.05  # the common motion stays
    assert sent[0] == pytest.approx(-0.05) and sent[3] == pytest.approx(0.05)
    # beyond the limit already (targets 0.6 m apart): apart is refused, together passes
    target = np.array([-0.3, 0.0, 0.7, 0.3, 0.0, 0.7])
    sent, _ = safe_command(apart_and_up, q, 0.1, SPACE_SEP, q_target=target)
    assert np.allclose(sent[[0, 3]], 0.0, atol=1e-15) and sent[2] == 0.05
    together = -apart_and_up * [1, 0, 0, 1, 0, 0]
    assert np.array_equal(safe_command(together, q, 0.1, SPACE_SEP, q_target=target)[0], together)


def wait_for(condition, timeout_s=5.0):
    end = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < end:
        time.sleep(0.005)
    return condition()


def test_watchdog_stops_once_when_commands_stop():
    robot = FakeRobot()
    with Safety(robot, watchdog_s=0.05) as safety:
        safety.apply(np.zeros(6), 0.1)
        assert wait_for(lambda: robot.stops == 1)
        time.sleep(0.15)
        assert robot.stops == 1
        assert [e.kind for e in safety.events] == ["watchdog"] and safety.events[0].time == 1.5
        safety.apply(np.zeros(6), 0.1)  # a new command arms it again
        assert wait_for(lambda: robot.stops == 2)
    assert [e.kind for e in safety.events] == ["watchdog"] * 2


def test_watchdog_quiet_while_commands_keep_coming():
    robot = FakeRobot()
    with Safety(robot, watchdog_s=0.05, clock=robot.clock) as safety:
        for _ in range(60):
            safety.apply(np.zeros(6), 0.005)
            robot.now += 0.005
            time.sleep(0.005)
        assert robot.stops == 0 and safety.events == []
        robot.now += 0.1  # nothing for two timeouts of its clock
        assert wait_for(lambda: robot.stops == 1)
    assert [e.kind for e in safety.events] == ["watchdog"]


def test_watchdog_never_stops_the_robot_during_an_apply():
    robot = FakeRobot(apply_s=0.03)  # each apply outlasts the 0.01 s timeout
    with Safety(robot, watchdog_s=0.01) as safety:
        for _ in range(5):
            safety.apply(np.zeros(6), 0.03)
        assert wait_for(lambda: robot.stops >= 1)
    assert robot.overlaps == 0 and len(robot.sent) == 5


def test_stop_and_close_are_idempotent_and_disarm_the_watchdog():
    robot = FakeRobot()
    safety = Safety(robot, watchdog_s=0.02)
    safety.stop()
    safety.close()  # never armed
    safety.apply(np.zeros(6), 0.1)
    safety.stop()
    safety.stop()
    safety.close()
    safety.close()
    time.sleep(0.1)
    assert robot.stops == 6 and safety.events == []
    assert not any(t.name == "shapeservo-safety-watchdog" for t in threading.enumerate())


@settings(max_examples=300, deadline=None)
@given(u=arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)), frac=fractions, dt=dts,
       coast=st.sampled_from([0.0, 0.1, 0.5]))
def test_positions_stay_in_the_box_while_the_robot_coasts(u, frac, dt, coast):
    space = CommandSpace("cartesian_velocity", tuple("abcdef"), LIMIT, LOWER, UPPER, coast_s=coast)
    q = LOWER + frac * (UPPER - LOWER)
    sent, _ = safe_command(u, q, dt, space)
    check_invariants(sent, q, dt, space)


def test_a_command_that_reaches_the_wall_in_dt_is_cut_to_reach_it_in_dt_plus_the_coast():
    space = CommandSpace("cartesian_velocity", tuple("abcdef"), LIMIT, LOWER, UPPER, coast_s=0.1)
    q = UPPER - np.array([0.01, 0, 0, 0, 0, 0])
    sent, kinds = safe_command(np.array([0.1, 0, 0, 0, 0, 0]), q, 0.1, space)
    np.testing.assert_allclose(sent, [0.05, 0, 0, 0, 0, 0])  # 1 cm over 0.2 s, not over 0.1 s
    assert kinds == ["workspace_limited"]


@pytest.mark.parametrize("r", [[0.0, 0.0, 0.0], [1e-8, 0.0, -1e-8], [0.1, 2.0, 0.0], [-1.0, 0.5, 2.5]])
def test_the_rotation_vector_moves_at_the_inverse_left_jacobian_of_the_angular_velocity(r):
    r = np.array(r)
    rate = rotation_vector_rate(r)
    for w in np.eye(3):  # central differences of the exact rotation exp([w t]x) exp([r]x)
        h = 1e-6
        numeric = (turned(r, w, h) - turned(r, w, -h)) / (2 * h)
        np.testing.assert_allclose(rate @ w, numeric, atol=1e-7)
        np.testing.assert_allclose(rate @ angular_velocity(r, numeric), numeric, atol=1e-12)
    assert turned(r, np.array([0.0, 0.0, 0.3]), 1.0) == pytest.approx(
        (Rotation.from_euler("z", 0.3) * Rotation.from_rotvec(r)).as_rotvec())


def rotation_holds(r0, rate, t, space):
    """Whether the robot's angular velocity for ``rate`` at r0 is within the limit and its exact
    rotation for t s, at its end and every tenth of the way, stays where Safety promises: in the
    box, or (a component outside) no farther out than it began. No rate, no turn: it holds (at
    |r| = pi scipy's round trip may give the same rotation's other vector, -r)."""
    if not np.any(rate):
        return True
    w = angular_velocity(r0, rate)
    lo, hi = space.position_lower[3:], space.position_upper[3:]
    low, high = np.minimum(lo, r0), np.maximum(hi, r0)
    path = [turned(r0, w, t * k / 10) for k in range(1, 11)]
    return (np.all(np.abs(w) <= space.velocity_limit[3:] * (1 + 1e-12))
            and all(np.all(e >= low - 1e-12) and np.all(e <= high + 1e-12) for e in path))


@settings(max_examples=200, deadline=None)
@given(u=arrays(np.float64, 6, elements=st.floats(-1.0, 1.0)),
       frac=arrays(np.float64, 6, elements=st.floats(-0.1, 1.1)), dt=st.floats(1e-3, 0.5))
def test_a_tool_twist_keeps_its_angular_velocity_and_exact_rotation_within_the_limits(u, frac, dt):
    q = TWIST.position_lower + frac * (TWIST.position_upper - TWIST.position_lower)
    sent, _ = safe_command(u, q, dt, TWIST)
    check_invariants(np.r_[sent[:3], 0, 0, 0], np.r_[q[:3], TCP[3:]], dt, TWIST)  # the position part
    assert np.all(np.abs(sent) <= TWIST.velocity_limit)
    assert rotation_holds(q[3:], sent[3:], dt + TWIST.coast_s, TWIST)


def test_a_spin_about_z_stops_at_the_box_on_every_component():
    # the review's case: about r = (0.1, 2, 0) a turn about the base's z changes rx at first order
    # (J_l^-1 is far from I at 2 rad); a box on each component read as if r moved at w let rx leave it
    r = TCP[3:].copy()
    spin = np.array([0.0, 0.0, 0.2])
    assert abs((rotation_vector_rate(r) @ spin)[0]) > 0.19  # rx moves as fast as the tool turns
    for _ in range(60):  # asked for the rate of that spin, tick after tick, each turned exactly
        sent, kinds = safe_command(np.r_[0.0, 0.0, 0.0, rotation_vector_rate(r) @ spin], np.r_[TCP[:3], r], 0.1, TWIST)
        assert rotation_holds(r, sent[3:], 0.2, TWIST)
        r = turned(r, angular_velocity(r, sent[3:]), 0.2)  # the tick and the coast after it
    assert np.all(r >= TWIST.position_lower[3:] - 1e-12) and np.all(r <= TWIST.position_upper[3:] + 1e-12)
    assert "workspace_limited" in kinds


def test_a_rotation_component_at_its_wall_still_lets_the_others_move():
    r = TCP[3:] + np.array([0.0, 0.2, 0.0])  # ry at its upper bound
    sent, kinds = safe_command(np.array([0.0, 0.0, 0.0, 0.05, 0.05, -0.05]), np.r_[TCP[:3], r], 0.1, TWIST)
    assert kinds == ["workspace_limited"]
    assert sent[3] == pytest.approx(0.05, rel=1e-3) and sent[5] == pytest.approx(-0.05, rel=1e-3)
    assert -1e-3 < sent[4] <= 0.0  # ry's rate cut to zero, less the exact turn's second-order drift
    assert rotation_holds(r, sent[3:], 0.2, TWIST)


def test_an_angular_velocity_beyond_its_limit_scales_the_rate_down():
    # J_l(r) turns a rate perpendicular to r by |r| / 2 about it: at |r| = 1 a rate at the limit on
    # two axes becomes an angular velocity 1.3 times the limit on one
    wide = CommandSpace("tool_twist", TWIST.labels, TWIST.velocity_limit, np.r_[TCP[:3] - 0.2, -np.pi, -np.pi, -np.pi],
                        np.r_[TCP[:3] + 0.2, np.pi, np.pi, np.pi], rotation_axes=(3, 4, 5))
    r = np.array([0.0, 0.0, 1.0])
    rate = np.array([0.25, 0.25, 0.0])
    assert np.max(np.abs(angular_velocity(r, rate))) > 1.25 * 0.25
    sent, kinds = safe_command(np.r_[0.0, 0.0, 0.0, rate], np.r_[TCP[:3], r], 0.01, wide)
    assert kinds == ["velocity_saturated"]
    np.testing.assert_allclose(np.max(np.abs(angular_velocity(r, sent[3:]))), 0.25)
    np.testing.assert_allclose(sent[3:] / np.linalg.norm(sent[3:]), rate / np.linalg.norm(rate))


def test_a_component_at_its_wall_costs_the_others_nothing_when_its_drift_can_be_undone():
    # the second review's case: ry at its upper wall; the exact turn drifts ry up at second order, and
    # measuring that as the excess over the wall (not as the drift from the first-order path) stalled
    # the correction and cut rx and rz by 43 % in the bisection; ry = -0.00195 keeps the rest whole
    r = np.array([0.5671998791165908, -1.8168037614348018, -0.7816369212067488])
    space = CommandSpace("tool_twist", TWIST.labels, TWIST.velocity_limit, np.r_[TCP[:3] - 0.2, r - 0.1],
                         np.r_[TCP[:3] + 0.2, r + np.array([0.1, 0.0, 0.1])], rotation_axes=(3, 4, 5), coast_s=0.1)
    asked = np.array([0.22290259712492916, -0.0008362025607634438, -0.1571276708229769])
    sent, kinds = safe_command(np.r_[0.0, 0.0, 0.0, asked], np.r_[TCP[:3], r], 0.1, space)
    assert rotation_holds(r, sent[3:], 0.2, space)
    np.testing.assert_allclose(sent[[3, 5]], asked[[0, 2]], rtol=1e-9)
    assert -0.003 < sent[4] < -0.001 and kinds == ["workspace_limited"]


@settings(max_examples=200, deadline=None)
@given(u=arrays(np.float64, 3, elements=st.floats(-1.0, 1.0)), axis=arrays(np.float64, 3, elements=st.floats(-1, 1)),
       angle=st.floats(3.0, np.pi), dt=st.floats(1e-3, 0.5))
def test_near_a_half_turn_the_rates_and_the_angular_velocity_stay_within_their_limits(u, axis, angle, dt):
    # the second review's case: close to |r| = pi the clip by the drift pushed ry's rate to 0.42 (limit 0.25)
    if np.linalg.norm(axis) < 1e-3:
        return
    r = angle * axis / np.linalg.norm(axis)
    wide = CommandSpace("tool_twist", TWIST.labels, TWIST.velocity_limit, np.r_[TCP[:3] - 0.2, r - 0.3],
                        np.r_[TCP[:3] + 0.2, r + 0.3], rotation_axes=(3, 4, 5), coast_s=0.1)
    sent, _ = safe_command(np.r_[0.0, 0.0, 0.0, u], np.r_[TCP[:3], r], dt, wide)
    assert np.all(np.abs(sent) <= wide.velocity_limit * (1 + 1e-12))
    assert rotation_holds(r, sent[3:], dt + wide.coast_s, wide)


@pytest.mark.parametrize("offset", [0.0, 0.01])
def test_a_still_rotation_at_or_outside_its_wall_is_no_event(offset):
    # the second review's case: scipy's unrotated round trip moves r by ~1e-16, which read as leaving
    # the box on a third of such ticks (an event a tick while the tool sits at its wall)
    for k in range(50):
        r = TCP[3:] + np.array([0.2 + offset, -0.2 - offset, 0.2]) * np.sin(np.arange(3) + k)
        r = np.clip(r, TWIST.position_lower[3:] - offset, TWIST.position_upper[3:] + offset)
        sent, kinds = safe_command(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]), np.r_[TCP[:3], r], 0.1, TWIST)
        assert kinds == [] and sent[0] == 0.01


@pytest.mark.parametrize("fields, match", [({"rotation_axes": (3, 4)}, "rotation_axes"),
                                           ({"rotation_axes": (2, 4, 5)}, "rotation_axes"),
                                           ({"rotation_axes": (4, 5, 6)}, "rotation_axes"),
                                           ({"rotation_axes": (True, 2, 3)}, "rotation_axes"),
                                           ({"rotation_axes": (3, 4, 5), "max_separation": 0.5}, "max_separation"),
                                           ({"rotation_axes": (3, 4, 5), "force_axes": (5,)}, "overlap"),
                                           ({"coast_s": -0.1}, "coast_s"), ({"coast_s": np.inf}, "coast_s"),
                                           ({"coast_s": "0.1"}, "coast_s")])
def test_a_command_space_refuses_bad_rotation_axes_and_coasting(fields, match):
    with pytest.raises(BadInput, match=match):
        CommandSpace("tool_twist", tuple("abcdef"), LIMIT, LOWER, UPPER, **fields)


@pytest.mark.parametrize("watchdog_s", [0.0, -1.0, np.nan, np.inf, "5", True])
def test_watchdog_timeout_must_be_positive(watchdog_s):
    with pytest.raises(BadInput, match="watchdog_s"):
        Safety(FakeRobot(), watchdog_s=watchdog_s)


# 003 III-D: the estimate behind a command may be at most 1.5 control periods old at 7 Hz
AGE_LIMIT = 1.5 / 7
SMALL = np.array([0.01, -0.02, 0.0, 0.0, 0.01, 0.0])  # inside every limit of SPACE_SEP from FakeRobot's q


def test_a_fresh_estimate_passes_the_command_unchanged():
    robot = FakeRobot()  # robot clock 1.5 s
    safety = Safety(robot, max_estimate_age_s=AGE_LIMIT)
    np.testing.assert_array_equal(safety.apply(SMALL, 0.1, estimate_stamp=1.4), SMALL)  # 0.1 s old
    np.testing.assert_array_equal(robot.sent, [SMALL])
    assert robot.stops == 0 and safety.events == []


@pytest.mark.parametrize("stamp, age", [(1.2, 0.3), (1.8, -0.3)])  # 0.3 s old; 0.3 s ahead of the robot's clock
def test_a_stale_estimate_sends_the_hold_stops_and_records_one_event(stamp, age):
    robot = FakeRobot()
    safety = Safety(robot, max_estimate_age_s=AGE_LIMIT)
    np.testing.assert_array_equal(safety.apply(SMALL, 0.1, estimate_stamp=stamp), np.zeros(6))
    np.testing.assert_array_equal(robot.sent, [np.zeros(6)])
    assert robot.stops == 1
    [event] = safety.events
    assert (event.kind, event.time) == ("stale_estimate", 1.5)
    assert f"is {age:.6g} s old" in event.detail and f"limit {AGE_LIMIT} s" in event.detail
    np.testing.assert_array_equal(safety.apply(SMALL, 0.1, estimate_stamp=1.45), SMALL)  # a fresh one moves again
    assert robot.stops == 1


def test_no_estimate_stamp_or_no_limit_never_trips_the_check():
    robot = FakeRobot()
    np.testing.assert_array_equal(Safety(robot, max_estimate_age_s=AGE_LIMIT).apply(SMALL, 0.1), SMALL)
    unchecked = Safety(robot)
    np.testing.assert_array_equal(unchecked.apply(SMALL, 0.1, estimate_stamp=-100.0), SMALL)
    assert robot.stops == 0 and unchecked.events == []


def test_an_estimate_stamp_that_is_not_a_time_is_stale():
    robot = FakeRobot()
    safety = Safety(robot, max_estimate_age_s=AGE_LIMIT)
    np.testing.assert_array_equal(safety.apply(SMALL, 0.1, estimate_stamp=np.nan), np.zeros(6))
    assert robot.stops == 1 and [e.kind for e in safety.events] == ["stale_estimate"]


def test_a_stale_estimate_holds_a_hands_force_setpoints():
    space = CommandSpace("force", ("x", "f"), np.array([0.1, 5.0]), np.array([-1.0, 0.0]), np.array([1.0, 10.0]),
                         force_axes=(1,))
    robot = FakeRobot(q=(0.2, 3.0), q_target=np.array([0.2, 4.0]))
    robot.command_space = space
    safety = Safety(robot, max_estimate_age_s=AGE_LIMIT)
    np.testing.assert_array_equal(safety.apply([0.05, 6.0], 0.1, estimate_stamp=1.0), [0.0, 4.0])
    assert robot.stops == 1 and [e.kind for e in safety.events] == ["stale_estimate"]


@pytest.mark.parametrize("age", [0.0, -1.0, np.nan, np.inf])
def test_estimate_age_limit_must_be_positive(age):
    with pytest.raises(BadInput, match="max_estimate_age_s"):
        Safety(FakeRobot(), max_estimate_age_s=age)


class RealTimeRobot(FakeRobot):
    """A robot whose clock runs in real time between commands, as a real arm's does."""

    def __init__(self):
        super().__init__()
        self.t0 = time.monotonic()

    def state(self):
        return RobotState(self.q, 1.5 + time.monotonic() - self.t0, q_target=self.q_target)


def test_the_watchdog_stops_a_robot_whose_last_estimate_grows_stale():
    """No command follows a fresh estimate: once it is older than the limit, the robot stops."""
    robot = RealTimeRobot()
    safety = Safety(robot, max_estimate_age_s=AGE_LIMIT)
    np.testing.assert_array_equal(safety.apply(SMALL, 0.1, estimate_stamp=robot.state().stamp), SMALL)
    assert robot.stops == 0
    deadline = time.monotonic() + 5.0
    while robot.stops == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert robot.stops == 1 and [e.kind for e in safety.events] == ["stale_estimate"]
    assert "no command from a fresh estimate" in safety.events[0].detail
    age = safety.events[0].time - 1.5  # the robot's clock when it fired, minus the estimate's
    assert AGE_LIMIT < age < AGE_LIMIT + 0.2  # within a poll (a quarter of the limit) and some scheduling
    safety.close()


def test_a_robot_whose_clock_stands_still_between_commands_is_never_stopped_by_the_expiry():
    robot = FakeRobot()  # clock fixed at 1.5 s: a simulation between ticks
    safety = Safety(robot, max_estimate_age_s=AGE_LIMIT)
    safety.apply(SMALL, 0.1, estimate_stamp=1.45)
    time.sleep(3 * AGE_LIMIT)
    assert robot.stops == 0 and safety.events == []
    safety.close()
    assert robot.stops == 1


def test_an_estimate_stamp_of_the_wrong_type_is_a_typed_error():
    with pytest.raises(BadInput, match="estimate_stamp"):
        Safety(FakeRobot(), max_estimate_age_s=AGE_LIMIT).apply(SMALL, 0.1, estimate_stamp="now")
