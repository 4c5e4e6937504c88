"""shapeservo: data-driven shape servoing of deformable objects.

``import shapeservo`` stays light: the stages import mujoco, open3d and torch only where used.
"""

from shapeservo.errors import BadInput, ShapeServoError, SimulationDiverged
from shapeservo.registry import CONTROLLERS, FEATURES, MODELS, TASKS

__version__ = "0.1.0"
__all__ = ["BadInput", "CONTROLLERS", "FEATURES", "MODELS", "ShapeServoError", "SimulationDiverged", "TASKS"]
