"""``LinearModelTree``: the heuristic linear model tree builder (H-LMT, Paper D Algorithm 1).

Univariate binary splits ``x_F <= t``, a ridge-stabilised least-squares linear
function per output in every node, grown best-first to ``max_leaves`` leaves:

1. split the root with the full search (``n_thresholds`` = ``T_s`` thresholds
   per feature, eq. 6-8);
2. for every new leaf estimate its *potential split value* with
   ``n_thresholds_psv`` = ``T_psv`` thresholds; the next leaf to split is the
   one with the largest potential value times ``(1 + r)``, ``|r| <= jitter``
   (eq. 9); that leaf is split with the full ``T_s`` search;
3. a split is valid when both children get ``min_samples_leaf`` samples and
   the loss drops by more than ``min_loss_decrease``; growth stops at
   ``max_leaves`` or when no leaf has a valid split.

The leaf's full search is computed in the same statistics pass as its
potential value (see ``splitting.py``); it does not change which tree is
built, only saves a second pass over the data. The passes over a node's rows
are compiled (numba, ``split_kernels.py``): the first build on a machine
compiles them (about a second per kernel, then cached on disk), and the first
build in a process loads numba and the cached kernels (~0.8 s CPU).

Several outputs share one tree (H-LMT; outputs normalised, loss = mean over
outputs) or get one tree each (``multi_output="separate"``, "sep. H-LMT").
``n_trees`` randomised trees from different seeds are built (in parallel with
``n_jobs``) and the best on a validation set is kept (Paper D §2.3).
"""
from __future__ import annotations

import heapq
import sys
import time
from contextvars import ContextVar
from typing import Any, Callable, Sequence

import numpy as np

from xaiframe.core.explainer import NotFittedError

from .ofs import OFSSpec, features_at, parse_ofs, resolve_features
from .splitting import Split, search_node
from .structure import TreeArrays

__all__ = ["LinearModelTree", "structure_stats", "MAX_THRESHOLDS", "TREE_JOBS", "build_job"]

#: where a fit's tree jobs (one per seed and output group) run when set: ``run(build_job, jobs, data)`` returns
#: their trees in the order of ``jobs`` (``xaiframe_lmt.fanout``: a backend's tasks); unset, joblib or in-process
TREE_JOBS: ContextVar[Callable[..., list] | None] = ContextVar("lmt_tree_jobs", default=None)

_MODES = ("joint", "separate")
#: largest split grid (``n_thresholds``, ``n_thresholds_psv``): the search keeps per-bin Gram matrices of every
#: feature, so memory and time grow with it; 64 is the default and the thesis' value
MAX_THRESHOLDS = 10_000


def structure_stats(trees: Sequence[TreeArrays]) -> dict[str, int]:
    """Leaves, min/max leaf depth, prediction functions (leaves x outputs) and nodes over ``trees``."""
    leaves = [t.leaves for t in trees]
    depths = np.concatenate([t.depth[lv] for t, lv in zip(trees, leaves)])
    return {
        "leaves": int(sum(lv.size for lv in leaves)),
        "min_depth": int(depths.min()),
        "max_depth": int(depths.max()),
        "prediction_functions": int(sum(lv.size * t.n_outputs for t, lv in zip(trees, leaves))),
        "nodes": int(sum(t.n_nodes for t in trees)),
    }


def _same_value(a: Any, b: Any) -> bool:
    try:
        return bool(a is b or a == b)
    except Exception:  # noqa: BLE001 - arrays and odd types: treat as changed
        return False


def _seed_ints(random_state: Any, n: int) -> list[int]:
    """``n`` independent integer seeds derived from ``random_state`` (int, None or Generator)."""
    if isinstance(random_state, np.random.Generator):
        base = int(random_state.integers(2**63 - 1))
    elif random_state is None:
        base = None
    elif isinstance(random_state, (int, np.integer)) and not isinstance(random_state, bool):
        base = int(random_state)
    else:
        raise ValueError(f"random_state must be None, an int or a numpy Generator, got {random_state!r}")
    ss = np.random.SeedSequence(base)
    return [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for c in ss.spawn(n)]


def _partition(X: np.ndarray, Y: np.ndarray, start: int, end: int, feature: int, threshold: float) -> int:
    """Reorder rows ``[start, end)`` of ``X`` and ``Y`` in place so ``x_feature <= threshold`` come first.

    Stable (each side keeps its order); one column at a time (a compiled loop,
    ``split_kernels.partition``), so the scratch memory is one column of the
    right-going rows, not a copy of the block. Returns the left count.
    """
    from .split_kernels import partition  # lazy: numba, at the first tree pass, not at 'xaiframe --help'

    return int(partition(X, Y, int(start), int(end), int(feature), float(threshold)))


def _grow(X: np.ndarray, Y: np.ndarray, cfg: dict[str, Any], seed: int, progress: bool,
          desc: str) -> TreeArrays:
    """Algorithm 1 on normalised outputs ``Y``; returns the tree with coefficients in those units."""
    rng = np.random.default_rng(seed)
    n_total, _ = X.shape
    reg, split_default, ofs = cfg["reg"], cfg["split"], cfg["ofs"]
    M, ridge, jitter = cfg["min_samples_leaf"], cfg["ridge"], cfg["jitter"]
    grids = [cfg["n_thresholds"], cfg["n_thresholds_psv"]]
    # a split must reduce the mean normalised MSE by more than this
    tol = max(cfg["min_loss_decrease"], 1e-10) * n_total

    feature: list[int] = []
    threshold: list[float] = []
    left: list[int] = []
    right: list[int] = []
    parent: list[int] = []
    depth: list[int] = []
    coef: list[np.ndarray] = []
    intercept: list[np.ndarray] = []
    n_samples: list[int] = []
    pending: dict[int, tuple[int, int, Split]] = {}  # splittable leaves: their rows [start, end) and full split
    heap: list[tuple[float, int]] = []
    screen = cfg.get("screen")
    # the rows are kept partitioned in place: every node's samples are one contiguous block of Xp / Yp, so a
    # node's search reads views and no node copies its data
    Xp = np.array(X, dtype=np.float64, order="C")
    Yp = np.array(Y, dtype=np.float64, order="C")

    def add_node(start: int, end: int, par: int, d: int) -> int:
        node = len(feature)
        feats = features_at(ofs, d, split_default)
        res = search_node(Xp[start:end], Yp[start:end], reg, feats, grids, M, ridge, rng, jitter, screen)
        feature.append(-1)
        threshold.append(np.nan)
        left.append(-1)
        right.append(-1)
        parent.append(par)
        depth.append(d)
        coef.append(res.coef)
        intercept.append(res.intercept)
        n_samples.append(end - start)
        full, psv = res.best
        if full is not None and full.improvement > tol:
            potential = psv.improvement if (psv is not None and psv.improvement > tol) else full.improvement
            if jitter > 0:
                potential *= 1.0 + rng.uniform(-jitter, jitter)
            pending[node] = (start, end, full)
            heapq.heappush(heap, (-potential, node))
        return node

    add_node(0, n_total, -1, 0)
    n_leaves = 1
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg["max_leaves"], initial=1, desc=desc, unit="leaf", file=sys.stderr, leave=False)
    try:
        while n_leaves < cfg["max_leaves"] and heap:
            _, node = heapq.heappop(heap)
            start, end, split = pending.pop(node)
            mid = start + _partition(Xp, Yp, start, end, split.feature, split.threshold)
            feature[node] = split.feature
            threshold[node] = split.threshold
            d = depth[node] + 1
            left[node] = add_node(start, mid, node, d)
            right[node] = add_node(mid, end, node, d)
            n_leaves += 1
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return TreeArrays(
        feature=np.array(feature, dtype=np.int64),
        threshold=np.array(threshold, dtype=np.float64),
        left=np.array(left, dtype=np.int64),
        right=np.array(right, dtype=np.int64),
        parent=np.array(parent, dtype=np.int64),
        depth=np.array(depth, dtype=np.int64),
        coef=np.stack(coef).astype(np.float64),
        intercept=np.stack(intercept).astype(np.float64),
        n_samples=np.array(n_samples, dtype=np.int64),
    )


def _denormalise(tree: TreeArrays, mean: np.ndarray, scale: np.ndarray) -> TreeArrays:
    """Normalised-output coefficients -> physical units: ``y = mean + scale * y_n``."""
    return TreeArrays(tree.feature, tree.threshold, tree.left, tree.right, tree.parent, tree.depth,
                      tree.coef * scale[None, :, None], tree.intercept * scale[None, :] + mean[None, :],
                      tree.n_samples)


def _build_one(X: np.ndarray, Yn: np.ndarray, cfg: dict[str, Any], seed: int, progress: bool, desc: str,
               mean: np.ndarray, scale: np.ndarray) -> TreeArrays:
    """One tree (run in a joblib worker when ``n_jobs != 1``), coefficients in physical units."""
    return _denormalise(_grow(X, Yn, cfg, seed, progress, desc), mean, scale)


def build_job(job: tuple[int, list[int]], data: tuple) -> TreeArrays:
    """One tree job ``(seed, outputs)`` of a fit on its shared ``data`` ``(X, Yn, cfg, mean, scale)``."""
    seed, outs = job
    X, Yn, cfg, mean, scale = data
    return _build_one(X, Yn[:, outs], cfg, seed, False, "LMT", mean[outs], scale[outs])


class LinearModelTree:
    """Heuristic linear model tree (H-LMT), scikit-learn style: ``fit(X, Y)``, ``predict(X)``.

    Parameters (stored untouched; validated in ``fit``):

    max_leaves: maximum number of leaves ``N`` (per tree in separate mode).
    min_samples_leaf: minimum samples per leaf ``M``.
    min_loss_decrease: a split must reduce the training loss (mean over outputs
        of the normalised MSE over all training samples) by more than this.
    n_thresholds: ``T_s``, grid size of the real split search (eq. 8).
    n_thresholds_psv: ``T_psv``, grid size for a new leaf's potential split value.
    jitter: ``r`` range of eq. 8 (in grid steps) and eq. 9; 0 turns randomness off.
    ofs: ordered feature splitting, depth -> allowed features (see ``ofs.py``).
    exclude_features: features never used, neither in splits nor in leaf functions.
    multi_output: ``"joint"`` (one tree, H-LMT) or ``"separate"`` (one tree per output).
    ridge: ridge penalty (times the node's sample count, on standardised
        features) that keeps leaf solves stable with constant or collinear features.
    n_trees: randomised trees built from different seeds; the best on validation data is kept.
    n_jobs: parallel jobs for ``n_trees`` (joblib).
    validation_fraction: share of the data held out to pick the best tree
        when ``n_trees > 1`` and no ``X_val``/``Y_val`` is passed to ``fit``.
    feature_names, output_names: names (default ``x0..``, ``y0..``; a pandas
        DataFrame's columns are used when given).
    output_weights: one positive weight per output in the joint loss (default
        all 1): an output with weight 2 counts twice when splits are chosen,
        so a hard output can take leaves from easy ones. No effect in separate mode.
    output_bounds: ``(low, high)``, one value per output (``None``: unbounded).
        Predictions are clipped to it: a surrogate of a policy with a bounded
        action range (tanh-squashed, actuator limits) should never predict an
        action the policy cannot take, and a leaf function extrapolating on a
        state unlike its training data otherwise can. The fit is unchanged.
    random_state: int, None or numpy Generator.
    progress: show a tqdm bar on stderr.
    screen_features: at most this many of a node's candidate split features
        get the full search, picked by a cheap proxy (the children refit the
        node's residuals on ``[1, x_f]``), at the proxy's best quarter of each
        threshold grid; ``"auto"`` = 4 up to 12 regressors, 2 beyond (the full
        search costs features x thresholds x regressors^3); ``None`` = all
        (the exhaustive search). Nodes with no more candidates are searched
        exhaustively either way.

    Fitted attributes: ``tree_`` (:class:`TreeArrays`, joint mode; ``None`` in
    separate mode), ``trees_`` (list of one-output trees, separate mode; the
    single tree in joint mode), ``feature_names_``, ``output_names_``,
    ``n_features_in_``, ``n_outputs_``, ``validation_scores_``, ``fit_time_s_``.
    """

    def __init__(self, max_leaves: int = 64, min_samples_leaf: int = 20, min_loss_decrease: float = 0.0,
                 n_thresholds: int = 64, n_thresholds_psv: int = 16, jitter: float = 0.02,
                 ofs: OFSSpec | None = None, exclude_features: Sequence[Any] | None = None,
                 multi_output: str = "joint", ridge: float = 1e-8, n_trees: int = 1, n_jobs: int | None = 1,
                 validation_fraction: float = 0.2, feature_names: Sequence[str] | None = None,
                 output_names: Sequence[str] | None = None, output_weights: Sequence[float] | None = None,
                 output_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                 random_state: Any = None, progress: bool = False,
                 screen_features: int | str | None = "auto") -> None:
        self.max_leaves = max_leaves
        self.min_samples_leaf = min_samples_leaf
        self.min_loss_decrease = min_loss_decrease
        self.n_thresholds = n_thresholds
        self.n_thresholds_psv = n_thresholds_psv
        self.jitter = jitter
        self.ofs = ofs
        self.exclude_features = exclude_features
        self.multi_output = multi_output
        self.ridge = ridge
        self.n_trees = n_trees
        self.n_jobs = n_jobs
        self.validation_fraction = validation_fraction
        self.feature_names = feature_names
        self.output_names = output_names
        self.output_weights = output_weights
        self.output_bounds = output_bounds
        self.random_state = random_state
        self.progress = progress
        self.screen_features = screen_features

    # ---------------------------------------------------------------- params
    _PARAMS = ("max_leaves", "min_samples_leaf", "min_loss_decrease", "n_thresholds", "n_thresholds_psv",
               "jitter", "ofs", "exclude_features", "multi_output", "ridge", "n_trees", "n_jobs",
               "validation_fraction", "feature_names", "output_names", "output_weights", "output_bounds",
               "random_state", "progress", "screen_features")

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self._PARAMS}

    def set_params(self, **params: Any) -> "LinearModelTree":
        for k, v in params.items():
            if k not in self._PARAMS:
                raise ValueError(f"LinearModelTree has no parameter {k!r}; valid: {sorted(self._PARAMS)}")
            setattr(self, k, v)
        return self

    def __repr__(self) -> str:
        defaults = type(self)().get_params()
        changed = {k: v for k, v in self.get_params().items() if not _same_value(v, defaults[k])}
        return f"LinearModelTree({', '.join(f'{k}={v!r}' for k, v in changed.items())})"

    def _validate(self) -> None:
        def pos_int(name: str, minimum: int = 1) -> None:
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")

        pos_int("max_leaves")
        pos_int("min_samples_leaf")
        pos_int("n_thresholds", 2)
        pos_int("n_thresholds_psv", 2)
        pos_int("n_trees")
        for name, lo, hi in (("jitter", 0.0, 0.5), ("ridge", 0.0, np.inf), ("min_loss_decrease", 0.0, np.inf)):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating)) or isinstance(v, bool) or not lo <= v <= hi:
                raise ValueError(f"{name} must be a number in [{lo}, {hi}], got {v!r}")
        if not (isinstance(self.validation_fraction, (int, float)) and 0.0 < self.validation_fraction < 1.0):
            raise ValueError(f"validation_fraction must be in (0, 1), got {self.validation_fraction!r}")
        if self.screen_features is not None and not (isinstance(self.screen_features, str)
                                                     and self.screen_features == "auto"):
            pos_int("screen_features")
        if self.multi_output not in _MODES:
            raise ValueError(f"multi_output must be one of {_MODES}, got {self.multi_output!r}")
        if self.n_jobs is not None and (not isinstance(self.n_jobs, (int, np.integer)) or isinstance(self.n_jobs, bool)
                                        or self.n_jobs == 0):
            raise ValueError(f"n_jobs must be None or a non-zero integer (joblib convention), got {self.n_jobs!r}")

    def _output_weights(self, n_outputs: int) -> np.ndarray:
        if self.output_weights is None:
            return np.ones(n_outputs)
        try:
            w = np.asarray(self.output_weights, dtype=np.float64)
        except (TypeError, ValueError):
            w = np.array([np.nan])
        if w.shape != (n_outputs,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise ValueError(f"output_weights must be {n_outputs} positive finite numbers (one per output), "
                             f"got {self.output_weights!r}")
        return w

    def bounds(self, n_outputs: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """``output_bounds`` checked and as arrays ``(low, high)``, or ``None``.

        The checked arrays are kept for the ``output_bounds`` object they came
        from, so ``predict`` (called every step when the tree drives) does not
        check them again; ``set_params(output_bounds=...)`` gives a new object.
        """
        if self.output_bounds is None:
            return None
        n = getattr(self, "n_outputs_", None) if n_outputs is None else n_outputs
        cached = self.__dict__.get("_checked_bounds")
        if cached is not None and cached[0] is self.output_bounds and cached[1] == n:
            return cached[2]
        try:
            low, high = (np.asarray(v, dtype=np.float64) for v in self.output_bounds)
        except (TypeError, ValueError):
            raise ValueError(f"output_bounds must be (low, high) with one number per output, "
                             f"got {self.output_bounds!r}") from None
        if (low.ndim != 1 or low.shape != high.shape or (n is not None and low.shape != (n,))
                or np.any(np.isnan(low)) or np.any(np.isnan(high)) or np.any(low > high)):
            raise ValueError(f"output_bounds must be (low, high) with {n if n is not None else 'one'} number(s) "
                             f"per output and low <= high, got {self.output_bounds!r}")
        self._checked_bounds = (self.output_bounds, n, (low, high))
        return low, high

    # ------------------------------------------------------------------- fit
    @staticmethod
    def _as_xy(X: Any, Y: Any, what: str = "X/Y") -> tuple[np.ndarray, np.ndarray]:
        try:
            Xa = np.asarray(X, dtype=np.float64)
            Ya = np.asarray(Y, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{what} must be numeric: {exc}") from None
        if Ya.ndim == 1:
            Ya = Ya[:, None]
        if Xa.ndim != 2 or Ya.ndim != 2:
            raise ValueError(f"{what}: X must be 2-D (n, n_features) and Y 1-D or 2-D, got {Xa.shape} and {Ya.shape}")
        if Xa.shape[0] != Ya.shape[0]:
            raise ValueError(f"{what}: X has {Xa.shape[0]} rows but Y has {Ya.shape[0]}")
        if Xa.shape[0] == 0:
            raise ValueError(f"{what}: no samples")
        for name, a in (("X", Xa), ("Y", Ya)):
            if not np.all(np.isfinite(a)):
                r, c = np.argwhere(~np.isfinite(a))[0]
                raise ValueError(f"{what}: {name} has a non-finite value at row {r}, column {c}")
        return np.ascontiguousarray(Xa), np.ascontiguousarray(Ya)

    def fit(self, X: Any, Y: Any, X_val: Any = None, Y_val: Any = None) -> "LinearModelTree":
        """Build the tree(s) on ``X`` (n, F) and ``Y`` (n, O) or (n,); returns ``self``.

        With ``n_trees > 1`` the trees are scored on ``X_val``/``Y_val`` (or a
        ``validation_fraction`` hold-out of ``X``) and the best is kept.
        """
        t0 = time.perf_counter()
        cols = getattr(X, "columns", None)
        ycols = getattr(Y, "columns", None)
        Xa, Ya = self._as_xy(X, Y)
        self._validate()
        n, F = Xa.shape
        O = Ya.shape[1]
        self._output_weights(O)
        self.bounds(O)
        fnames = tuple(self.feature_names) if self.feature_names is not None else (
            tuple(map(str, cols)) if cols is not None else tuple(f"x{i}" for i in range(F)))
        onames = tuple(self.output_names) if self.output_names is not None else (
            tuple(map(str, ycols)) if ycols is not None else tuple(f"y{i}" for i in range(O)))
        if len(fnames) != F:
            raise ValueError(f"feature_names has {len(fnames)} names but X has {F} columns")
        if len(onames) != O:
            raise ValueError(f"output_names has {len(onames)} names but Y has {O} columns")
        excluded = resolve_features(list(self.exclude_features or ()), fnames, "exclude_features")
        reg = np.array([i for i in range(F) if i not in set(excluded)], dtype=np.int64)
        ofs = parse_ofs(self.ofs, fnames, excluded)

        if X_val is not None or Y_val is not None:
            if X_val is None or Y_val is None:
                raise ValueError("pass both X_val and Y_val, or neither")
            Xv, Yv = self._as_xy(X_val, Y_val, "X_val/Y_val")
            if Xv.shape[1] != F or Yv.shape[1] != O:
                raise ValueError(f"X_val/Y_val have shapes {Xv.shape}/{Yv.shape}, expected (m, {F})/(m, {O})")
            Xt, Yt = Xa, Ya
        elif self.n_trees > 1:
            rng = np.random.default_rng(_seed_ints(self.random_state, 1)[0])
            perm = rng.permutation(n)
            n_val = max(1, int(round(self.validation_fraction * n)))
            Xv, Yv, Xt, Yt = Xa[perm[:n_val]], Ya[perm[:n_val]], Xa[perm[n_val:]], Ya[perm[n_val:]]
        else:
            Xv = Yv = None
            Xt, Yt = Xa, Ya

        mean = Yt.mean(axis=0)
        scale = Yt.std(axis=0)
        scale = np.where(scale > 1e-12 * np.maximum(1.0, np.abs(mean)), scale, 1.0)
        scale = scale / np.sqrt(self._output_weights(O))  # a weight w multiplies that output's loss share
        Yn = (Yt - mean) / scale
        cfg = {"reg": reg, "split": reg, "ofs": ofs, "min_samples_leaf": int(self.min_samples_leaf),
               "ridge": float(self.ridge), "jitter": float(self.jitter), "n_thresholds": int(self.n_thresholds),
               "n_thresholds_psv": int(self.n_thresholds_psv), "min_loss_decrease": float(self.min_loss_decrease),
               "max_leaves": int(self.max_leaves),
               "screen": self.screen_features if self.screen_features in (None, "auto") else int(self.screen_features)}
        seeds = _seed_ints(self.random_state, self.n_trees)
        outputs = [list(range(O))] if self.multi_output == "joint" else [[o] for o in range(O)]
        jobs = [(s, outs) for outs in outputs for s in seeds]

        def job_args(s: int, outs: list[int], show: bool):
            desc = "LMT" if len(outputs) == 1 else f"LMT {onames[outs[0]]}"
            return (Xt, Yn[:, outs], cfg, s, show, desc, mean[outs], scale[outs])

        n_jobs = 1 if self.n_jobs is None else int(self.n_jobs)
        run_jobs = TREE_JOBS.get()
        if run_jobs is not None and len(jobs) > 1:
            built = run_jobs(build_job, jobs, (Xt, Yn, cfg, mean, scale))
        elif n_jobs != 1 and len(jobs) > 1:
            from joblib import Parallel, delayed

            built = Parallel(n_jobs=n_jobs)(delayed(_build_one)(*job_args(s, o, False)) for s, o in jobs)
        else:
            built = [_build_one(*job_args(s, o, bool(self.progress))) for s, o in jobs]

        chosen: list[TreeArrays] = []
        self.validation_scores_ = []
        bounds = self.bounds(O)
        for g, outs in enumerate(outputs):
            cands = built[g * len(seeds):(g + 1) * len(seeds)]
            if len(cands) == 1:
                chosen.append(cands[0])
                continue
            clip = (lambda P: P) if bounds is None else (lambda P: np.clip(P, bounds[0][outs], bounds[1][outs]))
            scores = [float(np.mean(((clip(t.predict(Xv)) - Yv[:, outs]) / scale[outs]) ** 2)) for t in cands]
            self.validation_scores_.append(scores)
            chosen.append(cands[int(np.argmin(scores))])
        self._set_fitted(chosen, fnames, onames, self.multi_output == "separate")
        self.fit_time_s_ = time.perf_counter() - t0
        return self

    def _set_fitted(self, trees: list[TreeArrays], fnames: tuple[str, ...], onames: tuple[str, ...],
                    separate: bool) -> None:
        self.feature_names_ = fnames
        self.output_names_ = onames
        self.n_features_in_ = len(fnames)
        self.n_outputs_ = len(onames)
        self.trees_ = trees
        self.tree_ = None if separate else trees[0]
        if not hasattr(self, "validation_scores_"):
            self.validation_scores_ = []

    @classmethod
    def from_arrays(cls, arrays: TreeArrays | Sequence[TreeArrays], feature_names: Sequence[str] | None = None,
                    output_names: Sequence[str] | None = None, **params: Any) -> "LinearModelTree":
        """A fitted estimator around existing tree arrays (one multi-output tree, or one tree per output)."""
        trees = [arrays] if isinstance(arrays, TreeArrays) else list(arrays)
        if not trees or not all(isinstance(t, TreeArrays) for t in trees):
            raise ValueError("from_arrays needs a TreeArrays or a non-empty list of them")
        F = trees[0].n_features
        if any(t.n_features != F for t in trees):
            raise ValueError("all trees must have the same number of features")
        if len(trees) > 1 and any(t.n_outputs != 1 for t in trees):
            raise ValueError("several trees must be one-output trees (separate mode)")
        O = trees[0].n_outputs if len(trees) == 1 else len(trees)
        fnames = tuple(feature_names) if feature_names is not None else tuple(f"x{i}" for i in range(F))
        onames = tuple(output_names) if output_names is not None else tuple(f"y{i}" for i in range(O))
        if len(fnames) != F or len(onames) != O:
            raise ValueError(f"names ({len(fnames)} features, {len(onames)} outputs) do not match the tree "
                             f"({F} features, {O} outputs)")
        if len(trees) > 1:
            params.setdefault("multi_output", "separate")
        est = cls(feature_names=fnames, output_names=onames, **params)
        est._set_fitted(trees, fnames, onames, est.multi_output == "separate")
        return est

    # --------------------------------------------------------------- predict
    def check_fitted(self) -> None:
        """``NotFittedError`` unless the tree is built or loaded."""
        if not hasattr(self, "trees_"):
            raise NotFittedError("LinearModelTree is not fitted yet: call fit(X, Y) first")

    def _check_X(self, X: Any) -> np.ndarray:
        self.check_fitted()
        if np.iscomplexobj(X):  # np.asarray(..., float64) would drop the imaginary part with only a warning
            raise ValueError("X must be real numbers, got complex values")
        try:
            Xa = np.asarray(X, dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"X must be numeric: {exc}") from None
        if Xa.ndim == 1:
            Xa = Xa[None, :]
        if Xa.ndim != 2 or Xa.shape[1] != self.n_features_in_:
            raise ValueError(f"X must have shape (n, {self.n_features_in_}), got {Xa.shape}")
        if not np.all(np.isfinite(Xa)):
            raise ValueError("X contains NaN or inf")
        return Xa

    def predict(self, X: Any) -> np.ndarray:
        """Tree outputs ``(n, n_outputs)``, clipped to ``output_bounds`` when set."""
        Xa = self._check_X(X)
        if self.tree_ is not None:
            Y = self.tree_.predict(Xa)
        else:
            Y = np.concatenate([t.predict(Xa) for t in self.trees_], axis=1)
        b = self.bounds()
        return Y if b is None else np.minimum(np.maximum(Y, b[0]), b[1])

    def apply(self, X: Any) -> np.ndarray:
        """Leaf ids ``(n,)`` in joint mode, ``(n, n_outputs)`` (one per tree) in separate mode."""
        Xa = self._check_X(X)
        if self.tree_ is not None:
            return self.tree_.apply(Xa)
        return np.stack([t.apply(Xa) for t in self.trees_], axis=1)

    def structure(self) -> dict[str, int]:
        """Number of leaves, min/max leaf depth, number of prediction functions, nodes."""
        self.check_fitted()
        return structure_stats(self.trees_)

    @property
    def n_leaves_(self) -> int:
        return self.structure()["leaves"]
