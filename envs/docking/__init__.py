"""Docking of an autonomous surface vessel (thesis Papers A–C): environment, agent training and fidelity.

* :class:`DockingEnv` (gymnasium id ``xaiframe/Docking-v0``): Fossen's supply vessel in a harbour;
* :func:`thrust_to_tau`: Paper C eq. 13–15, actions -> body forces and moment;
* :data:`DOCKING_SPEC`: the xaiframe ``EnvSpec`` (shipped agent, training, LMT/SHAP/LIME defaults);
* :func:`evaluate_controller`: success / contact / return of any controller over seeded starts;
* :mod:`.fidelity`: force/moment MAE and path comparison of agent vs surrogate; :mod:`.train`: the PPO recipe.
"""
from .dynamics import thrust_to_tau
from .env import SUCCESS_TOLERANCES, DockingEnv
from .evaluate import HELD_OUT_SEED, evaluate_controller
from .spec import DOCKING_SPEC

__all__ = ["DockingEnv", "SUCCESS_TOLERANCES", "thrust_to_tau", "DOCKING_SPEC", "HELD_OUT_SEED",
           "evaluate_controller"]
