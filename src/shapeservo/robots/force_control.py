"""Fingertip force control (002 III-C): a PID on the force error that sets the finger's closing
speed (admittance style: the finger's position actuator follows the integrated speed), the loop a
BarrettHand-like finger runs to hold a contact force."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shapeservo.types import check_number


@dataclass(frozen=True)
class ForcePIDConfig:
    """v = kp e + ki int(e) + kd de/dt with e = f_set - f (N), v the closing speed (m/s) clipped
    to ``max_speed``; the integral is bounded to ``integral_limit`` N s (anti wind-up) and frozen
    while the speed saturates in the direction of the error."""

    kp: float = 0.005
    ki: float = 0.02
    kd: float = 0.0
    max_speed: float = 0.01
    integral_limit: float = 0.25

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            check_number(f"force_pid.{name}", getattr(self, name), at_least=0)
        check_number("force_pid.max_speed", self.max_speed, above=0)
        check_number("force_pid.integral_limit", self.integral_limit, at_least=0)


class ForcePID:
    """The PID of one or more fingers: ``update(force, setpoint, dt) -> speed`` per finger, (k,)."""

    def __init__(self, cfg: ForcePIDConfig, fingers: int) -> None:
        self.cfg = cfg
        self.fingers = fingers
        self.reset()

    def reset(self, fingers: np.ndarray | None = None) -> None:
        """Forget the integral and the last error, of every finger or of the ``fingers`` (k,) bool."""
        if fingers is None or not hasattr(self, "integral"):
            self.integral = np.zeros(self.fingers)
            self._last: np.ndarray | None = None
            return
        self.integral[fingers] = 0.0
        if self._last is not None:
            self._last[fingers] = 0.0

    def update(self, force: np.ndarray, setpoint: np.ndarray, dt: float) -> np.ndarray:
        """Closing speeds (k,) m/s for measured forces and setpoints (k,) N over a step of dt s."""
        c = self.cfg
        error = np.asarray(setpoint, float) - np.asarray(force, float)
        derivative = np.zeros_like(error) if self._last is None else (error - self._last) / dt
        self._last = error
        trial = np.clip(self.integral + error * dt, -c.integral_limit, c.integral_limit)
        raw = c.kp * error + c.ki * trial + c.kd * derivative
        saturated = (np.abs(raw) > c.max_speed) & (np.sign(raw) == np.sign(error))
        self.integral = np.where(saturated, self.integral, trial)
        return np.clip(c.kp * error + c.ki * self.integral + c.kd * derivative, -c.max_speed, c.max_speed)
