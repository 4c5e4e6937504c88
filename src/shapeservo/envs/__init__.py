"""Gymnasium adapters; ids are registered by string entry point so mujoco loads at ``make()``."""

from __future__ import annotations

ENV_IDS = {"shapeservo/RopeReshape-v0": "shapeservo.envs.rope_reshape:RopeReshapeEnv"}


def register_envs() -> None:
    """Register every shapeservo env id with Gymnasium (idempotent)."""
    import gymnasium

    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            # no TimeLimit wrapper: each env truncates at its task's max_time_s and loop.rate_hz
            gymnasium.register(id=env_id, entry_point=entry_point)


register_envs()
