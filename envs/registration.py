"""gymnasium ids for the xaiframe environments: ``xaiframe/Pendulum-v1`` and ``xaiframe/Docking-v0``.

gymnasium 1.x no longer loads the ``gymnasium.envs`` entry point on its own, so
this module registers the ids when it is imported (and the xaiframe
environment plugin imports it). Either of these works::

    import gymnasium as gym
    env = gym.make("xaiframe_envs.registration:xaiframe/Pendulum-v1")   # gymnasium imports the module

    from xaiframe_envs.registration import register_gym_envs
    register_gym_envs(); env = gym.make("xaiframe/Pendulum-v1")

Entry points are strings, so registering does not import the environments
(the docking environment may not even be installed).
"""
from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["PENDULUM_ID", "DOCKING_ID", "register_gym_envs"]

PENDULUM_ID = "xaiframe/Pendulum-v1"
DOCKING_ID = "xaiframe/Docking-v0"

_ENVS = {
    # PendulumEnv truncates at 200 steps itself; no TimeLimit wrapper on top
    PENDULUM_ID: dict(entry_point="xaiframe_envs.pendulum:PendulumEnv"),
    DOCKING_ID: dict(entry_point="xaiframe_envs.docking:DockingEnv"),
}


def register_gym_envs() -> list[str]:
    """Register the xaiframe ids not yet in gymnasium's registry; idempotent. Returns the ids added."""
    added = []
    for env_id, kwargs in _ENVS.items():
        if env_id in registry:
            continue
        register(id=env_id, **kwargs)
        added.append(env_id)
    return added


register_gym_envs()
