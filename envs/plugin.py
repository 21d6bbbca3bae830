"""The built-in environment plugin: registers the Pendulum (and, once installed, Docking) EnvSpecs.

The shipped agent runs as a NumPy forward pass (no torch); the heavy imports
(torch and stable-baselines3 for training) happen only when an agent is
trained, so listing plugins stays fast.

To add an environment, append its ``(module, attribute)`` to
:data:`OPTIONAL_SPECS` (or its spec to :data:`SPECS` if it can always be
imported). An optional spec whose *own module* is missing is skipped; any
other error inside it propagates, after the always-available specs have been
registered, so the plugin manager reports it in ``plugin_errors()`` instead of
hiding it.
"""
from __future__ import annotations

import importlib
import json
from typing import Any, Callable

import numpy as np

import xaiframe
from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import EnvSpec

from .agent import PENDULUM_AGENT, policy_black_box
from .pendulum import PENDULUM_GROUPS, PendulumEnv, draw_pendulum, pendulum_scene, pendulum_scene_shapes
from .registration import PENDULUM_ID, register_gym_envs

__all__ = ["PENDULUM_SPEC", "PENDULUM_AGENT", "SPECS", "OPTIONAL_SPECS", "load_optional_spec",
           "register_environments"]


def _load_pendulum_agent() -> BlackBox:
    """The shipped PPO actor as a BlackBox in N·m (loaded from npz + JSON, offline)."""
    return policy_black_box(PENDULUM_AGENT, PendulumEnv(), name="pendulum PPO")


def _train_pendulum_agent(out_dir: Any = None, seed: int = 0, total_timesteps: int | None = None,
                          progress: bool = True) -> dict:
    """Train a pendulum agent with stable-baselines3 (``xaiframe train-agent --env pendulum``)."""
    from .train_pendulum import train_pendulum_agent  # lazy: torch and stable-baselines3, only to train

    return train_pendulum_agent(out_dir, seed, total_timesteps, progress)


def _pendulum_episode_metrics(env: PendulumEnv, info: dict, terminated: bool, truncated: bool) -> dict:
    """How upright the pendulum ended: final angle from upright (degrees) and angular velocity."""
    inner_state = env.unwrapped.physical_state
    angle = (inner_state[0] + np.pi) % (2 * np.pi) - np.pi
    return {"final_angle_deg": float(np.degrees(angle)), "final_theta_dot": float(inner_state[1])}


def _agent_description() -> str:
    js = PENDULUM_AGENT.with_suffix(".json")
    try:
        meta = json.loads(js.read_text())
        ev = meta["evaluation"]
        hidden = "x".join(str(o) for _, o in meta["layers"][:-1])
        return (f"PPO (stable-baselines3, gSDE), {hidden} {meta['activation']} actor, seed {meta['seed']}, "
                f"{meta['total_timesteps']} steps; mean return {ev['mean_return']:.1f} ± {ev['std_return']:.1f} "
                f"over {ev['n_episodes']} seeded episodes")
    except (OSError, ValueError, KeyError, TypeError):
        return "PPO (stable-baselines3); no shipped weights found"


#: the LMT's on-policy data for the pendulum (fields of xaiframe_lmt.on_policy.OnPolicySpec; the rest its defaults)
PENDULUM_ON_POLICY = {"episodes": 50, "noise_episodes": 15, "kick_episodes": 15, "rounds": 1,
                      "validation_episodes": 5, "hybrid_rows": 40_000}

PENDULUM_SPEC = EnvSpec(
    name="pendulum",
    make_env=PendulumEnv,
    load_agent=_load_pendulum_agent,
    gym_id=PENDULUM_ID,
    description=("gymnasium Pendulum-v1 swing-up: state [x, y, theta_dot] = (cos θ, sin θ, θ̇), "
                 "torque in [-2, 2] N·m, 200 steps of 0.05 s"),
    agent_description=_agent_description(),
    train_agent=_train_pendulum_agent,
    episode_metrics=_pendulum_episode_metrics,
    feature_groups=PENDULUM_GROUPS,
    draw_scene=draw_pendulum,
    scene=pendulum_scene, scene_shapes=pendulum_scene_shapes,  # the browser's page (xaiframe.server)
    # Counterfactuals are searched on a tree over the engineered, independent
    # features (theta, theta_dot) so every one is feasible (Paper E §4); the
    # tip-on-the-circle constraint is still checked and reported.
    explainer_defaults={"cfe": {"feature_map": "pendulum_angle", "check_constraints": ["pendulum_circle"],
                                "max_leaves": 220},
                        # On-policy training data (issue 25): 50 agent episodes, 15 with action noise, 15 kicked
                        # off course and recovering, a jittered copy of each state, one refinement round, and
                        # 40 000 interventional hybrids (rollout states with a random coalition of features from a
                        # sampled state: where lmt_shap's game queries the tree), next to the 40 000 random states.
                        # 256 leaves: untrusted on 0.7 % of 20 held-out episodes' steps (the sampled-state 128-leaf
                        # tree before it: 2.4 %), lmt_shap within 3.6 % of shap_kernel (60 % before); the shipped
                        # tree (plugins/lmt/trees/pendulum.json) is this build (docs/trust.md has the figures).
                        "lmt": {"max_leaves": 256, "on_policy": PENDULUM_ON_POLICY}},
)

#: specs that are always importable
SPECS: list[EnvSpec] = [PENDULUM_SPEC]
#: (module, attribute) of specs that may not be installed yet
OPTIONAL_SPECS: list[tuple[str, str]] = [
    ("xaiframe_envs.docking.spec", "DOCKING_SPEC"),
]


def load_optional_spec(module: str, attribute: str) -> EnvSpec | None:
    """``module.attribute``, or ``None`` if ``module`` itself (or a parent package) does not exist.

    A ``ModuleNotFoundError`` for anything else (a dependency the module
    imports) and any other error are real bugs and propagate.
    """
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        missing = exc.name or ""
        if missing and (module == missing or module.startswith(missing + ".")):
            return None
        raise
    return getattr(mod, attribute)


@xaiframe.hookimpl
def register_environments(register: Callable[[EnvSpec], None]) -> None:
    register_gym_envs()
    for spec in SPECS:
        register(spec)
    for module, attribute in OPTIONAL_SPECS:
        spec = load_optional_spec(module, attribute)
        if spec is not None:
            register(spec)
