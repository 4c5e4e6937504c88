"""A Universal Robots arm as a Robot over ur_rtde (``pip install 'shapeservo[hardware]'``).

``URRobot`` streams joint velocities (``speedJ``, command space "joint_velocity", q the six joint
angles from ``getActualQ``) or a base-frame tool twist (``speedL``, "tool_twist", q the TCP position
and rotation vector from ``getActualTCPPose``). Each ``apply(u, dt)`` re-sends u once per control
period of ``URConfig.frequency`` (as ur_rtde's speedJ example does: ``initPeriod``, command,
``waitPeriod``), for round(dt * frequency) periods (at least one), and kicks the RTDE watchdog with
each; the controller itself stops the control script when no command arrives for 1 /
``watchdog_hz`` s (a crashed or stalled process, a lost network). Until then the arm goes on at
the last speed after ``apply`` returns, while the loop reads its next frame: the command space's
``coast_s`` is that 1 / ``watchdog_hz``: Safety keeps the position limits over dt plus it, and
URRobot over the periods it streams plus it (cutting further, logged only, where they are longer
than dt); the controller's own stop once the script ends, at its deceleration, comes on top. A
"tool_twist" u is the rate of q, as every Robot's: the TCP's linear velocity and its rotation
vector's rate dr/dt, sent to speedL as the base-frame twist (v, w = J_l(r) dr/dt) that turns r so
(``CommandSpace.rotation_axes``: Safety bounds w and the exact turn).
A protective or emergency stop, another safety stop, a lost connection or a stopped control script
raises RobotFault from ``state()`` and ``apply()``; the loop records it as "robot_fault: ..." and
stops. With ``dry_run`` no control interface is opened: commands are checked, logged (and kept in
``URRobot.commands``) and integrated, nothing moves; ``state()`` reports where the arm would be,
the measured q plus the integrated commands (first order for a tool twist's rotation vector: the
dry run's state drifts from the real arm's there, by a second-order amount per tick), so
an exploration and a servo run through (on a camera that sees the arm stand still). Wrap the robot in
``Safety`` as the loop does; URRobot refuses a non-finite or over-limit command on its own too.

The RTDE watchdog, armed by the first motion (not when the arm is opened: the camera, the goal and
the first frame may take their time), wants a steady command stream from then on: a pause between
commands longer than 1 / ``watchdog_hz`` (a slow model fit, the end of an episode) stops the control
script and the next call raises RobotFault; lower ``watchdog_hz`` for long pauses, or build a new
URRobot.

Running against URSim (no arm needed), from a machine with docker:

    docker network create --subnet=192.168.56.0/24 ursim_net
    docker run --rm -it --net ursim_net --ip 192.168.56.101 universalrobots/ursim_e-series

Open the pendant at http://192.168.56.101:6080/vnc.html, power the arm on and release the brakes,
enable Remote Control (Settings > System > Remote Control) and switch the pendant to Remote mode:
ur_rtde uploads its control script over the primary/secondary interfaces (30001-30003) and talks
RTDE on 30004 (the dashboard server is 29999; ``ur_cap_port`` 50002 only matters with the External
Control URCap flag, which URRobot does not use). Then ``URRobot(URConfig(host="192.168.56.101"))``,
or run ``SHAPESERVO_URSIM_HOST=192.168.56.101 pytest tests/test_ur_robot.py -k ursim``. Try
``dry_run=True`` first on a real arm.
"""

from __future__ import annotations

import importlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from shapeservo.errors import BadInput, RobotFault
from shapeservo.extras import require
from shapeservo.robots.safety import BAD_COMMAND, BAD_STATE, VELOCITY_RTOL, angular_velocity, safe_command
from shapeservo.types import CommandSpace, RobotState, as_array, check_number

logger = logging.getLogger(__name__)

JOINT_VELOCITY, TOOL_TWIST = "joint_velocity", "tool_twist"
LABELS = {
    JOINT_VELOCITY: ("base", "shoulder", "elbow", "wrist_1", "wrist_2", "wrist_3"),
    TOOL_TWIST: ("x", "y", "z", "rx", "ry", "rz"),
}
# conservative defaults: 0.5 rad/s per joint; 5 cm/s and 0.25 rad/s for the tool
DEFAULT_VELOCITY_LIMIT = {JOINT_VELOCITY: (0.5,) * 6, TOOL_TWIST: (0.05,) * 3 + (0.25,) * 3}
UR_JOINT_RANGE = 2 * math.pi  # every e-series joint turns +-360 degrees
# getSafetyMode values (UR RTDE guide); only the first two let the arm move
SAFETY_MODES = {1: "normal", 2: "reduced", 3: "protective stop", 4: "recovery", 5: "safeguard stop",
                6: "system emergency stop", 7: "robot emergency stop", 8: "violation", 9: "fault",
                10: "validate joint id", 11: "undefined safety mode", 12: "automatic mode safeguard stop",
                13: "system three position enabling stop"}
MOVING_SAFETY_MODES = (1, 2)
MAX_FREQUENCY_HZ = 500.0  # the e-series RTDE rate (a CB3 runs 125 Hz)


@dataclass(frozen=True)
class URConfig:
    """How to reach and drive a UR arm.

    host: the controller's IP or name. kind: "joint_velocity" (speedJ) or "tool_twist" (speedL).
    velocity_limit: (6,) |u| bounds, rad/s or m/s and rad/s (None: 0.5 rad/s per joint, or 0.05 m/s
    and 0.25 rad/s). position_lower / position_upper: (6,) joint limits (None: +-2 pi) or the tool's
    workspace box over (x, y, z, rx, ry, rz) in the base frame (required for "tool_twist"; keep
    the rotation-vector part away from |r| = pi, where the controller's rotation vector flips).
    acceleration: of speedJ (rad/s^2, leading axis) or speedL (m/s^2). deceleration: of speedStop.
    watchdog_hz: the least command rate before the controller stops the script (at most
    ``frequency``). frequency: the RTDE control rate, Hz (500 e-series, 125 CB3); one command per
    period. dry_run: log commands, send none.
    """

    host: str
    kind: str = JOINT_VELOCITY
    velocity_limit: tuple[float, ...] | None = None
    position_lower: tuple[float, ...] | None = None
    position_upper: tuple[float, ...] | None = None
    acceleration: float = 0.5
    deceleration: float = 2.0
    watchdog_hz: float = 10.0
    frequency: float = MAX_FREQUENCY_HZ
    dry_run: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise BadInput(f"URConfig.host must be the controller's IP or host name, got {self.host!r}")
        if self.kind not in LABELS:
            raise BadInput(f"URConfig.kind must be one of {sorted(LABELS)}, got {self.kind!r}")
        if not isinstance(self.dry_run, bool):
            raise BadInput(f"URConfig.dry_run must be True or False, got {self.dry_run!r}")
        for name in ("acceleration", "deceleration"):
            check_number(f"URConfig.{name}", getattr(self, name), above=0)
        check_number("URConfig.frequency", self.frequency, above=0, at_most=MAX_FREQUENCY_HZ)
        check_number("URConfig.watchdog_hz", self.watchdog_hz, above=0, at_most=self.frequency)
        if self.kind == TOOL_TWIST and (self.position_lower is None or self.position_upper is None):
            raise BadInput("URConfig: a tool_twist robot needs its workspace box, position_lower and "
                           "position_upper over (x, y, z, rx, ry, rz)")
        self.command_space()  # validates the limits

    def command_space(self) -> CommandSpace:
        """The CommandSpace of these limits (BadInput when they are not six finite numbers each,
        with positive velocities and lower below upper)."""
        limit = DEFAULT_VELOCITY_LIMIT[self.kind] if self.velocity_limit is None else self.velocity_limit
        lower = (-UR_JOINT_RANGE,) * 6 if self.position_lower is None else self.position_lower
        upper = (UR_JOINT_RANGE,) * 6 if self.position_upper is None else self.position_upper
        return CommandSpace(self.kind, LABELS[self.kind], limit, lower, upper,
                            rotation_axes=(3, 4, 5) if self.kind == TOOL_TWIST else (),
                            coast_s=1.0 / self.watchdog_hz)


@dataclass(frozen=True)
class URCommand:
    """One apply: the ur_rtde function, the velocity (6,), its acceleration and duration, the
    robot's clock when it began, and whether it was sent (False in dry run)."""

    stamp: float
    function: str
    velocity: tuple[float, ...]
    acceleration: float
    dt: float
    sent: bool


def connect(module: str, interface: str, cfg: URConfig) -> Any:
    """``module.interface(cfg.host, cfg.frequency)``, imported only now; MissingExtra (an ImportError)
    naming the extra when ur_rtde is missing, RobotFault when the controller cannot be reached."""
    require(f"URRobot ({module})", module)
    cls = getattr(importlib.import_module(module), interface)
    try:
        return cls(cfg.host, cfg.frequency)
    except (RuntimeError, OSError) as exc:
        raise RobotFault(f"cannot open {interface} to {cfg.host}: {exc}") from exc


class URRobot:
    """A UR arm as a Robot (see the module docstring).

    control, receive: ur_rtde interfaces already open (RTDEControlInterface at ``cfg.frequency``,
    RTDEReceiveInterface), or None to open them to ``cfg.host``; in dry run no control interface is
    opened and a given one is never called. sleep: waits out a dry-run apply (s).
    commands: every apply, sent or (dry run) not.
    """

    def __init__(self, cfg: URConfig, control: Any = None, receive: Any = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.cfg = cfg
        self.command_space = cfg.command_space()
        self.commands: list[URCommand] = []
        self._sleep = sleep
        self._receive = receive if receive is not None else connect("rtde_receive", "RTDEReceiveInterface", cfg)
        self._control = None
        self._function = "speedJ" if cfg.kind == JOINT_VELOCITY else "speedL"
        self._reading = "getActualQ" if cfg.kind == JOINT_VELOCITY else "getActualTCPPose"
        self._dry_offset = np.zeros(6)  # dry run: the commands' integral, added to the measured q
        self._watching = False  # the RTDE watchdog is armed by the first motion (see _stream)
        if cfg.dry_run:
            logger.info("URRobot %s: dry run, no command will be sent", cfg.host)
            return
        try:
            self._control = control if control is not None else connect("rtde_control", "RTDEControlInterface", cfg)
        except BaseException:  # the receive connection is open: close it, nothing is left half-made
            self._receive.disconnect()
            raise

    def state(self) -> RobotState:
        """q (6,) measured (joint angles, or TCP position and rotation vector; in dry run plus the
        integrated commands) and the controller's clock; RobotFault when the arm is stopped by its
        safety system or the link is down."""
        self._check_faults()
        q = as_array(f"URRobot {self._reading}", getattr(self._receive, self._reading)(), (6,))
        return RobotState(q + self._dry_offset, stamp=float(self._receive.getTimestamp()))

    def tool_pose(self) -> np.ndarray:
        """(4, 4) the measured tool (TCP) pose in the base frame, from getActualTCPPose's position
        and rotation vector (an eye-in-hand camera's ``tool_pose``)."""
        self._check_faults()
        pose = as_array("URRobot getActualTCPPose", self._receive.getActualTCPPose(), (6,), finite=True)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rotation.from_rotvec(np.array(pose[3:])).as_matrix(), pose[:3]
        return T

    def apply(self, u: np.ndarray, dt: float) -> None:
        """Move with velocity u (6,) for dt s, in round(dt * frequency) control periods (at least
        one: the time moved may differ from dt by half a period). BadInput for a non-finite,
        mis-shaped or over-limit u (nothing is sent); a u that would leave the position limits
        within the periods streamed plus ``coast_s`` is cut at them (as Safety does); RobotFault on
        a stop."""
        periods = max(1, round(dt * self.cfg.frequency))
        duration = periods / self.cfg.frequency
        state = self.state()
        command = self._checked(u, state.q, duration)
        velocity = command.copy()  # what ur_rtde gets: a tool twist's angular velocity for r's rate
        if self.cfg.kind == TOOL_TWIST:
            velocity[3:] = angular_velocity(state.q[3:], command[3:])
        self.commands.append(URCommand(state.stamp, self._function, tuple(velocity.tolist()),
                                       self.cfg.acceleration, duration, sent=self._control is not None))
        if self._control is None:
            logger.info("URRobot %s dry run: %s(%s, %g) for %g s", self.cfg.host, self._function,
                        velocity.tolist(), self.cfg.acceleration, duration)
            self._sleep(duration)
            self._dry_offset = self._dry_offset + command * duration
            return
        self._stream(velocity, periods)

    def stop(self) -> None:
        """Decelerate to rest (speedStop); any number of times. A refusal is only logged: it means
        the control script no longer runs, so the controller has already stopped the arm."""
        if self._control is None:
            logger.info("URRobot %s dry run: stop", self.cfg.host)
            return
        if not self._control.speedStop(self.cfg.deceleration):
            logger.warning("URRobot %s: speedStop refused; the control script is not running", self.cfg.host)

    def close(self) -> None:
        """Stop, end the control script and close both connections."""
        self.stop()
        if self._control is not None:
            self._control.stopScript()
            self._control.disconnect()
        self._receive.disconnect()

    def _checked(self, u: Any, q: np.ndarray, dt: float) -> np.ndarray:
        """u as sent: u itself within the velocity limit (else BadInput), then cut as Safety cuts
        at the measured q over dt (the periods streamed) plus coast_s: the position limits, and a
        tool twist's angular velocity, which a pose that moved on since Safety's reading, or
        rounding, may carry a hair past its limit (logged)."""
        limit = self.command_space.velocity_limit
        sent, notes = safe_command(u, q, dt, self.command_space)
        if BAD_STATE in notes:
            raise RobotFault(f"{self.cfg.host}: the arm reports a non-finite state {q}")
        if BAD_COMMAND in notes or np.any(np.abs(np.asarray(u, dtype=float)) > limit * (1 + VELOCITY_RTOL)):
            raise BadInput(f"URRobot.apply: u must be 6 finite numbers within {limit}, got {u!r}")
        if notes:
            logger.warning("URRobot %s: command %s cut to %s (%s)", self.cfg.host, u, sent, ", ".join(notes))
        return sent

    def _stream(self, command: np.ndarray, periods: int) -> None:
        """Send ``command`` once per control period, ``periods`` times, kicking the watchdog each time. The
        first motion arms the watchdog: armed when the arm was made, it would trip while the rest of
        the lab opens (the camera) and the goal and first frame are read, before any command."""
        control, cfg = self._control, self.cfg
        if not self._watching:
            if not control.setWatchdog(cfg.watchdog_hz):
                raise RobotFault(f"{cfg.host}: setWatchdog({cfg.watchdog_hz}) refused")
            self._watching = True
        move = getattr(control, self._function)
        period = 1.0 / cfg.frequency
        velocity = command.tolist()
        for _ in range(periods):
            t_start = control.initPeriod()
            moved = move(velocity, cfg.acceleration, period)
            if not (moved and control.kickWatchdog()):
                self._check_faults()  # names the stop when the controller reports one
                raise RobotFault(f"{cfg.host}: {self._function} refused by the controller")
            control.waitPeriod(t_start)

    def _check_faults(self) -> None:
        """RobotFault when the arm cannot be commanded: a lost link, a safety stop, no control script."""
        receive, host = self._receive, self.cfg.host
        if not receive.isConnected():
            raise RobotFault(f"{host}: the RTDE receive connection is lost")
        mode = int(receive.getSafetyMode())
        name = SAFETY_MODES.get(mode, "unknown safety mode")
        if receive.isEmergencyStopped():
            raise RobotFault(f"{host}: emergency stop (safety mode {mode}, {name})")
        if receive.isProtectiveStopped():
            raise RobotFault(f"{host}: protective stop (safety mode {mode})")
        if mode not in MOVING_SAFETY_MODES:
            raise RobotFault(f"{host}: safety mode {mode} ({name})")
        if self._control is None:
            return
        if not self._control.isConnected():
            raise RobotFault(f"{host}: the RTDE control connection is lost")
        if not self._control.isProgramRunning():
            raise RobotFault(f"{host}: the ur_rtde control script is not running (the RTDE watchdog "
                             f"tripped, or the program was stopped on the pendant)")
