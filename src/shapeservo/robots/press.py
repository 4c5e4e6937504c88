"""Executing a force with a three-finger hand (002 III-C), tick by tick, for any Robot whose command
space is a hand's ("force": TCP x, y, z, yaw velocities, then three fingertip force setpoints).

A press of Force F (point p, direction d, magnitude f) on an object centred at c: the hand lifts
(or descends) to a safe height, turns so that finger 3 closes along d's horizontal part and moves over the line
through p along d, at the point of it nearest c (so fingers 1 and 2 meet the far side); it
descends to p's height and closes every finger to a small contact force (fingers 1 and 2 the
support force, finger 3 twice it, so the object is not pushed); then finger 3's setpoint rises
to f while fingers 1 and 2 hold the support force under their force loop, and is held there
until it has settled; the fingers open (until none pushes any more) and the hand lifts, after
the last press to its park height, out of the cameras' view. A next press from the same side at
the same height (its yaw and height within ``position_tolerance``: presses along one side of a
mould) skips the lift: the open fingers slide there at the press height. The teach scenario, a
task's goal and the teach-and-transfer controller run the same executor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.errors import BadInput
from shapeservo.types import Force, as_array, check_number

PHASES = ("lift", "travel", "descend", "close", "press", "open", "done")
FINGER3 = 2  # finger 3's index among the setpoints


@dataclass(frozen=True)
class PressConfig:
    """clearance: the TCP's height above the object's top while it travels between presses (m;
    more than a fingertip radius); park: its height above the top after the last press (m; out
    of the cameras' view of the object, so the shape is seen whole); speed (m/s), yaw_rate
    (rad/s) and force_rate (N/s): the most the executor asks (Safety clips to the robot's own
    limits anyway). support_force: fingers 1 and 2's
    contact force (N). force_tolerance: how close finger 3's measured force must stay to f (N)
    for ``settle_s`` s. gain: the position loop's 1/s; position_tolerance (m, rad for yaw).
    Timeouts (s) end a phase that cannot finish: ``move_timeout_s`` (lift, travel, descend: a
    target the workspace refuses), ``contact_timeout_s`` (no contact),
    ``press_timeout_s`` (the force never settles). open_s: how long the fingers open at least
    before the hand moves on; it waits longer until every finger pushes with less than the
    support force (the robot lowers a setpoint at its own rate, 5 N/s on the simulated hand: a
    9 N press takes 1.8 s to let go), at most ``contact_timeout_s``."""

    clearance: float = 0.04
    park: float = 0.12
    speed: float = 0.08
    yaw_rate: float = 1.0
    support_force: float = 0.1
    force_tolerance: float = 0.05
    settle_s: float = 1.0
    force_rate: float = 4.0
    gain: float = 6.0
    position_tolerance: float = 1e-3
    move_timeout_s: float = 15.0
    contact_timeout_s: float = 8.0
    press_timeout_s: float = 8.0
    open_s: float = 1.2

    def __post_init__(self) -> None:
        for name in ("clearance", "park", "speed", "yaw_rate", "support_force", "force_tolerance", "force_rate", "gain",
                     "position_tolerance", "move_timeout_s", "contact_timeout_s", "press_timeout_s", "open_s"):
            check_number(f"press.{name}", getattr(self, name), above=0)
        check_number("press.settle_s", self.settle_s, at_least=0)


def press_pose(force: Force, centre: np.ndarray) -> np.ndarray:
    """(4,) the TCP's x, y, z and yaw for pressing ``force`` on an object centred at ``centre``
    (3,): finger 3 closes along -x of the hand, so yaw = atan2(-d_y, -d_x); the TCP on the line
    through the point along d's horizontal part, at its point nearest the centre; BadInput when d
    has no horizontal part (the fingers close horizontally)."""
    d = np.array([force.direction[0], force.direction[1], 0.0])
    if np.linalg.norm(d) < 1e-6:
        raise BadInput(f"press: the force direction {force.direction} has no horizontal part to close along")
    d /= np.linalg.norm(d)
    p = force.point
    along = float((np.asarray(centre, float) - p)[:2] @ d[:2])
    tcp = p + along * d
    return np.array([tcp[0], tcp[1], p[2], np.arctan2(-d[1], -d[0])])


class PressExecutor:
    """``start(forces, centre, top)`` then ``__call__(q, dt) -> u`` every tick until ``done``.

    q: (7,) the hand's TCP x, y, z, yaw and measured finger forces; dt: the tick (s). ``log``: one
    (press index, phase, time) entry per phase entered. A phase that times out moves on (a press
    never reaching its force opens and lifts) and is noted in ``timeouts``."""

    def __init__(self, cfg: PressConfig) -> None:
        self.cfg = cfg
        self.forces: list[Force] = []
        self.log: list[tuple[int, str, float]] = []
        self.timeouts: list[tuple[int, str]] = []
        self._index, self._phase, self._clock, self._entered, self._settled = 0, "done", 0.0, 0.0, 0.0
        self._setpoint = np.zeros(3)

    @property
    def done(self) -> bool:
        return self._phase == "done"

    @property
    def phase(self) -> str:
        return self._phase

    def start(self, forces: list[Force], centre: np.ndarray, top: float) -> None:
        """Press ``forces`` in order on an object centred at ``centre`` (3,) whose top is at ``top`` (m)."""
        self.forces = list(forces)
        self._poses = [press_pose(f, centre) for f in self.forces]
        self._safe_z = float(top) + self.cfg.clearance
        self._park_z = float(top) + max(self.cfg.park, self.cfg.clearance)
        self._index, self._clock = 0, 0.0
        self._setpoint = np.zeros(3)
        self._enter("lift" if self.forces else "done")

    def _enter(self, phase: str) -> None:
        self._phase, self._entered, self._settled = phase, self._clock, 0.0
        self.log.append((self._index, phase, self._clock))

    def _move(self, q: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """Arm velocities (4,) towards ``target`` (4,) and whether q is there."""
        error = target - q[:4]
        limit = np.array([self.cfg.speed] * 3 + [self.cfg.yaw_rate])
        return np.clip(self.cfg.gain * error, -limit, limit), bool(np.all(np.abs(error) < self.cfg.position_tolerance))

    def _ramp(self, target: np.ndarray, dt: float) -> None:
        step = self.cfg.force_rate * dt
        self._setpoint = np.clip(target, self._setpoint - step, self._setpoint + step)

    def __call__(self, q: np.ndarray, dt: float) -> np.ndarray:
        c = self.cfg
        q = as_array("press q", q, (7,), finite=True)
        self._clock += dt
        arm = np.zeros(4)
        if self._phase == "done":
            return np.zeros(7)
        pose = self._poses[min(self._index, len(self._poses) - 1)]  # the last lift has no next press
        held = q[4:]
        elapsed = self._clock - self._entered
        stuck = self._phase in ("lift", "travel", "descend") and elapsed > c.move_timeout_s
        if stuck:
            self.timeouts.append((self._index, self._phase))
        if self._phase == "lift":
            last = self._index >= len(self.forces)
            arm, there = self._move(q, np.array([q[0], q[1], self._park_z if last else self._safe_z, q[3]]))
            if there or stuck:
                self._enter("done" if last else "travel")
        elif self._phase == "travel":
            arm, there = self._move(q, np.array([pose[0], pose[1], self._safe_z, pose[3]]))
            if there or stuck:
                self._enter("descend")
        elif self._phase == "descend":
            arm, there = self._move(q, pose)
            if there or stuck:
                self._enter("close")
        elif self._phase == "close":
            contact = np.array([c.support_force, c.support_force, 2 * c.support_force])
            self._ramp(contact, dt)
            if np.all(held >= 0.5 * contact) or elapsed > c.contact_timeout_s:
                if elapsed > c.contact_timeout_s:
                    self.timeouts.append((self._index, "close"))
                self._enter("press")
        elif self._phase == "press":
            magnitude = self.forces[self._index].magnitude
            self._ramp(np.array([c.support_force, c.support_force, magnitude]), dt)
            near = self._setpoint[FINGER3] == magnitude and abs(held[FINGER3] - magnitude) <= c.force_tolerance
            self._settled = self._settled + dt if near else 0.0
            if self._settled >= c.settle_s or elapsed > c.press_timeout_s:
                if self._settled < c.settle_s:
                    self.timeouts.append((self._index, "press"))
                self._enter("open")
        elif self._phase == "open":
            self._setpoint = np.zeros(3)
            released = bool(np.all(held < c.support_force))  # a setpoint falls at the robot's rate, not at once
            if elapsed >= c.open_s and (released or elapsed > c.contact_timeout_s):
                if not released:
                    self.timeouts.append((self._index, "open"))
                self._index += 1
                along = self._index < len(self._poses) and np.all(
                    np.abs((self._poses[self._index] - pose)[2:]) < c.position_tolerance)
                self._enter("descend" if along else "lift")
        return np.concatenate([arm, self._setpoint])
