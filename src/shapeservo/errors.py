"""Typed errors of shapeservo: every failure at a boundary raises a child of ShapeServoError."""

from __future__ import annotations


class ShapeServoError(Exception):
    """Root of every error this package raises on purpose."""


class BadInput(ShapeServoError, ValueError):
    """An array, frame, cloud or argument does not have the shape, type or values expected."""


class SimulationDiverged(ShapeServoError, RuntimeError):
    """The physics produced a non-finite state or MuJoCo raised an instability warning."""


class UnknownName(ShapeServoError, KeyError):
    """A registry lookup named something that is not registered."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class DuplicateName(ShapeServoError, ValueError):
    """A registry refused a second registration under an existing name."""


class RenderingUnavailable(ShapeServoError, RuntimeError):
    """No OpenGL context could be made for the simulated camera (headless: MUJOCO_GL=egl)."""


class ConfigError(ShapeServoError, ValueError):
    """A configuration override names an unknown field or gives a value of the wrong type."""


class SingularJacobian(ShapeServoError, ArithmeticError):
    """A Jacobian estimate is rank deficient or non-finite and cannot be inverted."""


class NotFitted(ShapeServoError, RuntimeError):
    """A model or feature was used before it was fitted."""


class CorruptFile(ShapeServoError, OSError):
    """A dataset, checkpoint or recording on disk cannot be read back."""
