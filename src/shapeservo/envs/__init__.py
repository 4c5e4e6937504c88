"""Gymnasium adapters; ids are registered by string entry point so mujoco loads at ``make()``."""

from __future__ import annotations

# env id -> task id; every one is ShapeServoEnv(task=...)
ENV_TASKS = {
    "shapeservo/RopeReshape-v0": "rope-reshape-v0",
    "shapeservo/TowelBend-v0": "towel-bend-v0",
    "shapeservo/FabricPeg-v0": "fabric-peg-v0",
    "shapeservo/SheetBend-v0": "sheet-bend-v0",
    "shapeservo/TowelFold-v0": "towel-fold-v0",
    "shapeservo/Sponge-v0": "sponge-v0",
    "shapeservo/SpongeShape-v0": "sponge-shape-v0",
    "shapeservo/RopeDocking-v0": "rope-docking-v0",
    "shapeservo/ScarfDressing-v0": "scarf-dressing-v0",
    "shapeservo/ClothOccluded-v0": "cloth-occluded-v0",
}


def register_envs() -> None:
    """Register every shapeservo env id with Gymnasium (idempotent)."""
    import gymnasium

    for env_id, task in ENV_TASKS.items():
        if env_id not in gymnasium.registry:
            # no TimeLimit wrapper: each env truncates at its task's max_time_s and loop.rate_hz
            gymnasium.register(id=env_id, entry_point="shapeservo.envs.servo_env:ShapeServoEnv", kwargs={"task": task})


register_envs()
