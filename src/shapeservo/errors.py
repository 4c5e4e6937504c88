"""Typed errors of shapeservo: every failure at a boundary raises a child of ShapeServoError."""

from __future__ import annotations


class ShapeServoError(Exception):
    """Root of every error this package raises on purpose."""


class BadInput(ShapeServoError, ValueError):
    """An array, frame, cloud or argument does not have the shape, type or values expected."""


class TrackLost(BadInput):
    """A tracker's registration no longer matches the cloud: it has lost the object."""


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


class MissingExtra(ConfigError, ImportError):
    """A chosen stage or option needs an optional dependency that is not installed; the message
    names the ``pip install 'shapeservo[extra]'`` that brings it (:func:`shapeservo.extras.require`)."""


class SingularJacobian(ShapeServoError, ArithmeticError):
    """A Jacobian estimate is rank deficient or non-finite and cannot be inverted."""


class NotFitted(ShapeServoError, RuntimeError):
    """A model or feature was used before it was fitted."""


class CorruptFile(ShapeServoError, OSError):
    """A dataset, checkpoint or recording on disk cannot be read back."""


class StagesMismatch(ShapeServoError, RuntimeError):
    """Stages that cannot work together: a controller whose command needs a model the run does not
    have (model "none", a model without the Jacobian it reads), or a command of another length than
    the controller answers. Nothing at run time mends it, so the episode ends at once, saying so;
    ``builder.resolve`` refuses what it can see before anything is built."""


class PlanFailed(ShapeServoError, RuntimeError):
    """A planning controller could not plan (a model that cannot plan, nothing taught): the
    episode ends as a failure that says so, not as a run of zero commands."""


class StaleFrame(BadInput):
    """A camera frame is not newer than the last one, or older than the loop accepts."""


class RobotFault(ShapeServoError, RuntimeError):
    """A real device stopped or cannot go on: a robot's protective or emergency stop, a lost
    connection, a tripped controller watchdog, a camera that cannot stream. The episode stops and
    records why."""


class FrameDropped(BadInput):
    """The camera delivered no frame for this capture."""


class GraspLost(ShapeServoError, RuntimeError):
    """A gripper no longer holds the object (reported by the robot's state)."""


class StageFailed(ShapeServoError, RuntimeError):
    """A stage of the loop raised an error the loop cannot ride through; keeps the stage's name,
    the original exception and its traceback text."""

    def __init__(self, stage: str, error: BaseException) -> None:
        import traceback

        self.stage = stage
        self.error = error
        self.traceback = "".join(traceback.format_exception(error))
        super().__init__(f"{stage}: {type(error).__name__}: {error}")
