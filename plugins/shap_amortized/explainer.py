"""Amortized Kernel SHAP (plugin name ``shap_amortized``): a network trained once, one forward per explanation.

After FastSHAP (Jethani et al. 2022). ``fit`` builds ``shap_kernel``'s game - it fits a
:class:`~xaiframe_shap.explainer.KernelShapExplainer` with the same ``n_background``, ``n_background_states``,
``use_trajectory_states`` and ``random_state``, so the k-means background, its weights and ``E[f]`` are
``shap_kernel``'s by construction, not by a copy of its code - and then either

* loads weights: ``weights_path`` (a file written by :meth:`save_fitted` or ``xaiframe train-amortized``), or
  the shipped ``weights/<env>.npz`` when ``use_shipped`` and the file was trained for this very agent (its
  fingerprint: the agent's actions on fixed probe states), on this very background (the centres and weights
  equal) with this recipe; or
* trains the network (:mod:`xaiframe_shap_amortized.train`): every coalition's value for ``n_train_states``
  states (or, beyond 11 players, ``coalitions`` of them sampled from the Shapley kernel in pairs) and
  FastSHAP's objective, with its progress shown (``progress``: a bar on a terminal, a line every 10 s in a log,
  and, before a stage expected to take over 30 s, what it is and how long it should take).

``explain(x)`` is then one black-box call for ``f(x)`` and one small NumPy forward: the attributions are the
network's, shifted by FastSHAP's additive efficient normalisation so that they sum to ``f(x) - E[f]`` exactly,
per output. Features that are not players of the game (constant over the background and every training
state: docking's contact flag) get 0; a state that leaves that constant is explained all the same, with its
feature names in ``extras["outside_players"]`` (the network never saw such a state).

Accuracy: against exact Kernel SHAP of the same game on held-out agent-trajectory states (see
``summary_extras()["accuracy"]`` and ``benchmarks/bench_shap_amortized.py``). Time budget: ``time_budget_s``
changes nothing in the answer (a forward pass is microseconds); like ``lmt`` the explanation reports it
(``time_budget_s``, ``elapsed_s``, ``budget_met``, ``quality = {"in_budget"}``).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from xaiframe.core.blackbox import BlackBox, validate_states
from xaiframe.core.budget import (
    Deadline,
    budget_extras,
    check_budget_param,
    control_period_of,
    resolve_budget,
    within_budget,
)
from xaiframe.core.explainer import (
    Explainer,
    ExplainerTags,
    FitData,
    check_bool_param,
    check_int_param,
    check_number_param,
    check_path_param,
    check_seed_param,
    short_repr,
)
from xaiframe.core.explanation import AttributionExplanation
from xaiframe.core.fingerprint import agent_fingerprint, fingerprint_mismatch
from xaiframe.core.jit import warm_kernels
from xaiframe.core.limits import MAX_SAMPLES
from xaiframe_shap.explainer import KernelShapExplainer, check_background_params

from .game import ShapleyGame, game_players
from .network import AmortizedNetwork
from .train import (
    Recipe,
    accuracy_report,
    coalition_targets,
    predict,
    sampled_targets,
    split_training_states,
    train_network,
)
from .weights import load_weights, save_weights

__all__ = [
    "BACKGROUND_PARAMS",
    "RECIPE_PARAMS",
    "SHIPPED_WEIGHTS_DIR",
    "AmortizedShapExplainer",
    "weights_metadata",
]

SHIPPED_WEIGHTS_DIR = Path(__file__).parent / "weights"
#: parameters of the background (``shap_kernel``'s, the same names); a shipped file must have been built with them
BACKGROUND_PARAMS = ("n_background", "n_background_states", "use_trajectory_states", "random_state")
#: parameters of the training recipe (:class:`~xaiframe_shap_amortized.train.Recipe`)
RECIPE_PARAMS = ("width", "depth", "epochs", "batch_size", "learning_rate", "n_train_states", "trajectory_fraction",
                 "coalitions")
#: most hidden units per layer and hidden layers
MAX_WIDTH, MAX_DEPTH, MAX_EPOCHS = 4096, 8, 100_000
#: most sampled coalitions per state
MAX_COALITIONS = 100_000


class AmortizedShapExplainer(Explainer):
    """Kernel SHAP attributions ``(n_outputs, n_features)`` from a trained network (FastSHAP).

    Parameters
    ----------
    n_background, n_background_states, use_trajectory_states, random_state:
        ``shap_kernel``'s background parameters, the same defaults (100 weighted k-means centres of 2000 states
        from ``sample_states``); ``random_state`` (None or 0..2**32 - 1) also seeds the training.
    width, depth:
        hidden units per layer (1..4096) and hidden ReLU layers (1..8) of the network.
    epochs, batch_size, learning_rate:
        Adam passes over the training states (1..100 000), mini-batch size (1..MAX_SAMPLES) and the one-cycle
        schedule's peak learning rate (0, 1].
    n_train_states, trajectory_fraction:
        training states (2..MAX_SAMPLES) and the share of them taken from ``FitData.trajectory_states``
        ([0, 1]; the rest from ``sample_states``).
    coalitions:
        ``"auto"`` (every coalition of every training state when the game has at most 11 players, else 64
        sampled from the Shapley kernel in pairs with their complements), ``"all"`` or an even number of
        sampled coalitions per state (2..100 000). The held-out report needs the exact values, so a game of more
        than 11 players has none.
    n_holdout_states:
        trajectory states (from the last tenth, never trained on) for the held-out accuracy report at the end of
        training (0..MAX_SAMPLES; 0: no report).
    weights_path:
        ``None`` or a weights file (``.npz``/``.json``/the stem) to load instead of training; it must have been
        trained for the black box being explained (fingerprint checked).
    use_shipped:
        load the shipped weights for ``FitData.env_name`` when they match (agent, background, recipe).
    progress:
        training progress: ``True`` or ``None`` (a bar on a terminal, a line every 10 s in a log, and a
        stage expected to take over 30 s announced with its expected time), ``False`` (silent).
    time_budget_s:
        ``None``, seconds or ``"auto"``; reported, never needed (see the module docstring).
    """

    name = "shap_amortized"
    tags = ExplainerTags(kind="attribution", needs_background=True, deterministic=True, model_agnostic=True,
                         efficiency=True, surrogate=False, trains_model=True, light=True)

    def __init__(self, n_background: int = 100, n_background_states: int = 2000,
                 use_trajectory_states: bool = False, random_state: int | None = None, width: int = 128,
                 depth: int = 3, epochs: int = 100, batch_size: int = 64, learning_rate: float = 1e-2,
                 n_train_states: int = 1200, trajectory_fraction: float = 0.5, coalitions: str | int = "auto",
                 n_holdout_states: int = 100,
                 weights_path: str | None = None, use_shipped: bool = True, progress: bool | None = None,
                 time_budget_s: float | str | None = None) -> None:
        self.n_background = n_background
        self.n_background_states = n_background_states
        self.use_trajectory_states = use_trajectory_states
        self.random_state = random_state
        self.width = width
        self.depth = depth
        self.epochs = epochs
        self.batch_size = batch_size
        self.learning_rate = learning_rate
        self.n_train_states = n_train_states
        self.trajectory_fraction = trajectory_fraction
        self.coalitions = coalitions
        self.n_holdout_states = n_holdout_states
        self.weights_path = weights_path
        self.use_shipped = use_shipped
        self.progress = progress
        self.time_budget_s = time_budget_s

    # ------------------------------------------------------------ validation
    def _validate_params(self) -> None:
        # the background parameters are shap_kernel's: its own checks, the same messages
        check_background_params(self.n_background, self.n_background_states, self.use_trajectory_states)
        check_seed_param(self.random_state)
        check_int_param(self.width, "width", 1, MAX_WIDTH)
        check_int_param(self.depth, "depth", 1, MAX_DEPTH)
        check_int_param(self.epochs, "epochs", 1, MAX_EPOCHS)
        check_int_param(self.batch_size, "batch_size", 1, MAX_SAMPLES)
        check_number_param(self.learning_rate, "learning_rate", 0.0, 1.0, low_open=True)
        check_int_param(self.n_train_states, "n_train_states", 2, MAX_SAMPLES)
        check_number_param(self.trajectory_fraction, "trajectory_fraction", 0.0, 1.0)
        if not (isinstance(self.coalitions, str) and self.coalitions in ("auto", "all")):
            try:
                check_int_param(self.coalitions, "coalitions", 2, MAX_COALITIONS)
            except ValueError:
                raise ValueError(f"coalitions must be 'auto', 'all' or an even integer from 2 to {MAX_COALITIONS:,} "
                                 f"(sampled coalitions per state, in pairs), got {short_repr(self.coalitions)}") from None
            if self.coalitions % 2:
                raise ValueError(f"coalitions must be even (coalitions are sampled in pairs with their complements), "
                                 f"got {self.coalitions}")
        check_int_param(self.n_holdout_states, "n_holdout_states", 0, MAX_SAMPLES)
        check_path_param(self.weights_path, "weights_path")
        check_bool_param(self.use_shipped, "use_shipped")
        if self.progress is not None:
            check_bool_param(self.progress, "progress")
        check_budget_param(self.time_budget_s)

    def recipe(self) -> Recipe:
        """The training recipe these parameters give (``random_state`` None trains with seed 0)."""
        return Recipe(width=int(self.width), depth=int(self.depth), epochs=int(self.epochs),
                      batch_size=int(self.batch_size), learning_rate=float(self.learning_rate),
                      n_train_states=int(self.n_train_states), trajectory_fraction=float(self.trajectory_fraction),
                      coalitions=self.coalitions if isinstance(self.coalitions, str) else int(self.coalitions),
                      seed=0 if self.random_state is None else int(self.random_state))

    # ---------------------------------------------------------------- fitting
    def _fit(self, black_box: BlackBox, data: FitData) -> None:
        self.control_period_s_ = control_period_of(data.domain)
        self.env_name_ = data.env_name
        self.fingerprint_: dict[str, Any] | None = None  # the agent's actions on probe states, for saving
        self.accuracy_: dict[str, Any] | None = None
        self.training_: dict[str, Any] = {}
        if self.weights_path is not None:
            saved = load_weights(self.weights_path)
            problem = _mismatch(saved.meta, black_box, data)
            if problem:
                raise ValueError(f"shap_amortized: weights_path {self.weights_path}: {problem}")
            self._use_saved(saved, black_box, "loaded", str(self.weights_path))
            return
        kernel = KernelShapExplainer(n_background=self.n_background, n_background_states=self.n_background_states,
                                     use_trajectory_states=self.use_trajectory_states,
                                     random_state=self.random_state, backend="native").fit(black_box, data)
        centres = np.asarray(kernel.background_.data, dtype=np.float64)
        weights = np.asarray(kernel.background_.weights, dtype=np.float64)
        expected = np.asarray(kernel.expected_value_, dtype=np.float64)
        shipped = self._shipped(black_box, data, centres, weights, expected)
        if shipped is not None:
            return
        rng = np.random.default_rng(self.random_state)
        recipe = self.recipe()
        X, n_traj, held = split_training_states(data.domain.sample_states, data.trajectory_states, recipe,
                                                int(self.n_holdout_states), rng)
        players = game_players(centres, X)
        if len(players) == 0:
            raise ValueError("shap_amortized: no feature varies over the background or the training states, so "
                             "there is nothing to attribute (use more background centres or states)")
        game = ShapleyGame(black_box, centres, weights, expected, players)
        n_sampled = recipe.sampled_coalitions(game)
        t0 = time.perf_counter()
        if n_sampled:
            Z, V, delta = sampled_targets(game, X, n_sampled, rng, self.progress)
            values_s = time.perf_counter() - t0
            trained = train_network(X, delta, game, recipe, self.progress, sampled=(Z, V))
        else:
            phi_star, delta = coalition_targets(game, X, self.progress)
            values_s = time.perf_counter() - t0
            trained = train_network(X, delta, game, recipe, self.progress, phi_star=phi_star)
        self.training_ = {**trained.training, "n_trajectory_states": int(n_traj), "values_time_s": values_s,
                          "value_rows_per_state": int((n_sampled or len(game.Z)) * len(centres))}
        if len(held) and game.enumerable:  # exact values exist to compare with
            h_star, h_delta = coalition_targets(game, held, self.progress, "amortized SHAP: held-out values")
            self.accuracy_ = accuracy_report(predict(trained.network, held, h_delta), h_star, black_box.output_names,
                                             "held-out agent-trajectory states (the last tenth of the fit "
                                             "trajectories, not trained on)")
        self.fingerprint_ = agent_fingerprint(black_box, data.domain)
        self._set_model(trained.network, game, "trained", None)

    def _shipped(self, black_box: BlackBox, data: FitData, centres: np.ndarray, weights: np.ndarray,
                 expected: np.ndarray) -> Any:
        """Load ``weights/<env>.npz`` when it was trained for this agent, background and recipe; else ``None``."""
        if not self.use_shipped or not data.env_name:
            return None
        path = SHIPPED_WEIGHTS_DIR / f"{data.env_name}.json"
        if not path.is_file():
            return None
        saved = load_weights(path)  # a damaged shipped file is an error, not a silent retraining
        meta = saved.meta
        if _mismatch(meta, black_box, data) or meta.get("recipe") != _recipe_json(self.recipe()):
            return None
        if meta.get("background_params") != self._background_json():
            return None
        if saved.centres.shape != centres.shape or not (np.array_equal(saved.centres, centres) and np.array_equal(
                saved.centre_weights, weights / weights.sum())):
            return None
        self._use_saved(saved, black_box, "shipped", str(path), expected)  # E[f] of this very black box
        return saved

    def _use_saved(self, saved: Any, black_box: BlackBox, source: str, path: str,
                   expected: np.ndarray | None = None) -> None:
        expected = np.asarray(saved.expected_value if expected is None else expected, dtype=np.float64)
        game = ShapleyGame(black_box, saved.centres, saved.centre_weights, expected, saved.players)
        self.accuracy_ = saved.meta.get("accuracy")
        self.training_ = dict(saved.meta.get("training") or {})
        self.fingerprint_ = saved.meta["agent_fingerprint"]  # checked against this black box
        self._set_model(saved.network, game, source, path)

    def _background_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) if k != "use_trajectory_states" else bool(getattr(self, k))
                for k in BACKGROUND_PARAMS}

    def _set_model(self, network: AmortizedNetwork, game: ShapleyGame, source: str, path: str | None) -> None:
        self.network_ = network
        self.game_ = game
        self.source_ = source
        self.weights_file_ = path
        self.expected_value_ = game.expected_value.copy()
        self._head = network.attribution_head(game.players, game.n_features)
        # the per-step kernel compiles (or loads) now: fitting is the slow part, not a first step
        warm_kernels(lambda w: self._head.explain_one(w, self.expected_value_, self.expected_value_),
                     game.background[0])
        others = np.setdiff1d(np.arange(game.n_features), game.players)
        c = game.background[0]
        # (index, the background's one value, isclose's tolerance, name) of each feature that is not a player
        self._others = [(int(j), float(c[j]), 1e-08 + 1e-05 * abs(float(c[j])), self.feature_names_[j])
                        for j in others]
        self._extras = {"n_background": len(game.background), "source": source, "backend": "amortized"}

    # -------------------------------------------------------------- explaining
    def _explain(self, x: np.ndarray) -> AttributionExplanation:
        budget = None if self.time_budget_s is None else resolve_budget(self.time_budget_s, self.control_period_s_)
        if budget is None:
            return self._explain_one(x)
        deadline = Deadline(budget)
        expl = self._explain_one(x)
        elapsed = deadline.elapsed()
        expl.extras.update(budget_extras(budget, elapsed, within_budget(budget, elapsed),
                                         {"in_budget": bool(elapsed <= budget)}))
        return expl

    def _explain_one(self, x: np.ndarray) -> AttributionExplanation:
        prediction = self.black_box_.evaluate_valid(x[None, :])[0]  # explain() validated x
        attributions = self._head.explain_one(x, prediction, self.expected_value_)  # efficient, (o, d)
        extras = dict(self._extras)
        if self._others:
            xl = x.tolist()
            outside = [name for j, c, tol, name in self._others if abs(xl[j] - c) > tol]
            if outside:
                extras["outside_players"] = outside
        return AttributionExplanation(self.name, x, attributions, self.expected_value_, self.feature_names_,
                                      self.output_names_, prediction=prediction, extras=extras)

    def explain_batch(self, X: Any) -> list[AttributionExplanation]:
        """Explain each row of ``X``: one black-box call and one network forward for all of them."""
        self._check_fitted()
        arr = validate_states(X, self.feature_names_)
        budget = None if self.time_budget_s is None else resolve_budget(self.time_budget_s, self.control_period_s_)
        deadline = Deadline(budget)
        if not len(arr):
            return []
        pred = self.black_box_(arr)
        attributions = self._head.explain_many(arr, pred - self.expected_value_)  # (n, o, d)
        outside = self.game_.outside_players(arr) if self._others else None
        out = []
        for i in range(len(arr)):
            extras = dict(self._extras)
            if outside is not None and outside[i].any():
                extras["outside_players"] = [self.feature_names_[j] for j in np.flatnonzero(outside[i])]
            out.append(self._checked(AttributionExplanation(self.name, arr[i], attributions[i], self.expected_value_,
                                                            self.feature_names_, self.output_names_,
                                                            prediction=pred[i], extras=extras)))
        if budget is not None:
            each = deadline.elapsed() / len(out)  # the vectorised work shared evenly: each record's own time
            met = within_budget(budget, each)
            for e in out:
                e.extras.update(budget_extras(budget, each, met, {"in_budget": bool(each <= budget)}))
        return out

    # ------------------------------------------------------------- saving
    def save_fitted(self, path_prefix: Path | str) -> dict[str, Any]:
        """Write ``f"{path_prefix}.weights.npz"`` + ``.json``; return ``{"weights_path": ...}`` to reload it."""
        self._check_fitted()
        path = Path(f"{path_prefix}.weights")
        save_weights(path, self.network_, weights_metadata(self, self.black_box_, self.env_name_))
        out: dict[str, Any] = {"weights_path": str(path.with_name(path.name + ".json"))}
        if self.time_budget_s is not None:
            out["time_budget_s"] = self.time_budget_s
        return out

    # ----------------------------------------------------------- reporting
    def summary_extras(self) -> dict[str, Any]:
        if not hasattr(self, "network_"):
            return {}
        out: dict[str, Any] = {"source": self.source_, "n_background": len(self.game_.background),
                               "players": [self.feature_names_[i] for i in self.game_.players],
                               "layers": self.network_.layer_sizes, "expected_value": self.expected_value_.tolist(),
                               "accuracy": self.accuracy_}
        if self.weights_file_ is not None:
            out["weights_path"] = self.weights_file_
        for k in ("train_time_s", "n_states", "n_trajectory_states"):
            if k in self.training_:
                out[k] = self.training_[k]
        if self.time_budget_s is not None:
            out["time_budget_s"] = self.time_budget_s
        return out


def _recipe_json(recipe: Recipe) -> dict[str, Any]:
    return recipe.as_dict()


def _mismatch(meta: dict[str, Any], black_box: BlackBox, data: FitData) -> str | None:
    """Why a weights file does not fit this black box (names, fingerprint), or ``None``."""
    if tuple(meta.get("feature_names", ())) != black_box.feature_names:
        return f"trained for features {meta.get('feature_names')}, the black box has {list(black_box.feature_names)}"
    if tuple(meta.get("output_names", ())) != black_box.output_names:
        return f"trained for outputs {meta.get('output_names')}, the black box has {list(black_box.output_names)}"
    why = fingerprint_mismatch(meta.get("agent_fingerprint"), black_box)
    if why is not None:
        return f"trained for another agent ({why})"
    return None


def weights_metadata(explainer: AmortizedShapExplainer, black_box: BlackBox, env_name: str | None,
                     extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON entries of a fitted explainer's weights file (see :mod:`xaiframe_shap_amortized.weights`)."""
    game = explainer.game_
    meta: dict[str, Any] = {
        "env": env_name, "feature_names": list(black_box.feature_names),
        "output_names": list(black_box.output_names), "players": [int(i) for i in game.players],
        "background": {"centres": game.background.tolist(), "weights": _centre_weights(explainer).tolist()},
        "expected_value": game.expected_value.tolist(),
        "background_params": explainer._background_json(), "recipe": _recipe_json(explainer.recipe()),
        "training": explainer.training_, "accuracy": explainer.accuracy_,
        "agent_fingerprint": explainer.fingerprint_,
    }
    meta.update(extra or {})
    return meta


def _centre_weights(explainer: AmortizedShapExplainer) -> np.ndarray:
    return np.asarray(explainer.game_.weights, dtype=np.float64)

