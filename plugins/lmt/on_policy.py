"""On-policy training states for the LMT: fit the tree where the agent goes (issue 25, item 1).

The explained steps lie on the agent's own trajectories, so the training set is built there:

* ``agent``: the agent's episodes from many seeds;
* ``action_noise``: episodes where Gaussian noise is added to the agent's action (the states it reaches
  when it is pushed slightly off its course);
* ``kick``: DAgger-style recovery: from a random step the agent's actions are replaced by random ones for a
  few steps, then the agent recovers; the states from the kick on are kept;
* ``state_noise``: a jittered copy of each rollout state (a tube around the trajectories);
* ``hybrid`` (``hybrid_rows``, off by default): a rollout state whose features in a random coalition (of a
  uniformly drawn size, as the Shapley kernel weighs sizes alike) are replaced by those of a sampled state: the
  hybrid points ``(x_S, b_~S)`` at which interventional SHAP of the tree queries it, so ``lmt_shap`` explains
  a tree that is right there too, not only on the trajectories;

every state labelled by the black box. Then ``rounds`` of refinement driven by trajectory gaps (the iterative
H-LMT of Paper C Algorithm 2 with on-trajectory candidates instead of uniform ones): build the tree, roll
fresh agent episodes and DAgger episodes (the tree acts at random half of the steps), and add the states
where the tree is furthest from the agent (``refine_agent`` / ``refine_dagger``) with neighbours
(``refine_noise``). The best round on separate validation episodes (share of untrusted steps) is kept.

Every row records its provenance (``kind``, the episode ``seed``, the ``step``); episode seeds come from a
range of their own (``episode_seed``: from 10**10 on, far above any run or held-out seed), and all noise from
streams seeded by ``random_state``, so one seed gives one training set and one tree.
"""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from xaiframe.core.blackbox import BlackBox

from .tree import LinearModelTree

__all__ = ["KINDS", "INTEGER_FIELDS", "CHOICE_FIELDS", "OnPolicySpec", "OnPolicyData", "OnPolicyResult",
           "check_on_policy", "resolve_on_policy", "episode_seed", "collect_on_policy", "trajectory_gap_pct",
           "build_on_policy"]

KINDS = ("random", "agent", "action_noise", "kick", "state_noise", "refine_agent", "refine_dagger", "refine_noise",
         "validation", "hybrid")
_KIND = {k: i for i, k in enumerate(KINDS)}
#: first episode seed of the on-policy rollouts; seed(kind, i) = base + random_state * 10**6 + kind * 10**5 + i
SEED_BASE = 10**10
_STREAM = 0x0F_0111  # noise streams: default_rng([random_state, _STREAM, kind, i])
MAX_ON_POLICY_EPISODES = 5_000


@dataclass(frozen=True)
class OnPolicySpec:
    """How many rollouts of each kind, how strong the perturbations, how many refinement rounds."""

    episodes: int = 100  #: plain agent episodes
    noise_episodes: int = 50  #: agent episodes with action noise
    action_noise: float = 0.1  #: its standard deviation, as a fraction of each action's range
    kick_episodes: int = 50  #: perturb-and-recover episodes
    kick_steps: int = 10  #: random actions per kick
    state_noise: float = 0.01  #: jitter of the state-noise copies, fraction of each feature's spread on the rollouts
    state_copies: int = 1  #: jittered copies per rollout state
    rounds: int = 2  #: refinement rounds after the first build
    refine_episodes: int = 10  #: per round: fresh agent episodes, and as many DAgger episodes
    refine_fraction: float = 0.2  #: share of a round's rollout states added, worst gap first
    refine_copies: int = 4  #: each added state counts this often (itself and neighbours)
    validation_episodes: int = 10  #: episodes that pick the best round
    threshold: float = 0.05  #: trust threshold for the validation share (fraction of an action's range)
    max_steps: int | None = None  #: episode length cap (None: the environment's)
    #: interventional hybrids: rollout states with a random subset of their features taken from a donor state,
    #: the points where SHAP of the tree (``lmt_shap``) evaluates it; 0: none
    hybrid_rows: int = 0
    #: where the donors come from, as the background ``lmt_shap`` explains against: ``"sampled"`` (states of the
    #: domain's box: ``shap_kernel``'s default background) or ``"rollouts"`` (other rollout states: a background
    #: of trajectory states, ``use_trajectory_states=True``, as docking's)
    hybrid_donors: str = "sampled"


_LIMITS = {"episodes": (1, MAX_ON_POLICY_EPISODES), "noise_episodes": (0, MAX_ON_POLICY_EPISODES),
           "kick_episodes": (0, MAX_ON_POLICY_EPISODES), "kick_steps": (1, 10_000), "state_copies": (0, 100),
           "rounds": (0, 50), "refine_episodes": (1, MAX_ON_POLICY_EPISODES), "refine_copies": (1, 1_000),
           "validation_episodes": (1, MAX_ON_POLICY_EPISODES), "hybrid_rows": (0, 10_000_000)}
#: the integer fields of OnPolicySpec (a parser reads ``NAME=DIGITS`` for these as int)
INTEGER_FIELDS = (*_LIMITS, "max_steps")
#: the string fields and their choices
CHOICE_FIELDS = {"hybrid_donors": ("sampled", "rollouts")}
_FLOATS = {"action_noise": (0.0, 1.0), "state_noise": (0.0, 1.0), "refine_fraction": (0.0, 1.0),
           "threshold": (1e-6, 1.0)}


def check_on_policy(value: Any, name: str = "on_policy") -> None:
    """None/False (off), True (the defaults) or a mapping of :class:`OnPolicySpec` fields; ``ValueError`` else."""
    resolve_on_policy(value, name)


def resolve_on_policy(value: Any, name: str = "on_policy") -> OnPolicySpec | None:
    """The spec ``value`` stands for (None when off), every field checked."""
    if value is None or value is False:
        return None
    if value is True:
        return OnPolicySpec()
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be None, true or a mapping of {', '.join(f.name for f in fields(OnPolicySpec))};"
                         f" got {type(value).__name__}")
    known = {f.name for f in fields(OnPolicySpec)}
    unknown = sorted(set(map(str, value)) - known)
    if unknown:
        raise ValueError(f"{name}: unknown setting(s) {unknown}; known: {sorted(known)}")
    for k, v in value.items():
        if k in _LIMITS:
            lo, hi = _LIMITS[k]
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= int(v) <= hi:
                raise ValueError(f"{name}.{k} must be an integer in [{lo}, {hi}], got {v!r}")
        elif k in _FLOATS:
            lo, hi = _FLOATS[k]
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not lo <= float(v) <= hi:
                raise ValueError(f"{name}.{k} must be a number in [{lo}, {hi}], got {v!r}")
        elif k in CHOICE_FIELDS:
            if v not in CHOICE_FIELDS[k]:
                raise ValueError(f"{name}.{k} must be one of {list(CHOICE_FIELDS[k])}, got {v!r}")
        elif k == "max_steps" and v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))
                                                     or int(v) < 1):
            raise ValueError(f"{name}.max_steps must be None or a positive integer, got {v!r}")
    return OnPolicySpec(**{k: (float(v) if k in _FLOATS else v) for k, v in value.items()})


def episode_seed(random_state: int | None, kind: str, i: int) -> int:
    """The seed of the ``i``-th on-policy episode of ``kind``: a range no run, fit or held-out episode uses."""
    return SEED_BASE + int(random_state or 0) * 10**6 + _KIND[kind] * 10**5 + int(i)


def _noise_rng(random_state: int | None, kind: str, i: int) -> np.random.Generator:
    return np.random.default_rng([int(random_state or 0), _STREAM, _KIND[kind], int(i)])


@dataclass
class OnPolicyData:
    """Training rows with their provenance: ``kind`` (index into ``KINDS``), episode ``seed``, ``step``."""

    X: np.ndarray
    kind: np.ndarray
    seed: np.ndarray
    step: np.ndarray

    @classmethod
    def empty(cls, n_features: int) -> "OnPolicyData":
        return cls(np.zeros((0, n_features)), np.zeros(0, np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int32))

    def __len__(self) -> int:
        return len(self.X)

    def concat(self, *others: "OnPolicyData") -> "OnPolicyData":
        parts = [self, *others]
        return OnPolicyData(np.concatenate([p.X for p in parts]), np.concatenate([p.kind for p in parts]),
                            np.concatenate([p.seed for p in parts]), np.concatenate([p.step for p in parts]))

    def of_kind(self, kind: str) -> np.ndarray:
        """Boolean mask of the rows of ``kind``."""
        return self.kind == _KIND[kind]

    def summary(self) -> dict[str, Any]:
        """Rows per kind and the episode seeds they come from (first, last, count), for a tree's metadata."""
        out: dict[str, Any] = {}
        for k in KINDS:
            m = self.of_kind(k)
            if m.any():
                s = np.unique(self.seed[m])
                out[k] = {"rows": int(m.sum()), "episodes": int(len(s)), "first_seed": int(s[0]),
                          "last_seed": int(s[-1])}
        return out


def _drive(env: Any, policy: Callable[[int, np.ndarray], np.ndarray], seed: int, max_steps: int | None,
           kind: str, keep_from: int = 0) -> OnPolicyData:
    """One episode from ``reset(seed)`` with ``policy(step, state) -> physical action``; the states from ``keep_from``."""
    obs, _ = env.reset(seed=int(seed))
    states = []
    step = 0
    done = False
    while not done and (max_steps is None or step < max_steps):
        x = np.asarray(obs, dtype=np.float64)
        a = np.asarray(policy(step, x), dtype=np.float64)
        obs, _, terminated, truncated, _ = env.step(env.unscale_action(a).astype(np.float32))
        states.append(x)
        done = bool(terminated or truncated)
        step += 1
    X = np.array(states).reshape(-1, len(env.feature_names))[keep_from:]
    n = len(X)
    return OnPolicyData(X, np.full(n, _KIND[kind], np.uint8), np.full(n, int(seed), np.int64),
                        np.arange(keep_from, keep_from + n, dtype=np.int32))


def _agent_policy(agent: BlackBox) -> Callable[[int, np.ndarray], np.ndarray]:
    return lambda step, x: agent(x[None, :])[0]


def _jitter(src: OnPolicyData, copies: int, scale: np.ndarray, rng: np.random.Generator, kind: str) -> OnPolicyData:
    """``copies`` jittered copies of each row (normal noise of std ``scale`` per feature), provenance of the source."""
    if copies < 1 or len(src) == 0:
        return OnPolicyData.empty(src.X.shape[1])
    X = np.repeat(src.X, copies, axis=0)
    X = X + rng.normal(size=X.shape) * scale
    n = len(X)
    return OnPolicyData(X, np.full(n, _KIND[kind], np.uint8), np.repeat(src.seed, copies), np.repeat(src.step, copies))


def collect_on_policy(env: Any, agent: BlackBox, spec: OnPolicySpec, random_state: int | None,
                      frozen: Sequence[int] = (), progress: bool = False) -> tuple[OnPolicyData, np.ndarray]:
    """The first on-policy set: agent, action-noise, kick and state-noise rows; and each feature's jitter scale.

    ``frozen`` features (e.g. ones the tree excludes, like a contact flag) keep their value in jittered copies.
    """
    low, high = np.asarray(env.action_low, np.float64), np.asarray(env.action_high, np.float64)
    span = high - low
    ms = spec.max_steps
    say = (lambda m: print(m, file=sys.stderr)) if progress else (lambda m: None)
    t0 = time.perf_counter()
    parts = [_drive(env, _agent_policy(agent), episode_seed(random_state, "agent", i), ms, "agent")
             for i in range(spec.episodes)]
    lengths = [len(p) for p in parts] or [1]
    say(f"on-policy: {spec.episodes} agent episodes ({sum(lengths)} states) in {time.perf_counter() - t0:.1f} s")
    for i in range(spec.noise_episodes):
        rng = _noise_rng(random_state, "action_noise", i)

        def noisy(step: int, x: np.ndarray, rng: np.random.Generator = rng) -> np.ndarray:
            a = agent(x[None, :])[0]
            return np.clip(a + rng.normal(size=a.shape) * spec.action_noise * span, low, high)

        parts.append(_drive(env, noisy, episode_seed(random_state, "action_noise", i), ms, "action_noise"))
    typical = int(np.median(lengths))
    for i in range(spec.kick_episodes):
        rng = _noise_rng(random_state, "kick", i)
        t_kick = int(rng.integers(0, max(1, typical - spec.kick_steps)))
        kick_actions = rng.uniform(low, high, size=(spec.kick_steps, len(low)))

        def kicked(step: int, x: np.ndarray, t_kick: int = t_kick, kick: np.ndarray = kick_actions) -> np.ndarray:
            if t_kick <= step < t_kick + len(kick):
                return kick[step - t_kick]
            return agent(x[None, :])[0]

        parts.append(_drive(env, kicked, episode_seed(random_state, "kick", i), ms, "kick", keep_from=t_kick))
    data = parts[0].concat(*parts[1:]) if parts else OnPolicyData.empty(len(env.feature_names))
    scale = data.X.std(axis=0) if len(data) else np.zeros(len(env.feature_names))
    scale[list(frozen)] = 0.0
    if spec.state_copies and spec.state_noise > 0:
        data = data.concat(_jitter(data, spec.state_copies, spec.state_noise * scale,
                                   _noise_rng(random_state, "state_noise", 0), "state_noise"))
    if spec.hybrid_rows:
        data = data.concat(_hybrids(env, data, spec.hybrid_rows, _noise_rng(random_state, "hybrid", 0),
                                    spec.hybrid_donors))
    say(f"on-policy: {len(data)} training states in {time.perf_counter() - t0:.1f} s")
    return data, scale


def _hybrids(env: Any, data: OnPolicyData, n: int, rng: np.random.Generator, donors: str = "sampled"
             ) -> OnPolicyData:
    """``n`` hybrid rows: a rollout row (agent, action-noise or kick) with a random coalition of its features
    kept and the rest taken from a donor: a state of ``env.sample_states`` (``donors="sampled"``) or another
    rollout row (``"rollouts"``); provenance of the kept rollout row."""
    src = np.flatnonzero(np.isin(data.kind, [_KIND["agent"], _KIND["action_noise"], _KIND["kick"]]))
    if n < 1 or len(src) == 0:
        return OnPolicyData.empty(data.X.shape[1])
    F = data.X.shape[1]
    pick = src[rng.integers(0, len(src), size=n)]
    if donors == "rollouts":
        B = data.X[src[rng.integers(0, len(src), size=n)]]
    else:
        B = np.asarray(env.sample_states(n, rng), dtype=np.float64).reshape(n, F)
    size = rng.integers(1, F, size=n) if F > 1 else np.ones(n, dtype=np.int64)  # 1 .. F-1 features kept
    keep = np.argsort(rng.random((n, F)), axis=1) < size[:, None]
    X = np.where(keep, data.X[pick], B)
    return OnPolicyData(X, np.full(n, _KIND["hybrid"], np.uint8), data.seed[pick], data.step[pick])


def trajectory_gap_pct(tree: LinearModelTree, X: np.ndarray, A: np.ndarray, low: np.ndarray,
                       high: np.ndarray) -> np.ndarray:
    """Per state, the tree's largest gap to the agent's action over the outputs, in % of the action's range."""
    span = np.asarray(high, np.float64) - np.asarray(low, np.float64)
    judged = span > 0
    gap = np.abs(tree.predict(X) - A)[:, judged] / span[judged] * 100.0
    return gap.max(axis=1) if gap.shape[1] else np.zeros(len(X))


@dataclass
class OnPolicyResult:
    """The kept tree, its training rows (provenance included) and labels, the per-round record."""

    tree: LinearModelTree
    data: OnPolicyData
    Y: np.ndarray
    best_round: int
    history: list[dict[str, Any]] = field(default_factory=list)
    spec: dict[str, Any] = field(default_factory=dict)


def build_on_policy(black_box: BlackBox, env: Any, make_tree: Callable[[], LinearModelTree], spec: OnPolicySpec,
                    random_state: int | None, X_fixed: np.ndarray, Y_fixed: np.ndarray, frozen: Sequence[int] = (),
                    progress: bool = False,
                    initial: tuple[OnPolicyData, np.ndarray] | None = None) -> OnPolicyResult:
    """Collect the on-policy set, build, refine ``spec.rounds`` times where the trajectory gap is largest.

    ``X_fixed``/``Y_fixed`` (e.g. the random states of ``n_samples``) are part of every round's training data,
    as ``random`` rows. The tree of the round with the lowest untrusted share on the validation episodes
    (ties: the earlier round) is returned. ``initial``: the result of :func:`collect_on_policy` for these
    arguments, when already at hand (a benchmark builds several trees from one collection).
    """
    low, high = np.asarray(env.action_low, np.float64), np.asarray(env.action_high, np.float64)
    say = (lambda m: print(m, file=sys.stderr)) if progress else (lambda m: None)
    data, scale = initial if initial is not None else collect_on_policy(env, black_box, spec, random_state, frozen,
                                                                         progress)
    n_f = data.X.shape[1]
    fixed = OnPolicyData(np.asarray(X_fixed, np.float64).reshape(-1, n_f), np.zeros(len(X_fixed), np.uint8),
                         np.full(len(X_fixed), -1, np.int64), np.full(len(X_fixed), -1, np.int32))
    data = fixed.concat(data)
    n_o = len(black_box.output_names)
    Y = np.concatenate([np.asarray(Y_fixed, np.float64).reshape(len(fixed), n_o), black_box(data.X[len(fixed):])])
    val = [_drive(env, _agent_policy(black_box), episode_seed(random_state, "validation", i), spec.max_steps,
                  "validation") for i in range(spec.validation_episodes)]
    X_val = np.concatenate([v.X for v in val])
    A_val = black_box(X_val)
    best: tuple[float, int, LinearModelTree, int] | None = None
    history: list[dict[str, Any]] = []
    thr = 100.0 * spec.threshold
    for r in range(spec.rounds + 1):
        t0 = time.perf_counter()
        tree = make_tree().fit(data.X, Y)
        gap = trajectory_gap_pct(tree, X_val, A_val, low, high)
        rec = {"round": r, "n_train": int(len(data)), "validation_untrusted_share": float((gap > thr).mean()),
               "validation_gap_pct_mean": float(gap.mean()), "leaves": int(tree.structure()["leaves"]),
               "build_s": round(time.perf_counter() - t0, 3), "added": 0}
        history.append(rec)
        if best is None or rec["validation_untrusted_share"] < best[0]:
            best = (rec["validation_untrusted_share"], r, tree, len(data))
        say(f"on-policy round {r}: {len(data)} states, {rec['leaves']} leaves, validation untrusted "
            f"{100 * rec['validation_untrusted_share']:.1f} % ({rec['build_s']:.1f} s)")
        if r == spec.rounds:
            break
        cand = []
        for i in range(spec.refine_episodes):
            k = r * spec.refine_episodes + i
            cand.append(_drive(env, _agent_policy(black_box), episode_seed(random_state, "refine_agent", k),
                               spec.max_steps, "refine_agent"))
            rng = _noise_rng(random_state, "refine_dagger", k)

            def mixed(step: int, x: np.ndarray, rng: np.random.Generator = rng, tree: LinearModelTree = tree
                      ) -> np.ndarray:  # DAgger with beta = 0.5: the tree acts on a random half of the steps
                return tree.predict(x[None, :])[0] if rng.random() < 0.5 else black_box(x[None, :])[0]

            cand.append(_drive(env, mixed, episode_seed(random_state, "refine_dagger", k), spec.max_steps,
                               "refine_dagger"))
        pool = cand[0].concat(*cand[1:])
        A_pool = black_box(pool.X)
        g = trajectory_gap_pct(tree, pool.X, A_pool, low, high)
        n_add = int(round(spec.refine_fraction * len(pool)))
        worst = np.sort(np.argsort(-g, kind="stable")[:n_add])
        worst = worst[g[worst] > 0.5 * thr]  # states the tree already gets right add nothing
        picked = OnPolicyData(pool.X[worst], pool.kind[worst], pool.seed[worst], pool.step[worst])
        extra = picked.concat(_jitter(picked, spec.refine_copies - 1, spec.state_noise * scale,
                                      _noise_rng(random_state, "refine_noise", r), "refine_noise"))
        data = data.concat(extra)
        Y = np.concatenate([Y, A_pool[worst], black_box(extra.X[len(picked):])])
        rec["added"] = int(len(extra))
    assert best is not None
    _, r_best, tree, n_rows = best
    data = OnPolicyData(data.X[:n_rows], data.kind[:n_rows], data.seed[:n_rows], data.step[:n_rows])
    return OnPolicyResult(tree, data, Y[:n_rows], r_best, history, asdict(spec))
