"""MuJoCo worlds built with MjSpec: objects, robots, cameras. The only package importing mujoco."""

import os

# headless rendering on machines without a display; must be set before mujoco is first imported
os.environ.setdefault("MUJOCO_GL", "egl")
