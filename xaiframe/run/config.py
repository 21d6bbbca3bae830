"""One run's configuration: :class:`RunConfig`, checked once, before any work, for every mode."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from xaiframe.core.explainer import Explainer
from xaiframe.core.explanation import jsonable
from xaiframe.core.limits import MAX_EPISODES, MAX_FIT_EPISODES, MAX_SEED, MAX_STEPS, check_count
from xaiframe.core.names import check_name
from xaiframe.run.faithfulness import LEVELS as METRIC_LEVELS
from xaiframe.run.faithfulness import FaithfulnessConfig
from xaiframe.run.trust import DEFAULT_TRUST_THRESHOLD, check_trust_threshold

#: metric levels ``run_explained(metrics=...)`` and ``xaiframe compare --metrics`` accept
METRICS_CHOICES = ("none",) + tuple(METRIC_LEVELS)


#: states whose mean is the metrics' baseline (the draw of Kernel SHAP's default background)
BASELINE_STATES = 2000


#: run.json fields the runner writes itself; ``extra_meta`` may not use them
OWN_META_KEYS = frozenset({"format", "format_version", "env", "agent", "seed", "control_period_s", "feature_names",
                            "feature_units", "action_names", "action_units", "state_low", "state_high",
                            "action_low", "action_high", "started_at", "finished", "finished_at", "trust_threshold",
                            "methods", "episodes_requested", "max_steps", "fit_episodes", "metrics", "fallback",
                            "live", "episode_seeds", "backend", "failed_episodes"})


def check_extra_meta(extra_meta: Any) -> None:
    """``extra_meta`` is ``None`` or a mapping of new string keys to JSON-able values; ``ValueError`` otherwise."""
    if extra_meta is None:
        return
    if not isinstance(extra_meta, Mapping):
        raise TypeError(f"extra_meta must be a mapping, got {type(extra_meta).__name__}")
    for key, value in extra_meta.items():
        if not isinstance(key, str) or key in OWN_META_KEYS:
            raise ValueError(f"extra_meta key {key!r} is not allowed (run.json's own fields: "
                             f"{', '.join(sorted(OWN_META_KEYS))})")
        try:
            json.dumps(jsonable(value), allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"extra_meta[{key!r}] cannot be written as JSON: {exc}") from None


def check_episode_seeds(seeds: Any) -> list[int]:
    """``seeds`` as a list of distinct episode seeds, 1 to ``MAX_EPISODES`` of them, each 0 to ``MAX_SEED``;
    ``ValueError`` naming the problem (checked before any work)."""
    if isinstance(seeds, (str, bytes)) or not isinstance(seeds, Iterable):
        raise TypeError(f"episode_seeds must be a list of integers, got {type(seeds).__name__}")
    out = [check_count(v, "episode seed", 0, MAX_SEED) for v in seeds]
    if not 1 <= len(out) <= MAX_EPISODES:
        raise ValueError(f"episode_seeds must hold 1 to {MAX_EPISODES:,} seeds, got {len(out):,}")
    seen: set[int] = set()
    for v in out:
        if v in seen:
            raise ValueError(f"episode seed {v} is given twice: each seed is one episode")
        seen.add(v)
    return out


def check_metrics(metrics: Any, every: Any) -> tuple[FaithfulnessConfig | None, int]:
    """``(config or None for "none", every)`` checked before any work; ``ValueError`` naming the argument."""
    if isinstance(metrics, FaithfulnessConfig):
        config: FaithfulnessConfig | None = metrics
    elif isinstance(metrics, str) and metrics in METRICS_CHOICES:
        config = None if metrics == "none" else FaithfulnessConfig(level=metrics)
    else:
        raise ValueError(f"metrics must be one of {', '.join(METRICS_CHOICES)} (or a FaithfulnessConfig), got "
                         f"{metrics!r}")
    return config, check_count(every, "metrics_every", 1, MAX_STEPS)


def is_surrogate(explainer: Any) -> bool:
    """Whether ``explainer`` explains a surrogate of the agent (``tags.surrogate``), so its steps get a trust check."""
    return bool(getattr(getattr(explainer, "tags", None), "surrogate", False))


def check_fallback(fallback: Any, explainers: Mapping[str, Explainer]) -> tuple[str | None, Explainer | None]:
    """``(name, instance)`` of the fallback, checked before any work; ``(None, None)`` without one."""
    if fallback is None:
        return None, None
    if isinstance(fallback, str):
        if fallback not in explainers:
            raise ValueError(f"fallback {fallback!r} is not one of the explainers ({', '.join(explainers)}); pass "
                             f"the fallback explainer itself to fit it for the fallback only")
        name, explainer = fallback, explainers[fallback]
    elif isinstance(fallback, Explainer):
        name = getattr(fallback, "name", "")
        check_name(name, "fallback explainer name")
        explainer = fallback
    else:
        raise TypeError(f"fallback must be None, an explainer name or an Explainer, got {type(fallback).__name__}")
    tags = getattr(explainer, "tags", None)
    if getattr(tags, "kind", None) != "attribution":
        raise ValueError(f"fallback {name!r} gives {getattr(tags, 'kind', None)} explanations; the fallback must be "
                         f"an attribution method (e.g. shap_kernel)")
    if is_surrogate(explainer):
        raise ValueError(f"fallback {name!r} is itself a surrogate (tags.surrogate): it would need the same trust "
                         f"check; choose a method that explains the agent directly (e.g. shap_kernel)")
    if name in explainers and explainers[name] is not explainer:
        raise ValueError(f"fallback explainer {name!r} is another instance than the explainer {name!r} of the "
                         f"comparison; pass the name {name!r} to reuse that one")
    surrogates = [n for n, e in explainers.items() if is_surrogate(e)]
    if not surrogates:
        raise ValueError(f"fallback {name!r} was given, but no explainer of the comparison is a surrogate (e.g. lmt, "
                         f"cfe): there is no untrusted step to fall back on")
    for n in surrogates:
        if f"{n}_fallback" in explainers:
            raise ValueError(f"explainer name {n}_fallback clashes with the fallback records of {n!r} "
                             f"(records/{n}_fallback.csv); rename it")
    return name, explainer


#: ``fit_episodes`` of :func:`~xaiframe.run.runner.run_explained` when the configuration leaves it to the mode
DEFAULT_FIT_EPISODES = 5


@dataclass(frozen=True)
class RunConfig:
    """How one run goes: episodes, seeds, trust, fallback, metrics, folder and backend; checked when made.

    Every mode takes one: :func:`~xaiframe.run.runner.run_explained` and
    :func:`~xaiframe.run.runner.compare` (``xaiframe compare``) use every field;
    :func:`~xaiframe.live.loop.run_live` (``xaiframe live``) uses ``seed``, ``episodes``,
    ``fit_episodes``, ``trust_threshold``, ``overwrite``, ``progress`` and ``extra_meta``;
    :func:`~xaiframe.dataset.explain_dataset` (``xaiframe explain-dataset``) uses
    ``overwrite``, ``progress`` and ``backend``. A mode given a field it does not use
    away from its default refuses it (:meth:`check_unused`) rather than ignore it.

    A bad value is a ``ValueError`` (or ``TypeError``) naming the field, raised here,
    before any work: the one place a run's options are checked.

    Fields:
        episodes: episodes to run (1 to ``MAX_EPISODES``); ``None``: the mode's default
            (one episode; a duration for live mode). With ``episode_seeds`` it is their count.
        max_steps: steps per episode at most (``None``: the environment's own limit).
        seed: the run's seed (0 to ``MAX_SEED``): episode ``i`` starts from ``reset(seed=seed + i)``,
            the fit episodes from ``seed + 100000 + j``, and the metrics' draws from it.
        episode_seeds: distinct reset seeds, one episode each (replaces ``seed + i``).
        fit_episodes: agent episodes whose states the explainers are fitted on (0 to
            ``MAX_FIT_EPISODES``); ``None``: the environment's own (``EnvSpec.fit_episodes``),
            or ``DEFAULT_FIT_EPISODES`` where there is no environment spec.
        trust_threshold: a surrogate's gap to the agent, as a fraction of each action's range
            in (0, 1], above which a step is untrusted.
        fallback: an attribution method asked on every untrusted step: an explainer's name,
            or an :class:`~xaiframe.Explainer` fitted for the fallback only.
        metrics: ``"none"``, ``"fast"``, ``"full"`` or a :class:`~xaiframe.run.faithfulness.FaithfulnessConfig`.
        metrics_every: measure steps ``0, k, 2k, ...`` of each episode (1 to ``MAX_STEPS``).
        overwrite: replace a previous xaiframe run in the output folder.
        progress: show a progress bar on a terminal.
        backend: an open :mod:`xaiframe.distributed` backend (``None``: in this process).
        extra_meta: more JSON-able top-level fields for ``run.json``.
    """

    episodes: int | None = None
    max_steps: int | None = None
    seed: int = 0
    episode_seeds: tuple[int, ...] | None = None
    fit_episodes: int | None = None
    trust_threshold: float = DEFAULT_TRUST_THRESHOLD
    fallback: str | Explainer | None = None
    metrics: str | FaithfulnessConfig = "fast"
    metrics_every: int = 1
    overwrite: bool = False
    progress: bool = True
    backend: Any = None
    extra_meta: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:  # frozen: normalised values are set once, here
            object.__setattr__(self, name, value)

        if self.episodes is not None:
            put("episodes", check_count(self.episodes, "episodes", 1, MAX_EPISODES))
        if self.episode_seeds is not None:
            seeds = tuple(check_episode_seeds(self.episode_seeds))
            if self.episodes not in (None, 1, len(seeds)):
                raise ValueError(f"give episodes or episode_seeds, not both (episodes={self.episodes}, "
                                 f"{len(seeds)} episode seeds)")
            put("episode_seeds", seeds)
            put("episodes", len(seeds))
        if self.max_steps is not None:
            put("max_steps", check_count(self.max_steps, "max_steps", 1, MAX_STEPS))
        put("seed", check_count(self.seed, "seed", 0, MAX_SEED))
        if self.fit_episodes is not None:
            put("fit_episodes", check_count(self.fit_episodes, "fit_episodes", 0, MAX_FIT_EPISODES))
        put("trust_threshold", check_trust_threshold(self.trust_threshold))
        if self.fallback is not None and not isinstance(self.fallback, (str, Explainer)):
            raise TypeError(f"fallback must be None, an explainer name or an Explainer, got "
                            f"{type(self.fallback).__name__}")
        _, every = check_metrics(self.metrics, self.metrics_every)
        put("metrics_every", every)
        for name in ("overwrite", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.backend is not None and not all(callable(getattr(self.backend, a, None)) for a in ("run", "share")):
            raise TypeError(f"backend must be an open xaiframe.distributed backend (with run and share), got "
                            f"{type(self.backend).__name__}")
        check_extra_meta(self.extra_meta)
        if self.extra_meta is not None:
            put("extra_meta", dict(self.extra_meta))

    @property
    def faithfulness(self) -> FaithfulnessConfig | None:
        """The metrics as a :class:`FaithfulnessConfig`, ``None`` for ``"none"``."""
        return check_metrics(self.metrics, self.metrics_every)[0]

    @property
    def n_episodes(self) -> int:
        """Episodes an offline run explains (one when ``episodes`` is left to the mode)."""
        return 1 if self.episodes is None else self.episodes

    @property
    def reset_seeds(self) -> list[int]:
        """The reset seed of each episode: ``episode_seeds``, or ``seed, seed + 1, ...``."""
        if self.episode_seeds is not None:
            return list(self.episode_seeds)
        return [self.seed + i for i in range(self.n_episodes)]

    def replace(self, **changes: Any) -> "RunConfig":
        """A copy with ``changes`` (checked like a new configuration)."""
        return dataclasses.replace(self, **changes)

    def check_unused(self, mode: str, fields: Iterable[str]) -> None:
        """``ValueError`` if one of ``fields`` (which ``mode`` does not use) is set away from its default."""
        for f in dataclasses.fields(self):
            if f.name in fields and getattr(self, f.name) != f.default:
                raise ValueError(f"{mode} does not use {f.name} (got {getattr(self, f.name)!r}); leave it at its "
                                 f"default ({f.default!r})")


#: the field names of :class:`RunConfig`: the keyword arguments the modes' old signatures accept
RUN_CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(RunConfig))


def resolve_config(config: RunConfig | None, options: Mapping[str, Any], where: str) -> RunConfig:
    """``config``, or a :class:`RunConfig` made of ``options`` (the keyword form: any field by name), not both.

    An option that is not a field is a ``TypeError`` naming it, as Python's own for an unknown keyword.
    """
    unknown = sorted(set(options) - set(RUN_CONFIG_FIELDS))
    if unknown:
        raise TypeError(f"{where}() got unexpected keyword argument(s): {', '.join(unknown)}")
    if config is None:
        return RunConfig(**options)
    if not isinstance(config, RunConfig):
        raise TypeError(f"config must be a RunConfig, got {type(config).__name__}")
    if options:
        raise TypeError(f"{where}(): give a RunConfig or its fields as keywords, not both (got config and "
                        f"{', '.join(sorted(options))})")
    return config
