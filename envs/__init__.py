"""xaiframe's built-in environments (Pendulum, Docking) and their shipped agents.

Importing this package registers the gymnasium ids ``xaiframe/Pendulum-v1``
and ``xaiframe/Docking-v0`` (gymnasium 1.x does not load plugin entry points
itself), so ``gym.make("xaiframe_envs:xaiframe/Docking-v0")`` works anywhere.
"""
from .registration import DOCKING_ID, PENDULUM_ID, register_gym_envs

__all__ = ["DOCKING_ID", "PENDULUM_ID", "register_gym_envs"]
