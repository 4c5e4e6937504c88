"""Safety: wraps any Robot; velocity saturation, a workspace box, a gripper separation limit,
a watchdog, a stale-estimate stop, and a zero command (and a stop) on bad input.

The command actually sent satisfies |u_i| <= velocity_limit_i, keeps p + u h inside
[position_lower, position_upper] (p: the actuator target q_target when the robot reports it, else
the measured q; h = dt + CommandSpace.coast_s, the time the robot may go on at the command) and
keeps the distance between the two stacked points of p + u h within ``max_separation``; a point
already outside the box, or a pair already further apart, may only move back. On a rotation
vector's components (CommandSpace.rotation_axes) u is its rate dr/dt, which the robot turns into
the angular velocity w = J_l(r) dr/dt for the tick: there the rate is cut until w is within the
velocity limit and the exact rotation over h (its end and midpoint) lies in the box. A force axis
(a hand's fingertip force setpoint, CommandSpace.force_axes) is never sent beyond its force limit
[position_lower, position_upper] and moves at most velocity_limit N/s. Any command that is not n
finite numbers becomes zero (on force axes: the setpoints held) and an event; so does a non-finite
robot state, after which the robot is also stopped. A command computed from an estimate older
than ``max_estimate_age_s`` on the robot's clock (003 III-D: 1.5 control periods) is not obeyed
either: the hold command is sent, the robot stopped, and an event recorded.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput
from shapeservo.robots import Robot
from shapeservo.types import CommandSpace, RobotState, as_array, check_number

BAD_COMMAND = "non_finite_or_bad_shape"
BAD_STATE = "non_finite_state"
STALE_ESTIMATE = "stale_estimate"
# rounding allowed on the separation limit, relative to it (1e-12 m on a 1 m limit)
SEPARATION_RTOL = 1e-12
# rounding allowed on the velocity limit before a clip counts as an event (the clip itself is exact)
VELOCITY_RTOL = 1e-12
# Dykstra iterations: about 1 in 1000 separation-limited commands needs more and falls back to scaling
DYKSTRA_ITERATIONS = 50
# bisection steps for the largest share of an angular velocity whose exact rotation stays in the box
ROTATION_BISECTIONS = 30
# clips of a rotation vector's step by the exact turn's drift before the bisection
ROTATION_CORRECTIONS = 4
# rounding allowed on a rotation vector's box (rad): an unrotated round trip through scipy moves r by ~1e-16
ROTATION_TOL = 1e-12
# below this angle (rad) J_l(r)^-1 uses its series (the closed form divides by theta sin theta)
SMALL_ANGLE = 1e-6


@dataclass(frozen=True)
class SafetyEvent:
    """Something Safety changed or did; time is the robot's clock (s), kind a fixed identifier."""

    time: float
    kind: str
    detail: str


def safe_command(u: Any, q: np.ndarray, dt: float, space: CommandSpace,
                 q_target: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """The command Safety sends for ``u`` at ``q`` over ``dt`` s, and what it changed (event kinds).

    u: anything; only an (n,) array of finite numbers is obeyed, all else gives zero and
    "non_finite_or_bad_shape". q, q_target: (n,) measured coordinates and actuator targets (the
    limits apply to q_target when given); a non-finite one gives zero and "non_finite_state".
    Returns u_safe (n,), finite, and the kinds among "velocity_saturated", "workspace_limited",
    "separation_limited", "force_limited". The position limits hold over dt + space.coast_s; a
    rotation vector's (space.rotation_axes) through :func:`limit_rotation`. Raises BadInput for a
    non-positive or non-finite ``dt`` or a q / q_target that is not (n,).
    """
    real = isinstance(dt, int | float | np.integer | np.floating) and not isinstance(dt, bool)
    if not (real and np.isfinite(dt) and dt > 0):
        raise BadInput(f"safe_command: dt must be a positive number of seconds, got {dt!r}")
    n = space.dim
    q = as_array("safe_command q", q, (n,))
    p = q if q_target is None else as_array("safe_command q_target", q_target, (n,))
    notes: list[str] = []
    try:
        raw = np.asarray(u)
    except (TypeError, ValueError):  # a ragged list, say
        raw = np.full(n, np.nan)
    # only real numbers: text, objects (ints beyond int64 included), bools and complex are not commands
    u = raw.astype(float) if raw.dtype.kind in "iuf" else np.full(n, np.nan)
    if u.shape != (n,) or not np.all(np.isfinite(u)):
        notes.append(BAD_COMMAND)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))):
        notes.append(BAD_STATE)
    if notes:  # hold still; a hand's force setpoints stay where they are when they are finite
        return space.hold(p if BAD_STATE not in notes else None), notes
    limit, velocity = space.velocity_limit, space.velocity_axes
    clipped = np.clip(u, -limit, limit)
    if np.any((np.abs(u) > limit * (1 + VELOCITY_RTOL)) & velocity):  # saturated to the limit: not again
        notes.append("velocity_saturated")
    # p + u h in [lower, upper]; outside already, only motions back in pass. Both intervals hold
    # zero, so their intersection bounds u by the velocity limit as well.
    horizon = dt + space.coast_s
    lo = np.maximum(np.minimum((space.position_lower - p) / horizon, 0.0), -limit)
    hi = np.minimum(np.maximum((space.position_upper - p) / horizon, 0.0), limit)
    boxed = np.clip(clipped, lo, hi)
    if np.any((boxed != clipped) & velocity):
        notes.append("workspace_limited")
    turn = list(space.rotation_axes)
    if turn:  # the angular velocity a rotation vector's rate takes, and the exact turn it makes
        boxed[turn], kinds = limit_rotation(boxed[turn], p[turn], horizon, space.position_lower[turn],
                                            space.position_upper[turn], limit[turn])
        notes += [kind for kind in kinds if kind not in notes]
    if space.force_axes:
        boxed = limit_forces(u, boxed, p, dt, space, notes)
    if space.max_separation is not None:
        limited = limit_separation(boxed, p, horizon, space.max_separation, lo, hi)
        if not np.array_equal(limited, boxed):
            notes.append("separation_limited")
        boxed = limited
    return boxed, notes


def rotation_vector_rate(r: np.ndarray) -> np.ndarray:
    """(3, 3) the matrix taking an angular velocity w to the rate dr/dt of the rotation vector r
    (3,) of R = exp([r]x) turning at w in the same frame, dR/dt = [w]x R: SO(3)'s inverse left
    Jacobian J_l(r)^-1 = I - [r]x / 2 + (1 / theta^2 - (1 + cos theta) / (2 theta sin theta)) [r]x^2,
    theta = |r| (the coefficient's series 1 / 12 below SMALL_ANGLE), finite for theta < 2 pi. (At
    theta = pi the rotation vector itself flips to -r (2 pi - theta) / theta, which a rate does
    not show: :func:`limit_rotation` checks the exact rotation.)"""
    theta = float(np.linalg.norm(r))
    if theta < SMALL_ANGLE:
        coefficient = 1.0 / 12.0
    else:
        with np.errstate(divide="ignore", invalid="ignore"):
            coefficient = 1.0 / theta**2 - (1.0 + np.cos(theta)) / (2.0 * theta * np.sin(theta))
    cross = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    return np.eye(3) - 0.5 * cross + coefficient * (cross @ cross)


def angular_velocity(r: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """(3,) the angular velocity w that turns the rotation vector r (3,) at ``rate`` (3,) dr/dt:
    J_l(r) rate (:func:`rotation_vector_rate` inverted); NaN where that is not finite."""
    jacobian = rotation_vector_rate(r)
    if not np.all(np.isfinite(jacobian)):
        return np.full(3, np.nan)
    return np.linalg.solve(jacobian, rate)


def turned(r: np.ndarray, w: np.ndarray, t: float) -> np.ndarray:
    """The rotation vector (3,) of exp([w t]x) exp([r]x): r after turning at w (3,) for t s."""
    return (Rotation.from_rotvec(w * t) * Rotation.from_rotvec(r)).as_rotvec()


def reached(space: CommandSpace, p: np.ndarray, u: np.ndarray, dt: float, share: float = 1.0) -> np.ndarray:
    """(n,) where the coordinates p (n,) are once the command u (n,) has run for dt s and the
    robot has coasted on it (space.coast_s), or ``share`` of that time: p + u h, h = share (dt +
    coast_s), a rotation vector's components (space.rotation_axes) turned exactly at the angular
    velocity the robot sends for their rate."""
    horizon = share * (dt + space.coast_s)
    out = p + u * horizon
    turn = list(space.rotation_axes)
    if turn:
        out[turn] = turned(p[turn], angular_velocity(p[turn], u[turn]), horizon)
    return out


def limit_rotation(rate: np.ndarray, r: np.ndarray, horizon: float, lower: np.ndarray, upper: np.ndarray,
                   limit: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """The rate (3,) sent for the rotation vector r (3,) at ``rate`` (within ``limit`` (3,), its
    box already applied to first order), so that the robot's angular velocity w = J_l(r) rate
    (:func:`angular_velocity`, what it turns at for the whole tick) stays within ``limit`` too and
    the exact rotation (:func:`turned`) over ``horizon`` s, at its end and midpoint, stays in
    [lower, upper] (3,) (a component already outside: no farther out than r), to ROTATION_TOL.

    w beyond the limit scales the rate down as a whole. The exact turn leaves the first-order
    path by a second-order drift (a component at its wall with a zero rate still moves): each
    component's step is clipped into the box less its drift, up to ROTATION_CORRECTIONS times,
    and should the turn still leave the box the rate is scaled down by bisection until it does
    not. A turn through |r| = pi, where the rotation vector flips to the box's other side, stops
    there unless the box holds the flipped vector too. r is taken as scipy and a UR's
    getActualTCPPose give it, |r| <= pi (a longer vector of the same rotation reads as a jump of
    2 pi). Zero when w is not finite. Returns the rate and what changed it ("velocity_saturated",
    "workspace_limited")."""
    if not np.any(rate):
        return rate, []
    low, high = np.minimum(lower, r), np.maximum(upper, r)
    kinds: list[str] = []

    def note(kind: str) -> None:
        if kind not in kinds:
            kinds.append(kind)

    def limited(rate: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rate, w) with w within the limit, the rate scaled with it."""
        w = angular_velocity(r, rate)
        share = float(np.min(limit / np.maximum(np.abs(w), 1e-300)))
        if share < 1.0 - VELOCITY_RTOL:
            note("velocity_saturated")
            return rate * share, w * share
        return rate, w

    def outside(w: np.ndarray) -> bool:
        ends = (turned(r, w, horizon), turned(r, w, horizon / 2))
        return any(bool(np.any(e > high + ROTATION_TOL) or np.any(e < low - ROTATION_TOL)) for e in ends)

    for attempt in range(ROTATION_CORRECTIONS + 1):
        rate, w = limited(rate)
        if not np.all(np.isfinite(w)):
            return np.zeros(3), ["workspace_limited"]
        if not outside(w):
            return rate, kinds
        if attempt == ROTATION_CORRECTIONS:
            break
        step = rate * horizon  # the exact turn's drift from the first-order path, at its end and midpoint
        drift = np.stack([turned(r, w, horizon) - (r + step), 2.0 * (turned(r, w, horizon / 2) - (r + step / 2))])
        down, up = np.minimum(drift.min(axis=0), 0.0), np.maximum(drift.max(axis=0), 0.0)
        step = np.clip(step, low - r - down, high - r - up)
        rate = np.clip(step / horizon, -limit, limit)
        note("workspace_limited")
    good, bad = 0.0, 1.0  # the last rate and w leave the box: the largest share of them that does not
    for _ in range(ROTATION_BISECTIONS):
        middle = (good + bad) / 2
        good, bad = (good, middle) if outside(middle * w) else (middle, bad)
    return good * rate, kinds


def limit_forces(u: np.ndarray, sent: np.ndarray, p: np.ndarray, dt: float, space: CommandSpace,
                 notes: list[str]) -> np.ndarray:
    """``sent`` (n,) with its force axes replaced by the setpoints u_f moved at most
    velocity_limit_f dt from the current setpoints p_f and then clipped into [position_lower_f,
    position_upper_f]: the force limit holds whatever the rate allows; "force_limited" in
    ``notes`` when a setpoint was changed."""
    f = list(space.force_axes)
    step = space.velocity_limit[f] * dt
    setpoint = np.clip(np.clip(u[f], p[f] - step, p[f] + step), space.position_lower[f], space.position_upper[f])
    if np.any(setpoint != u[f]):
        notes.append("force_limited")
    sent = sent.copy()
    sent[f] = setpoint
    return sent


def limit_separation(u: np.ndarray, p: np.ndarray, dt: float, max_separation: float,
                     lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """u (6,) changed so that |(p_a + u_a dt) - (p_b + u_b dt)| <= max(max_separation, |p_a - p_b|).

    p: (6,) the two stacked points a, b. lo, hi: (6,) per-axis bounds on u (velocity and box),
    each interval holding 0; u lies within them. Returns the command nearest u that meets both
    limits (Dykstra's alternating projections): taking the separating part out of the relative
    motion and splitting it equally between the points is the nearest command meeting the
    separation limit alone, clipping the nearest meeting the bounds. Should the iterations stop
    short, the last one is scaled down along the segment to 0 until it meets the limit.
    """
    gap = p[:3] - p[3:]
    bound = max(max_separation, float(np.linalg.norm(gap)))
    if not np.isfinite(bound):  # coordinates near the float range: no step can make the gap larger
        return u
    # work in units of the bound, so squares stay finite whatever the coordinates
    gap_n, scale = gap / bound, dt / bound

    def after(x: np.ndarray) -> np.ndarray:
        return gap_n + (x[:3] - x[3:]) * scale

    if np.linalg.norm(after(u)) <= 1.0:
        return u

    def onto_limit(x: np.ndarray) -> np.ndarray:
        r = after(x)
        length = float(np.linalg.norm(r))
        if length <= 1.0:
            return x
        half = (r / length - r) / scale / 2.0
        return x + np.concatenate([half, -half])

    x, from_limit, from_bounds = u, np.zeros(6), np.zeros(6)
    for _ in range(DYKSTRA_ITERATIONS):
        y = onto_limit(x + from_limit)
        from_limit = x + from_limit - y
        x = np.clip(y + from_bounds, lo, hi)
        from_bounds = y + from_bounds - x
        if np.linalg.norm(after(x)) <= 1.0 + SEPARATION_RTOL:
            return x
    # |gap + s v| is convex in s and at most 1 at s = 0 (so v != 0 here): the largest s in [0, 1]
    v = after(x) - gap_n
    a, b, c = float(v @ v), float(gap_n @ v), min(float(gap_n @ gap_n) - 1.0, 0.0)
    root = np.sqrt(b * b - a * c)
    s = -c / (b + root) if b > 0 else (root - b) / a
    return x * min(max(s, 0.0), 1.0)


def _describe(value: Any) -> str:
    """A short text of any value for an event's detail."""
    text = np.array2string(value, precision=6, threshold=12) if isinstance(value, np.ndarray) else repr(value)
    return text if len(text) <= 200 else text[:197] + "..."


class Safety:
    """A Robot that forwards to ``robot`` only commands within its command space's limits.

    watchdog_s: when set, a daemon thread stops the robot (once, event "watchdog") if no
    ``apply`` follows the previous one within watchdog_s seconds of ``clock``. The watchdog arms
    on ``apply`` and disarms on ``stop``, ``close`` or when it fires; the next ``apply`` arms it
    again; ``watchdog_s`` may be set later (the loop arms it for the servo phase only, so slow
    setup work cannot stop the robot). Every call into the robot through Safety holds one lock, so
    the watchdog never stops the robot in the middle of an ``apply`` or ``state``; reads that
    bypass Safety (camera, ground truth) are not serialised with it. ``with Safety(robot) as safe:
    ...`` closes (stops) on exit.
    max_estimate_age_s: when set, an ``apply`` whose ``estimate_stamp`` lies more than this before
    (or after) the robot's clock sends the hold command instead of ``u``, stops the robot and records
    "stale_estimate" (003 III-D: the robot stops on an estimate older than 1.5 control periods); and
    after an ``apply`` with a fresh estimate the watchdog thread reads the robot's clock (every
    quarter of the limit, of ``clock``) and stops the robot, with the same event, once that
    estimate grows older than the limit before another command comes: a robot left moving on its
    last command stops in time. A simulated robot's clock stands still between commands: there it
    fires only when an estimate's age plus the tick it was used for passes the limit (the robot is
    then already still). It may be set later too (the loop sets it for the servo phase).
    events: what Safety changed or did, in order.
    """

    def __init__(self, robot: Robot, watchdog_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic, max_estimate_age_s: float | None = None) -> None:
        for name, value in (("watchdog_s", watchdog_s), ("max_estimate_age_s", max_estimate_age_s)):
            if value is not None:
                check_number(f"Safety.{name} (seconds, or None)", value, above=0)
        self.robot = robot
        self.watchdog_s = watchdog_s
        self.max_estimate_age_s = max_estimate_age_s
        self.clock = clock
        self.events: list[SafetyEvent] = []
        self._cond = threading.Condition()
        self._last_apply: float | None = None  # clock time of the last apply; None while disarmed
        self._last_stamp = 0.0  # robot time of the last apply
        self._estimate: float | None = None  # robot time of the estimate behind it; None: none to watch
        self._watchdog: threading.Thread | None = None

    @property
    def command_space(self) -> CommandSpace:
        return self.robot.command_space

    def state(self) -> RobotState:
        with self._cond:
            return self.robot.state()

    def apply(self, u: Any, dt: float, estimate_stamp: float | None = None) -> np.ndarray:
        """Send the safe version of ``u`` for ``dt`` s; returns what was sent (n,).

        estimate_stamp: the time (robot clock, s) of the estimate ``u`` was computed from; with
        ``max_estimate_age_s`` set, a stale one sends the hold command and stops the robot. None:
        not checked. A non-finite robot state sends nothing and stops the robot. Raises BadInput
        for a non-positive or non-finite ``dt``.
        """
        with self._cond:
            state = self.robot.state()
            stale = self._stale(state.stamp, estimate_stamp)
            if stale is not None:  # nothing computed from it moves the robot: hold as for a bad command
                u = self.command_space.hold(state.q if state.q_target is None else state.q_target)
            sent, notes = safe_command(u, state.q, dt, self.command_space, q_target=state.q_target)
            for kind in notes:
                detail = (f"q {_describe(state.q)}, q_target {_describe(state.q_target)}" if kind == BAD_STATE
                          else f"requested {_describe(u)}, sent {_describe(sent)}")
                self.events.append(SafetyEvent(state.stamp, kind, detail))
            if stale is not None:
                self.events.append(SafetyEvent(state.stamp, STALE_ESTIMATE, stale))
            if BAD_STATE not in notes:  # no step from a state that is not finite (it would diverge first)
                self.robot.apply(sent, dt)
            if BAD_STATE in notes or stale is not None:
                self._stop_locked()
            else:
                self._arm(state.stamp, estimate_stamp if self.max_estimate_age_s is not None else None)
        return sent

    def stop(self) -> None:
        """Stop the robot (it holds where it is) and disarm the watchdog; safe to call any number of times."""
        with self._cond:
            self._stop_locked()

    def close(self) -> None:
        """Stop, and wait for the watchdog thread to end; safe to call any number of times."""
        with self._cond:
            self._stop_locked()
            thread = self._watchdog
        if thread is not None:
            thread.join()

    def __enter__(self) -> Safety:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _stale(self, now: float, estimate_stamp: float | None) -> str | None:
        """The event detail when an estimate stamped ``estimate_stamp`` is stale at robot time
        ``now`` (off by more than max_estimate_age_s either way, or not a time); None when fresh
        or unchecked."""
        limit = self.max_estimate_age_s
        if limit is None or estimate_stamp is None:
            return None
        if isinstance(estimate_stamp, bool) or not isinstance(estimate_stamp, int | float | np.integer | np.floating):
            raise BadInput(f"Safety.apply: estimate_stamp must be a time in s (robot clock) or None, "
                           f"got {estimate_stamp!r}")
        age = now - estimate_stamp
        if abs(age) <= limit:
            return None
        return f"estimate from robot time {estimate_stamp} is {age:.6g} s old at {now} (limit {limit} s); held, stopped"

    def _stop_locked(self) -> None:
        self._last_apply = self._estimate = None
        self._cond.notify_all()
        self.robot.stop()

    def _arm(self, stamp: float, estimate: float | None) -> None:
        """After an apply at robot time ``stamp`` from the estimate stamped ``estimate`` (None: none
        to watch): (re)start the command watchdog and the estimate's expiry."""
        self._last_apply = None if self.watchdog_s is None else self.clock()
        self._last_stamp, self._estimate = stamp, estimate
        if self._watchdog is None and (self._last_apply is not None or estimate is not None):
            self._watchdog = threading.Thread(target=self._watch, name="shapeservo-safety-watchdog", daemon=True)
            self._watchdog.start()

    def _watch(self) -> None:
        """The watchdog thread: runs while armed; the lock is free only while it waits."""
        with self._cond:
            try:
                while self._last_apply is not None or self._estimate is not None:
                    waits = []
                    if self._last_apply is not None and self.watchdog_s is not None:
                        timeout = self.watchdog_s
                        remaining = self._last_apply + timeout - self.clock()
                        if remaining <= 0:
                            self.events.append(SafetyEvent(
                                self._last_stamp, "watchdog",
                                f"no command within {timeout} s after the one at robot time {self._last_stamp}; "
                                "stopped"))
                            self._stop_locked()
                            break
                        # capped, so a clock other than wall time is still read at least every timeout
                        waits.append(min(remaining, timeout))
                    limit = self.max_estimate_age_s
                    if self._estimate is not None and limit is not None:
                        now = self.robot.state().stamp
                        if now - self._estimate > limit:
                            self.events.append(SafetyEvent(
                                now, STALE_ESTIMATE, f"no command from a fresh estimate: the last one, from robot "
                                f"time {self._estimate}, is {now - self._estimate:.6g} s old at {now} (limit "
                                f"{limit} s); stopped"))
                            self._stop_locked()
                            break
                        waits.append(limit / 4)
                    if not waits:
                        break
                    self._cond.wait(min(waits))
            finally:
                self._watchdog = None
