"""Any gymnasium environment with Box observations and Box or Discrete actions as an :class:`xaiframe.XaiEnv`.

:class:`GymAdapter` wraps the environment (an instance, or an id for
``gymnasium.make``) and adds what explainers need, following the conventions
of the shipped environments (``envs/pendulum.py``):

* **names**: ``feature_names`` given, else ``obs0, obs1, ...``; ``action_names``
  given, else ``act0, ...``; units empty.
* **actions**: ``step`` takes *policy units* in ``[-1, 1]`` (the adapter's
  ``action_space``); :meth:`scale_action` maps them (clipped first) to the
  wrapped environment's own action space, the *physical* units black boxes
  report (``action_low``/``action_high`` are its bounds, which must be finite).
* **discrete actions** (``Discrete(n)``): the black box gives ``n`` continuous outputs (Q-values,
  probabilities or log-probabilities, :mod:`xaiframe.agents.discrete`) named ``<kind>.<action>``
  (``action_names`` name the actions, default their numbers ``0, 1, ...``); ``step`` applies the argmax
  of its ``n`` values (never clipped), ``discrete_actions`` are the actions' labels (``None`` for Box
  actions). ``action_low``/``action_high`` are the outputs' range: ``[0, 1]`` for probabilities, else
  :meth:`fit_output_range` (the agent's own rollouts) or ``output_range``.
* **control period**: ``control_period_s`` given (it wins), else
  ``env.unwrapped.dt``, else ``1 / metadata["render_fps"]``; else an error. It
  must be a positive finite number of seconds; ``control_period_source`` says
  where it came from.
* **valid state ranges** (``state_low``/``state_high``, used by
  ``sample_states`` and as counterfactual search bounds): with
  ``state_bounds="space"``, the observation space's bounds where finite; the
  other features (and, with ``state_bounds="rollouts"``, every feature) come
  from :meth:`fit_state_bounds`: the 0.5 and 99.5 percentiles of the states an
  agent visits over :data:`BOUNDS_EPISODES` seeded episodes (seeds
  ``seed + 200000 + i``, at most :data:`BOUNDS_MAX_STEPS` steps each; a range
  narrower than 1e-6 is widened to ±1e-3 around its middle) and never beyond
  the space's finite bounds. Until then those features' bounds are NaN and
  :meth:`sample_states` says so.
* :meth:`sample_states` draws uniformly in those ranges with the generator it is
  given; :meth:`current_state` is the last observation as float64.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from xaiframe.agents.discrete import OUTPUT_KINDS, chosen, observed_range, output_names
from xaiframe.core.environment import XaiEnv
from xaiframe.core.rollout import run_episode

__all__ = [
    "BOUNDS_EPISODES",
    "BOUNDS_MAX_STEPS",
    "BOUNDS_PERCENTILES",
    "BOUNDS_SEED_OFFSET",
    "STATE_BOUNDS",
    "GymAdapter",
    "GymAdapterError",
    "control_period_of",
]

#: how the valid state ranges are found
STATE_BOUNDS = ("space", "rollouts")
#: agent episodes whose states give the percentile bounds
BOUNDS_EPISODES = 10
#: most steps per bounds episode
BOUNDS_MAX_STEPS = 1000
#: percentiles of the visited states taken as a feature's range
BOUNDS_PERCENTILES = (0.5, 99.5)
#: the bounds episodes use seeds ``seed + BOUNDS_SEED_OFFSET + i`` (the runner's fit episodes use + 100000)
BOUNDS_SEED_OFFSET = 200_000


class GymAdapterError(ValueError):
    """An environment the adapter cannot wrap, or bad adapter arguments."""


def _names(given: Sequence[str] | None, n: int, prefix: str, what: str) -> tuple[str, ...]:
    if given is None:
        return tuple(f"{prefix}{i}" for i in range(n))
    if isinstance(given, str):
        given = [s.strip() for s in given.split(",")]
    names = tuple(given)
    if len(names) != n:
        raise GymAdapterError(f"{what}: the environment has {n}, got {len(names)} names ({', '.join(map(str, names))})")
    if not all(isinstance(s, str) and s.strip() for s in names):
        raise GymAdapterError(f"{what}: every name must be a non-empty string, got {names!r}")
    if len(set(names)) != len(names):
        dup = sorted({s for s in names if names.count(s) > 1})
        raise GymAdapterError(f"{what}: {dup[0]!r} is named twice")
    return names


def control_period_of(env: gym.Env, given: float | None = None) -> tuple[float, str]:
    """``(seconds, source)``: ``given``, else ``env.unwrapped.dt``, else ``1 / metadata["render_fps"]``."""
    candidates: list[tuple[Any, str]] = []
    if given is not None:
        candidates.append((given, "argument"))
    else:
        try:
            dt = getattr(env.unwrapped, "dt", None)
        except Exception:  # noqa: BLE001 - a property that fails (e.g. before reset): try the next source
            dt = None
        if dt is not None:
            candidates.append((dt, "env.unwrapped.dt"))
        fps = (getattr(env, "metadata", None) or {}).get("render_fps")
        if fps is None:
            fps = (getattr(env.unwrapped, "metadata", None) or {}).get("render_fps")
        if fps is not None:
            try:
                candidates.append((1.0 / float(fps), "1 / metadata['render_fps']"))
            except (TypeError, ValueError, ZeroDivisionError):
                pass
    for value, source in candidates:
        try:
            v = float(value)
        except (TypeError, ValueError):
            if source == "argument":
                raise GymAdapterError(f"control_period_s must be a number of seconds, got {value!r}") from None
            continue
        if math.isfinite(v) and v > 0:
            return v, source
        if source == "argument":
            raise GymAdapterError(f"control_period_s must be a positive finite number of seconds, got {value!r}")
    raise GymAdapterError("the environment says nothing about its control period (no env.unwrapped.dt, no positive "
                          "metadata['render_fps']); give it: control_period_s=SECONDS (CLI --control-period)")


class GymAdapter(XaiEnv):
    """A gymnasium environment with Box observations and Box or Discrete actions as an xaiframe environment
    (module docstring).

    ``env``: a ``gymnasium.Env`` or an id for ``gymnasium.make`` (``make_kwargs`` passed on).
    ``state_low``/``state_high``: fixed valid ranges (NaN entries are filled by :meth:`fit_state_bounds`);
    they override ``state_bounds`` for the features they give.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, env: gym.Env | str, *, feature_names: Sequence[str] | None = None,
                 action_names: Sequence[str] | None = None, control_period_s: float | None = None,
                 state_bounds: str = "space", state_low: Any = None, state_high: Any = None,
                 make_kwargs: dict[str, Any] | None = None, discrete_output: str | None = None,
                 output_range: tuple[float, float] | None = None) -> None:
        if state_bounds not in STATE_BOUNDS:
            raise GymAdapterError(f"state_bounds must be one of {', '.join(STATE_BOUNDS)}, got {state_bounds!r}")
        if isinstance(env, str):
            try:
                env = gym.make(env, **(make_kwargs or {}))
            except gym.error.Error as exc:
                raise GymAdapterError(f"gymnasium cannot make {env!r}: {exc}") from None
        elif not isinstance(env, gym.Env):
            raise GymAdapterError(f"env must be a gymnasium.Env or an id, got {type(env).__name__}")
        self.env = env
        obs_space, act_space = env.observation_space, env.action_space
        if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
            raise GymAdapterError(f"the adapter needs flat Box observations, the environment has {obs_space}")
        n_obs = int(obs_space.shape[0])
        self.feature_names = _names(feature_names, n_obs, "obs", "feature_names")
        self.discrete_actions: tuple[str, ...] | None = None
        self.discrete_output: str | None = None
        self.needs_output_range = False
        if isinstance(act_space, spaces.Discrete):
            n_act = int(act_space.n)
            if n_act < 2:
                raise GymAdapterError(f"a Discrete action space needs at least 2 actions, the environment has "
                                      f"{act_space}")
            self._discrete_start = int(act_space.start)
            labels = [str(self._discrete_start + i) for i in range(n_act)]
            self.discrete_actions = _names(action_names if action_names is not None else labels, n_act, "",
                                           "action_names")
            self.action_names = self.discrete_actions  # until set_discrete_output names the outputs
            a_low, a_high = np.zeros(n_act), np.ones(n_act)
        elif not isinstance(act_space, spaces.Box) or len(act_space.shape) != 1:
            raise GymAdapterError(f"the adapter needs flat Box or Discrete actions, the environment has {act_space}")
        else:
            a_low = np.asarray(act_space.low, dtype=np.float64)
            a_high = np.asarray(act_space.high, dtype=np.float64)
            if not (np.isfinite(a_low).all() and np.isfinite(a_high).all()) or np.any(a_high <= a_low):
                raise GymAdapterError(f"the action space needs finite bounds with low < high to scale policy outputs "
                                      f"in [-1, 1] to, got {a_low.tolist()} .. {a_high.tolist()}")
            n_act = int(act_space.shape[0])
            self.action_names = _names(action_names, n_act, "act", "action_names")
            if discrete_output is not None or output_range is not None:
                raise GymAdapterError(f"discrete_output/output_range go with a Discrete action space, the "
                                      f"environment's is {act_space}")
        self.feature_units = ("",) * n_obs
        self.action_units = ("",) * n_act
        self.action_low, self.action_high = a_low, a_high
        if self.discrete_actions is not None:
            self.set_discrete_output(discrete_output or "probs", output_range)
        self.control_period_s, self.control_period_source = control_period_of(env, control_period_s)
        self.state_bounds = state_bounds
        self.observation_space = obs_space
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self._physical_dtype = act_space.dtype
        self.render_mode = getattr(env, "render_mode", None)
        self.metadata = dict(getattr(env, "metadata", None) or {"render_modes": []})
        self.spec = getattr(env, "spec", None)  # gymnasium's: max_episode_steps for progress bars
        space_low = np.asarray(obs_space.low, dtype=np.float64)
        space_high = np.asarray(obs_space.high, dtype=np.float64)
        self.space_low, self.space_high = space_low, space_high
        finite = np.isfinite(space_low) & np.isfinite(space_high)
        low = np.where(finite, space_low, np.nan) if state_bounds == "space" else np.full(n_obs, np.nan)
        high = np.where(finite, space_high, np.nan) if state_bounds == "space" else np.full(n_obs, np.nan)
        source = ["observation space" if not np.isnan(v) else "unset" for v in low]
        for given, target, what in ((state_low, low, "state_low"), (state_high, high, "state_high")):
            if given is None:
                continue
            g = np.asarray(given, dtype=np.float64).reshape(-1)
            if g.shape != (n_obs,):
                raise GymAdapterError(f"{what} must have {n_obs} entries, got {g.shape[0]}")
            if np.isinf(g).any():
                raise GymAdapterError(f"{what} must be finite (NaN leaves an entry to the other sources), got {g}")
            target[~np.isnan(g)] = g[~np.isnan(g)]
            source = ["given" if not np.isnan(v) else s for v, s in zip(g, source)]
        self.state_low, self.state_high = low, high
        self.bounds_source: list[str] = source
        self._check_bounds()
        self._obs: np.ndarray | None = None

    # ------------------------------------------------------------ discrete
    def set_discrete_output(self, kind: str, output_range: tuple[float, float] | None = None) -> None:
        """Name the outputs ``<kind>.<action>`` and set their range (``[0, 1]`` for probabilities; else
        ``output_range``, or :meth:`fit_output_range` later, ``needs_output_range`` until then)."""
        if self.discrete_actions is None:
            raise GymAdapterError("set_discrete_output: the environment's actions are not Discrete")
        if kind not in OUTPUT_KINDS:
            raise GymAdapterError(f"discrete_output must be one of {', '.join(OUTPUT_KINDS)}, got {kind!r}")
        n = len(self.discrete_actions)
        self.discrete_output = kind
        self.action_names = output_names(kind, self.discrete_actions)
        if kind == "probs":
            lo, hi = 0.0, 1.0
        elif output_range is not None:
            try:
                lo, hi = (float(v) for v in output_range)
            except (TypeError, ValueError):
                raise GymAdapterError(f"output_range must be (low, high), got {output_range!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise GymAdapterError(f"output_range must be finite with low < high, got {output_range!r}")
        else:
            lo, hi = 0.0, 1.0  # provisional: the argmax the environment applies does not depend on it
        self.needs_output_range = kind != "probs" and output_range is None
        self.action_low, self.action_high = np.full(n, lo), np.full(n, hi)

    def fit_output_range(self, black_box: Any, *, seed: int = 0, episodes: int = BOUNDS_EPISODES,
                         max_steps: int = BOUNDS_MAX_STEPS) -> dict[str, Any]:
        """The discrete outputs' range from the agent's own seeded episodes (those of :meth:`fit_state_bounds`):
        the lowest and highest value any output takes on the states visited (:func:`observed_range`)."""
        if self.discrete_actions is None or not self.needs_output_range:
            return {}
        states = [run_episode(self, black_box, seed + BOUNDS_SEED_OFFSET + i, max_steps).states
                  for i in range(int(episodes))]
        X = np.concatenate(states)
        lo, hi = observed_range(black_box(X))
        self.set_discrete_output(str(self.discrete_output), (lo, hi))
        return {"output_range": [lo, hi], "episodes": int(episodes), "steps": len(X),
                "seeds": [seed + BOUNDS_SEED_OFFSET, seed + BOUNDS_SEED_OFFSET + int(episodes) - 1]}

    # ------------------------------------------------------------------ bounds
    def _check_bounds(self) -> None:
        ok = ~(np.isnan(self.state_low) | np.isnan(self.state_high))
        bad = ok & (self.state_high < self.state_low)
        if bad.any():
            i = int(np.argmax(bad))
            raise GymAdapterError(f"feature {self.feature_names[i]!r}: state_low {self.state_low[i]} is above "
                                  f"state_high {self.state_high[i]}")

    @property
    def needs_state_bounds(self) -> bool:
        """True while some feature has no valid range yet (call :meth:`fit_state_bounds`)."""
        return bool(np.isnan(self.state_low).any() or np.isnan(self.state_high).any())

    def fit_state_bounds(self, black_box: Any, *, seed: int = 0, episodes: int = BOUNDS_EPISODES,
                         max_steps: int = BOUNDS_MAX_STEPS,
                         percentiles: tuple[float, float] = BOUNDS_PERCENTILES) -> dict[str, Any]:
        """Fill the unset ranges from the agent's own rollouts (module docstring); returns what was done.

        ``black_box`` maps states to physical actions (an xaiframe ``BlackBox``). The returned dict
        (``episodes``, ``steps``, ``seeds``, ``percentiles``, ``features``) goes into the agent's description.
        """
        todo = np.isnan(self.state_low) | np.isnan(self.state_high)
        if not todo.any():
            return {"episodes": 0, "steps": 0, "features": []}
        states = [run_episode(self, black_box, seed + BOUNDS_SEED_OFFSET + i, max_steps).states
                  for i in range(int(episodes))]
        X = np.concatenate(states) if states else np.zeros((0, len(self.feature_names)))
        if len(X) == 0:
            raise GymAdapterError("the agent's rollouts visited no states to take the state bounds from")
        lo, hi = np.percentile(X, percentiles[0], axis=0), np.percentile(X, percentiles[1], axis=0)
        narrow = (hi - lo) < 1e-6
        mid = 0.5 * (lo + hi)
        lo, hi = np.where(narrow, mid - 1e-3, lo), np.where(narrow, mid + 1e-3, hi)
        lo = np.where(np.isfinite(self.space_low), np.maximum(lo, self.space_low), lo)
        hi = np.where(np.isfinite(self.space_high), np.minimum(hi, self.space_high), hi)
        self.state_low = np.where(todo, lo, self.state_low)
        self.state_high = np.where(todo, hi, self.state_high)
        self.bounds_source = [f"rollout percentiles {percentiles[0]:g}-{percentiles[1]:g} %" if t else s
                              for t, s in zip(todo, self.bounds_source)]
        self._check_bounds()
        return {"episodes": int(episodes), "steps": len(X), "max_steps": int(max_steps),
                "seeds": [seed + BOUNDS_SEED_OFFSET, seed + BOUNDS_SEED_OFFSET + int(episodes) - 1],
                "percentiles": list(percentiles),
                "features": [n for n, t in zip(self.feature_names, todo) if t]}

    # --------------------------------------------------------------- gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = np.asarray(obs)
        return obs, info

    def step(self, action: Any):
        """One step with ``action`` in policy units ``[-1, 1]`` (clipped), applied in physical units; for
        Discrete actions the argmax of the ``n`` outputs (in policy units, not clipped) is the action taken."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (len(self.action_names),):
            raise ValueError(f"action must have {len(self.action_names)} entries ({', '.join(self.action_names)}), "
                             f"got shape {np.shape(action)}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a}")
        if self.discrete_actions is not None:
            physical = np.asarray(self._discrete_start + int(chosen(a)[0]), dtype=self._physical_dtype)
        else:
            physical = self.scale_action(a).astype(self._physical_dtype)
        obs, reward, terminated, truncated, info = self.env.step(physical)
        self._obs = np.asarray(obs)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()

    # ---------------------------------------------------------------- xaiframe
    def current_state(self) -> np.ndarray:
        """The last observation as float64 (exactly what the agent saw)."""
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return np.asarray(self._obs, dtype=np.float64).copy()

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` states drawn uniformly in ``[state_low, state_high]`` with ``rng``, shape ``(n, n_features)``."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        if self.needs_state_bounds:
            unset = [f for f, lo, hi in zip(self.feature_names, self.state_low, self.state_high)
                     if np.isnan(lo) or np.isnan(hi)]
            raise GymAdapterError(f"features {', '.join(unset)} have no valid range yet (the observation space is "
                                  f"unbounded there): call fit_state_bounds(black_box) or give state_low/state_high")
        return rng.uniform(self.state_low, self.state_high, size=(int(n), len(self.feature_names)))

    def describe(self) -> dict[str, Any]:
        """What the adapter wraps, for ``run.json`` and messages."""
        spec = getattr(self.env, "spec", None)
        return {"gym_id": getattr(spec, "id", None), "class": type(self.env.unwrapped).__name__,
                "control_period_s": self.control_period_s, "control_period_source": self.control_period_source,
                "state_bounds": self.state_bounds, "bounds_source": list(self.bounds_source),
                "max_episode_steps": getattr(spec, "max_episode_steps", None),
                **({"discrete_actions": list(self.discrete_actions), "discrete_output": self.discrete_output}
                   if self.discrete_actions is not None else {})}
