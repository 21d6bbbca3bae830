"""Docking of an autonomous surface vessel (thesis Papers A–C): environment, agent training and fidelity."""
from .dynamics import thrust_to_tau
from .env import SUCCESS_TOLERANCES, DockingEnv

__all__ = ["DockingEnv", "SUCCESS_TOLERANCES", "thrust_to_tau"]
