"""The Environment protocol: a gymnasium Env plus what explainers need.

Explainers need more than a gymnasium ``Env`` offers: names and units of the
state features and the actions, the physical action bounds and the scaling
from the policy's [-1, 1] outputs to them, the control period, and a way to
draw states inside the environment's valid ranges (``sample_states``) to build
surrogates and background sets on.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

__all__ = ["StateDomain", "BoxDomain", "XaiEnv", "EnvSpec", "SCENE_SHAPE_TYPES", "SCENE_ROLES"]


@runtime_checkable
class StateDomain(Protocol):
    """Where states live and what the actions may be: all an explainer's ``fit`` needs."""

    feature_names: tuple[str, ...]
    action_names: tuple[str, ...]
    state_low: np.ndarray
    state_high: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw ``n`` states inside the valid ranges, shape ``(n, n_features)``."""
        ...


@dataclass
class BoxDomain:
    """A StateDomain that samples uniformly in a box (for black boxes without an environment)."""

    feature_names: tuple[str, ...]
    action_names: tuple[str, ...]
    state_low: np.ndarray
    state_high: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray
    feature_units: tuple[str, ...] = ()
    action_units: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.feature_names = tuple(self.feature_names)
        self.action_names = tuple(self.action_names)
        self.state_low = np.asarray(self.state_low, dtype=np.float64)
        self.state_high = np.asarray(self.state_high, dtype=np.float64)
        self.action_low = np.asarray(self.action_low, dtype=np.float64)
        self.action_high = np.asarray(self.action_high, dtype=np.float64)
        if not self.feature_units:
            self.feature_units = ("",) * len(self.feature_names)
        if not self.action_units:
            self.action_units = ("",) * len(self.action_names)
        if self.state_low.shape != (len(self.feature_names),) or self.state_high.shape != self.state_low.shape:
            raise ValueError("state_low/state_high must have one entry per feature name")
        if self.action_low.shape != (len(self.action_names),) or self.action_high.shape != self.action_low.shape:
            raise ValueError("action_low/action_high must have one entry per action name")
        if np.any(self.state_high < self.state_low) or np.any(self.action_high < self.action_low):
            raise ValueError("a lower bound is above its upper bound")

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.state_low, self.state_high, size=(int(n), len(self.feature_names)))


class XaiEnv(gym.Env):
    """Base class of xaiframe environments: a gymnasium Env that satisfies :class:`StateDomain`.

    Subclasses set the class attributes below and implement the usual
    ``reset``/``step`` (the action space is the policy's ``[-1, 1]^n_actions``)
    plus :meth:`sample_states`. ``scale_action`` maps policy outputs to physical
    units; black boxes built by xaiframe report physical units.
    """

    feature_names: tuple[str, ...] = ()
    feature_units: tuple[str, ...] = ()
    action_names: tuple[str, ...] = ()
    action_units: tuple[str, ...] = ()
    #: physical action bounds (what a policy output of -1 / +1 maps to)
    action_low: np.ndarray = np.zeros(0)
    action_high: np.ndarray = np.zeros(0)
    #: valid state ranges used by ``sample_states`` and as counterfactual search bounds
    state_low: np.ndarray = np.zeros(0)
    state_high: np.ndarray = np.zeros(0)
    #: seconds of simulated time per ``step``
    control_period_s: float = 0.0

    def scale_action(self, policy_action: np.ndarray) -> np.ndarray:
        """Map policy outputs in [-1, 1] (any leading shape) to physical units, clipping first."""
        a = np.clip(np.asarray(policy_action, dtype=np.float64), -1.0, 1.0)
        return self.action_low + (a + 1.0) * 0.5 * (self.action_high - self.action_low)

    def unscale_action(self, action: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`scale_action`: physical units to policy units in [-1, 1]."""
        a = np.asarray(action, dtype=np.float64)
        return 2.0 * (a - self.action_low) / (self.action_high - self.action_low) - 1.0

    def sample_states(self, n: int, rng: np.random.Generator) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def current_state(self) -> np.ndarray:
        """The observation of the current state (what the black box sees), float64."""
        raise NotImplementedError


@dataclass
class EnvSpec:
    """How the plugin system knows an environment: its name, how to make it, and its shipped agent.

    ``make_env(**kwargs)`` returns a fresh :class:`XaiEnv`; ``load_agent()``
    returns the shipped agent as a :class:`xaiframe.core.blackbox.BlackBox` (physical
    units), or ``None`` when no agent is shipped. ``explainer_defaults`` maps an
    explainer name to keyword arguments that suit this environment (for
    example ordered feature splitting for the LMT on docking).

    Browser scenes (``scene``, ``scene_shapes``). Both return plain JSON (dicts, lists, strings, finite
    numbers); the page draws them in SVG. Coordinates are *world* units, ``x`` to the right and ``y`` up
    (the page flips them for the screen). ``scene(meta)`` returns::

        {"viewBox": [x_min, y_min, width, height],      # the part of the world shown
         "shapes": [shape, ...],                         # static geometry, drawn under every step
         "background": "water" | "#rrggbb" (optional),
         "closeup": {"trace": "path", "size": 160.0} (optional: a second, zoomed view that follows the
                    newest point of that trace, ``size`` world units wide),
         "legend": [[role, text], ...] (optional)}

    and ``scene_shapes(state, action, overlay=False)`` the list of shapes for one step (``state``,
    ``action``: 1-D float arrays in the run's feature/action order, physical units). A shape is a dict
    with ``"type"`` and:

    ``line``: ``x1, y1, x2, y2`` · ``arrow``: ``x1, y1, x2, y2`` (head at 2) · ``polyline`` and
    ``polygon``: ``points`` ``[[x, y], ...]`` · ``circle``: ``cx, cy, r`` · ``text``: ``x, y, text``,
    optional ``size`` (CSS px, default 12) and ``anchor`` (``start``/``middle``/``end``) ·
    ``trace``: ``id, x, y``, optional ``max_points``: the page joins the trace points of one id over
    the episode up to the shown step into a line (a path so far) without the environment keeping state.

    Style keys, all optional: ``role`` (one of :data:`SCENE_ROLES`: the page's palette picks the
    colours), ``stroke`` / ``fill`` (``#rgb``/``#rrggbb`` or ``"none"``, over the role's), ``width``
    (stroke width in CSS px, not scaled with the view), ``dash`` (true for dashed), ``opacity`` (0-1).
    Anything else is ignored; a malformed shape is dropped (and counted) by the server. An environment
    without ``scene`` is shown as bars of its state within its valid ranges, so an outside plugin's
    environment works on the page without code in the core.
    """

    name: str
    make_env: Callable[..., XaiEnv]
    load_agent: Callable[[], Any] | None = None
    gym_id: str | None = None
    description: str = ""
    agent_description: str = ""
    explainer_defaults: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: optional: train the agent, ``train_agent(out_dir, seed, total_timesteps, progress) -> dict``
    train_agent: Callable[..., dict] | None = None
    #: optional extra keys for evaluate-agent, ``episode_info(env, info, terminated, truncated) -> dict``
    episode_metrics: Callable[..., dict] | None = None
    #: agent episodes whose states are mixed into explainers' fitting data (Paper D §5.2)
    fit_episodes: int = 5
    #: compressed features for the operator view: group name -> feature names (SPEC §3, Table 4)
    feature_groups: dict[str, list[str]] = field(default_factory=dict)
    #: optional scene drawing for operator views:
    #: ``draw_scene(ax, states, actions, step, overlay=None) -> None`` draws the system at ``states[step]``
    #: (with the path ``states[:step+1]`` where that means something) on a matplotlib Axes; ``overlay``
    #: is an optional ``(state, action)`` drawn in a second colour (counterfactual views).
    draw_scene: Callable[..., None] | None = None
    #: optional scene for the browser (``xaiframe view``, ``live --serve``), JSON only ("Browser scenes"
    #: in the class docstring): ``scene(meta) -> {"viewBox": [x, y, w, h], "shapes": [...], ...}``, the
    #: static geometry, once per run (``meta`` is the run's ``run.json`` as a dict)
    scene: Callable[[dict], dict] | None = None
    #: optional, with ``scene``: ``scene_shapes(state, action, overlay=False) -> [shape, ...]``, what one step
    #: adds on top of the static geometry (``overlay=True``: the counterfactual's state and action, drawn in
    #: the page's counterfactual style)
    scene_shapes: Callable[..., list] | None = None

    def defaults_for(self, name: str, explainer_cls: Any = None) -> dict[str, Any]:
        """This environment's keyword arguments for explainer ``name``: the sections of the explainers it
        shares defaults with (``explainer_cls.shares_defaults_with``, only the parameters it takes), then its own."""
        out: dict[str, Any] = {}
        shared = getattr(explainer_cls, "shares_defaults_with", ()) if explainer_cls is not None else ()
        if shared:
            valid = set(explainer_cls.param_names())
            for other in shared:
                out.update({k: v for k, v in self.explainer_defaults.get(other, {}).items() if k in valid})
        out.update(self.explainer_defaults.get(name, {}))
        return out


#: The shape vocabulary of :attr:`EnvSpec.scene` / :attr:`EnvSpec.scene_shapes` (documented in the class).
SCENE_SHAPE_TYPES = ("line", "polyline", "polygon", "circle", "arrow", "text", "trace")
#: semantic roles a shape may name instead of colours (the page maps them onto its colour-blind-safe palette)
SCENE_ROLES = ("agent", "force", "overlay", "water", "land", "berth", "path", "guide", "pivot", "label")
