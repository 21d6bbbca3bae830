"""``DOCKING_SPEC``: how the xaiframe plugin system knows the docking environment and its shipped agent."""
from __future__ import annotations

import json
from typing import Any

from xaiframe.core.blackbox import BlackBox
from xaiframe.core.environment import EnvSpec

from ..agent import DOCKING_AGENT, policy_black_box
from .env import DockingEnv
from .evaluate import episode_metrics
from .feasibility import OBSTACLE_CONSISTENCY
from .scene import DOCKING_GROUPS, draw_docking
from .scene_web import docking_scene, docking_scene_shapes

__all__ = ["DOCKING_SPEC", "DOCKING_AGENT", "DOCKING_OFS", "DOCKING_FEATURE_GROUPS", "load_docking_agent"]

#: Ordered feature splitting for docking (Paper C §3.2): splits near the root use the pose relative to
#: the berth only; the obstacle features join from depth 2 and the velocities from depth 4 (the groups
#: are cumulative, so deep nodes can still refine the pose). The contact flag ``l`` is never used.
DOCKING_OFS: dict[int, list[str]] = {
    0: ["x~", "y~", "psi~"],
    2: ["x~", "y~", "psi~", "d_obs", "psi~_obs"],
    4: ["x~", "y~", "psi~", "d_obs", "psi~_obs", "u", "v", "r"],
}


#: compressed features for the operator view (Paper C Table 4): :data:`xaiframe_envs.docking.scene.DOCKING_GROUPS`
DOCKING_FEATURE_GROUPS: dict[str, list[str]] = DOCKING_GROUPS


def load_docking_agent() -> BlackBox:
    """The shipped PPO actor as a BlackBox in physical units (kN, deg), loaded offline from npz + JSON."""
    return policy_black_box(DOCKING_AGENT, DockingEnv(), name="docking PPO")


def _train(out_dir: Any = None, seed: int = 0, total_timesteps: int | None = None, progress: bool = True) -> dict:
    """Train a docking agent with stable-baselines3 (``xaiframe train-agent --env docking``)."""
    from .train import train_docking_agent  # lazy: torch and stable-baselines3, only to train

    cmd = f"xaiframe train-agent --env docking --seed {seed}" + (f" --timesteps {total_timesteps}"
                                                                  if total_timesteps else "")
    return train_docking_agent(out_dir, seed, total_timesteps, progress, command=cmd)


def _agent_description() -> str:
    try:
        meta = json.loads(DOCKING_AGENT.with_suffix(".json").read_text())
        ev = meta["evaluation"]
        return (f"PPO (stable-baselines3), 2x400 ReLU actor with tanh output, seed {meta['seed']}, "
                f"{meta['total_timesteps']} steps; success {100 * ev['success_rate']:.0f} %, contact "
                f"{100 * ev['contact_rate']:.0f} % over {ev['episodes']} held-out starts")
    except (OSError, ValueError, KeyError, TypeError):
        return "PPO (stable-baselines3); no shipped weights found"


#: the LMT's on-policy data for docking (fields of xaiframe_lmt.on_policy.OnPolicySpec; the rest its defaults)
DOCKING_ON_POLICY = {"episodes": 800, "noise_episodes": 200, "kick_episodes": 200, "rounds": 1,
                     "validation_episodes": 20}
#: lmt_shap's tree (issue 25): the same rollouts plus 300 000 interventional hybrids whose other features come from
#: rollout states, as its background of trajectory states does, and 5 000 leaves to hold them; shipped as
#: plugins/lmt/trees/docking.lmt_shap.json
DOCKING_SHAP_ON_POLICY = {**DOCKING_ON_POLICY, "hybrid_rows": 300_000, "hybrid_donors": "rollouts"}
DOCKING_SHAP_LEAVES = 5000

DOCKING_SPEC = EnvSpec(
    name="docking",
    make_env=DockingEnv,
    load_agent=load_docking_agent,
    gym_id="xaiframe/Docking-v0",
    description=("supply vessel (76.2 m, 6000 t) docking at a quay from up to 400 m: state "
                 "[x~, y~, psi~, u, v, r, l, d_obs, psi~_obs], actions [f1, f2, f3, a1, a2] (kN, deg), 1 s steps"),
    agent_description=_agent_description(),
    train_agent=_train,
    episode_metrics=episode_metrics,
    feature_groups=DOCKING_FEATURE_GROUPS, draw_scene=draw_docking,  # operator views (xaiframe.viz)
    scene=docking_scene, scene_shapes=docking_scene_shapes,  # the browser's page (xaiframe.server)
    # agent-trajectory states for fitting: 200 episodes of ~430 steps; the LMT trains on ~69 000 of them (the
    # last 20 % of episodes are its test states) next to 150 000 random states
    fit_episodes=200,
    explainer_defaults={
        # Paper C: OFS, no contact flag, at most ~300 leaves (their best had 312); Table 4's operator groups.
        # Training data: a third from the agent's trajectories (Paper C built from agent runs only; with
        # Paper D's 20 % the tree drives worse where the agent actually goes); the test mix stays 80/20.
        # The azimuth angles switch steeply between their limits and get too few leaves from an unweighted
        # joint loss (a2 MAE ~3.5 % of range vs ~1 % for the thrusts): weighting them 4x / 8x evens the
        # errors out. benchmarks/bench_docking_fidelity.py --unweighted / --traj-share 0.2 show both effects.
        # On-policy training data (issue 25, xaiframe_lmt.on_policy): 800 agent episodes, 200 with action noise,
        # 200 kicked off course and recovering, a jittered copy of each state, one refinement round, next to
        # 100 000 random states; the shipped tree (plugins/lmt/trees/docking.json) is this build, and
        # benchmarks/bench_lmt_on_policy.py gives the leaves -> untrusted-share curve it was picked from.
        "lmt": {"ofs": DOCKING_OFS, "exclude_features": ["l"], "max_leaves": 1000, "n_samples": 100_000,
                "trajectory_fraction": 1 / 3, "output_weights": {"a1": 4.0, "a2": 8.0},
                "feature_groups": DOCKING_FEATURE_GROUPS, "on_policy": DOCKING_ON_POLICY},
        # Paper B §3.2–3.5: k-means-100 summary of 2000 background states; LIME: 5000 samples, 2000 states
        "shap_kernel": {"n_background": 100, "n_background_states": 2000, "use_trajectory_states": True},
        # lmt_shap takes lmt's and shap_kernel's sections (shares_defaults_with), then these: a tree right at the
        # hybrid points its game queries (relative L1 to shap_kernel 7.2 % instead of 38.4 % with lmt's tree)
        "lmt_shap": {"max_leaves": DOCKING_SHAP_LEAVES, "on_policy": DOCKING_SHAP_ON_POLICY},
        "lime": {"num_samples": 5000, "n_background": 2000, "use_trajectory_states": True},
        # d_obs follows from the pose: flag counterfactuals whose obstacle distance the harbour contradicts
        "cfe": {"check_constraints": [OBSTACLE_CONSISTENCY]},
    },
)
