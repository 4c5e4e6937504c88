"""An in-process stand-in for ur_rtde 1.6's RTDEControlInterface and RTDEReceiveInterface.

Every method URRobot calls exists here with ur_rtde 1.6.5's name, argument names, defaults and
return type (read from the wheel's pybind signatures). Both fakes talk to one ``FakeController``:
a clock that moves only when asked (``waitPeriod``, ``advance``), a kinematic arm whose joints
integrate the last speedJ and whose TCP pose integrates the last speedL (the two are not coupled;
velocities change at once, the acceleration is recorded only; the rotation vector turns exactly, R
<- exp([w t]x) R, w the base-frame angular velocity), the safety mode, the control script, the RTDE watchdog and a
record of every call. Like the controller's ``rtde_set_watchdog(..., "stop")``, the watchdog stops
the control script when no command (a motion, speedStop, setWatchdog or kickWatchdog) arrives
within 1 / min_frequency s; a safety stop scheduled with ``schedule_stop`` halts the arm and the
script at its time. A stopped script refuses commands (they return False), as ur_rtde's do.
"""

from __future__ import annotations

import functools
import types
from datetime import timedelta
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

NORMAL, PROTECTIVE_STOP, SAFEGUARD_STOP, ROBOT_EMERGENCY_STOP = 1, 3, 5, 7
EMERGENCY_STOPS = (6, 7)  # system and robot emergency stop
MOVING_MODES = (1, 2)  # normal, reduced
DEFAULT_FREQUENCY = 500.0  # what ur_rtde's frequency=-1.0 means on an e-series controller
HOME_Q = (0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)
HOME_TCP = (0.4, -0.1, 0.3, 0.1, 2.0, 0.0)


class Call(NamedTuple):
    """One call into a fake: the controller's time, the interface ("control" or "receive"), the
    method's name and its arguments."""

    time: float
    interface: str
    name: str
    args: tuple


class FakeController:
    """The simulated UR controller behind both fakes (see the module docstring)."""

    def __init__(self, q0: tuple[float, ...] = HOME_Q, tcp0: tuple[float, ...] = HOME_TCP) -> None:
        self.time = 0.0
        self.q = np.array(q0, dtype=float)
        self.tcp = np.array(tcp0, dtype=float)
        self.joint_velocity = np.zeros(6)
        self.tool_velocity = np.zeros(6)
        self.safety_mode = NORMAL
        self.script_running = True
        self.watchdog_period: float | None = None
        self.last_input = 0.0
        self.calls: list[Call] = []
        self.events: list[tuple[float, str]] = []  # (time, what the controller did by itself)
        self._stops: list[tuple[float, int]] = []  # scheduled (time, safety mode)

    def schedule_stop(self, at: float, mode: int = PROTECTIVE_STOP) -> None:
        """At controller time ``at`` the safety system stops the arm and enters ``mode``."""
        self._stops = sorted([*self._stops, (at, mode)])

    def advance(self, seconds: float) -> None:
        """Let ``seconds`` pass: the arm moves, and scheduled stops and the watchdog fire in order."""
        end = self.time + max(seconds, 0.0)
        while (due := self._next_event()) is not None and due <= end:
            self._move(due - self.time)
            self.time = due
            self._fire()
        self._move(end - self.time)
        self.time = end

    def calls_to(self, *names: str) -> list[Call]:
        return [c for c in self.calls if c.name in names]

    def record(self, interface: str, name: str, *args: object) -> None:
        self.calls.append(Call(self.time, interface, name, args))

    def command(self) -> bool:
        """A command arrived: the watchdog's input; whether the script runs to obey it."""
        self.last_input = self.time
        return self.script_running and self.safety_mode in MOVING_MODES

    def halt(self, reason: str) -> None:
        """The controller stops the arm and the control script by itself."""
        self.joint_velocity, self.tool_velocity = np.zeros(6), np.zeros(6)
        self.script_running = False
        self.events.append((self.time, reason))

    def _watchdog_deadline(self) -> float | None:
        if self.watchdog_period is None or not self.script_running:
            return None
        return self.last_input + self.watchdog_period

    def _next_event(self) -> float | None:
        """The time of the next stop or watchdog trip strictly after now (a kick at the deadline is in time)."""
        times = [t for t, _ in self._stops[:1]]
        deadline = self._watchdog_deadline()
        if deadline is not None:
            times.append(np.nextafter(deadline, np.inf))
        return max(min(times), self.time) if times else None

    def _fire(self) -> None:
        if self._stops and self._stops[0][0] <= self.time:
            _, self.safety_mode = self._stops.pop(0)
            self.halt(f"safety mode {self.safety_mode}")
        else:
            self.halt(f"watchdog: no command for more than {self.watchdog_period} s")

    def _move(self, seconds: float) -> None:
        self.q = self.q + self.joint_velocity * seconds
        w = self.tool_velocity[3:]
        turned = (Rotation.from_rotvec(w * seconds) * Rotation.from_rotvec(self.tcp[3:])).as_rotvec()
        self.tcp = np.concatenate([self.tcp[:3] + self.tool_velocity[:3] * seconds, turned])


def _six(name: str, values: list[float]) -> np.ndarray:
    """values as (6,) finite floats; ValueError otherwise (the real controller would fault)."""
    arr = np.asarray(values, dtype=float)
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 6 finite numbers, got {values!r}")
    return arr


class FakeRTDEControl:
    """ur_rtde's RTDEControlInterface over a FakeController (the constructor also takes it)."""

    def __init__(self, hostname: str, frequency: float = -1.0, flags: int = 1, ur_cap_port: int = 50002,
                 rt_priority: int = 0, *, controller: FakeController) -> None:
        self.hostname = hostname
        self.frequency = DEFAULT_FREQUENCY if frequency <= 0 else frequency
        self.controller = controller
        self.connected = True

    def speedJ(self, qd: list[float], acceleration: float = 0.5, time: float = 0.0) -> bool:
        return self._speed("speedJ", "joint_velocity", qd, acceleration, time)

    def speedL(self, xd: list[float], acceleration: float = 0.25, time: float = 0.0) -> bool:
        return self._speed("speedL", "tool_velocity", xd, acceleration, time)

    def speedStop(self, a: float = 10.0) -> bool:
        c = self.controller
        c.record("control", "speedStop", a)
        c.joint_velocity, c.tool_velocity = np.zeros(6), np.zeros(6)
        return c.command()

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        c = self.controller
        c.record("control", "setWatchdog", min_frequency)
        c.watchdog_period = 1.0 / min_frequency
        return c.command()

    def kickWatchdog(self) -> bool:
        self.controller.record("control", "kickWatchdog")
        return self.controller.command()

    def initPeriod(self) -> timedelta:
        self.controller.record("control", "initPeriod")
        return timedelta(seconds=self.controller.time)

    def waitPeriod(self, arg0: timedelta) -> None:
        """Return one control period after ``arg0`` (at once when that has passed)."""
        c = self.controller
        c.record("control", "waitPeriod", arg0)
        c.advance(arg0.total_seconds() + 1.0 / self.frequency - c.time)

    def isConnected(self) -> bool:
        self.controller.record("control", "isConnected")
        return self.connected

    def isProgramRunning(self) -> bool:
        self.controller.record("control", "isProgramRunning")
        return self.controller.script_running

    def stopScript(self) -> None:
        self.controller.record("control", "stopScript")
        self.controller.halt("stopScript")

    def disconnect(self) -> None:
        self.controller.record("control", "disconnect")
        self.connected = False

    def _speed(self, name: str, attr: str, velocity: list[float], acceleration: float, time: float) -> bool:
        c = self.controller
        c.record("control", name, list(velocity), acceleration, time)
        v = _six(name, velocity)
        if not c.command():
            return False
        c.joint_velocity, c.tool_velocity = np.zeros(6), np.zeros(6)  # one speed mode at a time
        setattr(c, attr, v)
        return True


class FakeRTDEReceive:
    """ur_rtde's RTDEReceiveInterface over a FakeController (the constructor also takes it)."""

    def __init__(self, hostname: str, frequency: float = -1.0, variables: list[str] | None = None,
                 verbose: bool = False, use_upper_range_registers: bool = False, rt_priority: int = 0, *,
                 controller: FakeController) -> None:
        self.hostname = hostname
        self.controller = controller
        self.connected = True

    def getActualQ(self) -> list[float]:
        self.controller.record("receive", "getActualQ")
        return self.controller.q.tolist()

    def getActualTCPPose(self) -> list[float]:
        self.controller.record("receive", "getActualTCPPose")
        return self.controller.tcp.tolist()

    def getTimestamp(self) -> float:
        self.controller.record("receive", "getTimestamp")
        return self.controller.time

    def getSafetyMode(self) -> int:
        self.controller.record("receive", "getSafetyMode")
        return self.controller.safety_mode

    def isProtectiveStopped(self) -> bool:
        self.controller.record("receive", "isProtectiveStopped")
        return self.controller.safety_mode == PROTECTIVE_STOP

    def isEmergencyStopped(self) -> bool:
        self.controller.record("receive", "isEmergencyStopped")
        return self.controller.safety_mode in EMERGENCY_STOPS

    def isConnected(self) -> bool:
        self.controller.record("receive", "isConnected")
        return self.connected

    def disconnect(self) -> None:
        self.controller.record("receive", "disconnect")
        self.connected = False


def fake_modules(controller: FakeController) -> dict[str, types.ModuleType]:
    """Stand-ins for the ``rtde_control`` and ``rtde_receive`` modules (for sys.modules), whose
    interfaces connect to ``controller``."""
    control = types.ModuleType("rtde_control")
    control.RTDEControlInterface = functools.partial(FakeRTDEControl, controller=controller)
    receive = types.ModuleType("rtde_receive")
    receive.RTDEReceiveInterface = functools.partial(FakeRTDEReceive, controller=controller)
    return {"rtde_control": control, "rtde_receive": receive}
