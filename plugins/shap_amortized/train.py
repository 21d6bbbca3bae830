"""Training the amortized explainer: states, their coalition values, FastSHAP's objective, a held-out report.

Recipe (:class:`Recipe`): ``n_train_states`` states, ``trajectory_fraction`` of them drawn from the agent's
trajectory states (``FitData.trajectory_states``) when there are enough, the rest from
``domain.sample_states`` (uniform over the valid ranges, like the background). For each, every coalition's
value ``v(S)`` of ``shap_kernel``'s game (:class:`~xaiframe_shap_amortized.game.ShapleyGame`: ``(2^m - 2) k``
black-box rows per state, the bulk of the time) and ``f(x)``. Then ``epochs`` passes of Adam (one-cycle
learning rate up to ``learning_rate``, mini-batches of ``batch_size``) over FastSHAP's objective with
full enumeration (:func:`~xaiframe_shap_amortized.game.fastshap_loss` after the efficient normalisation),
in torch on the CPU with one thread, seeded: the same recipe and seed give the same weights.

:func:`accuracy_report` is the held-out measure: the mean absolute error of the attributions against exact
Kernel SHAP on the same states, as a percentage of the exact attributions' mean L1 norm (the issue's target,
≤ 5 % on docking), and the stricter L1 error (the per-state sum of absolute errors over the features, as a
percentage of the same norm).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from xaiframe.core.progress import announce
from xaiframe.core.progress import progress_bar as core_progress_bar

from .game import (
    MAX_ROWS_PER_CALL,
    ShapleyGame,
    efficient_normalisation,
    fastshap_loss,
    sampled_fastshap_loss,
)
from .network import AmortizedNetwork, torch_network

#: sampled coalitions per state (32 pairs) when the game is too large to enumerate and ``coalitions="auto"``
AUTO_SAMPLED = 64

__all__ = ["AUTO_SAMPLED", "Recipe", "TrainedExplainer", "accuracy_report", "coalition_targets", "progress_bar",
           "sampled_targets", "train_network"]


@dataclass(frozen=True)
class Recipe:
    """How the network is trained (the explainer's parameters of the same names; ``seed`` its random state)."""

    width: int = 128
    depth: int = 3
    epochs: int = 100
    batch_size: int = 64
    learning_rate: float = 1e-2
    n_train_states: int = 1200
    trajectory_fraction: float = 0.5
    #: ``"auto"`` (every coalition when the game has at most MAX_ENUMERATED_PLAYERS players, else
    #: :data:`AUTO_SAMPLED` sampled ones), ``"all"`` or an even number of sampled coalitions per state
    coalitions: str | int = "auto"
    seed: int = 0

    def sampled_coalitions(self, game: ShapleyGame) -> int:
        """Sampled coalitions per state (0: enumerate them all); ``ValueError`` for "all" on too large a game."""
        if self.coalitions == "all" or (self.coalitions == "auto" and game.enumerable):
            if not game.enumerable:
                raise ValueError(f"shap_amortized: coalitions='all' with {game.m} players is 2^{game.m} coalitions "
                                 f"per state; give a number of sampled coalitions (or 'auto')")
            return 0
        return AUTO_SAMPLED if self.coalitions == "auto" else int(self.coalitions)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainedExplainer:
    """A trained network and what training recorded (the weights file's ``training`` entry)."""

    network: AmortizedNetwork
    training: dict[str, Any]


def progress_bar(total: int, desc: str, enabled: bool | None, unit: str) -> Any:
    """A tqdm bar on a terminal, a line every 10 s in a log (:func:`xaiframe.core.progress.progress_bar`)."""
    return core_progress_bar(total, desc, enabled, unit)


def _announce_after_first(desc: str, what: str, first_s: float, done: int, total: int, enabled: bool | None) -> None:
    """After the first of ``total`` units (``done`` of them in ``first_s``): say what the rest will take when long."""
    if done and total > done:
        announce(f"{desc}: {what}", first_s * (total - done) / done, enabled)


def coalition_targets(game: ShapleyGame, X: np.ndarray, progress: bool | None = None,
                      desc: str = "amortized SHAP: coalition values") -> tuple[np.ndarray, np.ndarray]:
    """Exact Kernel SHAP ``(n, m, o)`` of the states ``X`` and ``delta = f(x) - E[f]`` ``(n, o)``."""
    X = np.asarray(X, dtype=np.float64)
    phi = np.empty((len(X), game.m, len(game.expected_value)))
    delta = np.asarray(game.black_box(X), dtype=np.float64) - game.expected_value
    chunk = max(1, MAX_ROWS_PER_CALL // max(1, len(game.Z) * len(game.background)))
    rows = len(X) * len(game.Z) * len(game.background)
    with progress_bar(len(X), desc, progress, "state") as bar:
        for lo in range(0, len(X), chunk):
            hi = min(len(X), lo + chunk)
            t0 = time.perf_counter()
            phi[lo:hi] = game.exact(game.values(X[lo:hi]), delta[lo:hi])
            if lo == 0:
                _announce_after_first(desc, f"{len(X):,} states x {len(game.Z):,} coalitions x {len(game.background)} "
                                      f"background centres = {rows:,} agent rows", time.perf_counter() - t0, hi,
                                      len(X), progress)
            bar.update(hi - lo)
    return phi, delta


def output_scale(phi: np.ndarray) -> np.ndarray:
    """Per output: the mean absolute attribution (1 where every attribution is 0), so outputs weigh alike."""
    s = np.abs(phi).mean(axis=(0, 1)) if phi.size else np.ones(phi.shape[2])
    return np.where(s > 0, s, 1.0)


def sampled_targets(game: ShapleyGame, X: np.ndarray, n_coalitions: int, rng: np.random.Generator,
                    progress: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Z (n, c, m), v(S) - E[f] (n, c, o), delta (n, o))`` for ``n_coalitions`` paired kernel samples per state."""
    X = np.asarray(X, dtype=np.float64)
    Z = game.sample_coalitions(len(X), max(1, n_coalitions // 2), rng)
    V = np.empty((len(X), Z.shape[1], len(game.expected_value)))
    delta = np.asarray(game.black_box(X), dtype=np.float64) - game.expected_value
    chunk = max(1, MAX_ROWS_PER_CALL // max(1, Z.shape[1] * len(game.background)))
    desc = "amortized SHAP: coalition values"
    rows = len(X) * Z.shape[1] * len(game.background)
    with progress_bar(len(X), desc, progress, "state") as bar:
        for lo in range(0, len(X), chunk):
            hi = min(len(X), lo + chunk)
            t0 = time.perf_counter()
            V[lo:hi] = game.coalition_values(X[lo:hi], Z[lo:hi])
            if lo == 0:
                _announce_after_first(desc, f"{len(X):,} states x {Z.shape[1]:,} sampled coalitions x "
                                      f"{len(game.background)} background centres = {rows:,} agent rows",
                                      time.perf_counter() - t0, hi, len(X), progress)
            bar.update(hi - lo)
    return Z, V, delta


def train_network(X: np.ndarray, delta: np.ndarray, game: ShapleyGame, recipe: Recipe,
                  progress: bool | None = None, phi_star: np.ndarray | None = None,
                  sampled: tuple[np.ndarray, np.ndarray] | None = None) -> TrainedExplainer:
    """Fit the network to FastSHAP's objective on ``X``.

    Either ``phi_star`` (exact values, every coalition: :func:`coalition_targets`) or ``sampled = (Z, V)``
    (:func:`sampled_targets`).
    """
    import torch

    X = np.asarray(X, dtype=np.float64)
    n, d = X.shape
    m, o = game.m, len(game.expected_value)
    mean = X.mean(axis=0)
    std = X.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    # outputs on one footing: the exact values' mean |φ|, or (sampled) the mean |v(S) - v(∅)| per player
    scale = output_scale(phi_star) if phi_star is not None else output_scale(sampled[1]) / max(m, 1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    try:
        gen = torch.Generator().manual_seed(int(recipe.seed))
        torch.manual_seed(int(recipe.seed))  # the layers' initial weights
        net = torch_network(d, recipe.width, recipe.depth, m * o)
        Xt = torch.tensor((X - mean) / std, dtype=torch.float32)
        Dt = torch.tensor(delta / scale, dtype=torch.float32)
        one = torch.ones(o)
        if phi_star is not None:
            Pt = torch.tensor(phi_star / scale, dtype=torch.float32)
            At = torch.tensor(game.A * (m / np.trace(game.A)), dtype=torch.float32)  # mean diagonal 1: ~ MSE

            def batch_loss(phi: Any, j: Any) -> Any:
                return fastshap_loss(phi, Pt[j], At, one)
        else:
            Zt = torch.tensor(sampled[0], dtype=torch.float32)
            Vt = torch.tensor(sampled[1] / scale, dtype=torch.float32)

            def batch_loss(phi: Any, j: Any) -> Any:
                return sampled_fastshap_loss(phi, Zt[j], Vt[j], one)
        opt = torch.optim.Adam(net.parameters(), lr=recipe.learning_rate)
        per_epoch = (n + recipe.batch_size - 1) // recipe.batch_size
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=recipe.learning_rate,
                                                    total_steps=max(1, recipe.epochs * per_epoch))
        losses: list[float] = []
        with progress_bar(recipe.epochs, "amortized SHAP: training", progress, "epoch") as bar:
            for epoch in range(recipe.epochs):
                t_epoch = time.perf_counter()
                perm = torch.randperm(n, generator=gen)
                total = 0.0
                for lo in range(0, n, recipe.batch_size):
                    j = perm[lo:lo + recipe.batch_size]
                    loss = batch_loss(efficient_normalisation(net(Xt[j]).reshape(-1, m, o), Dt[j]), j)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                    sched.step()
                    total += float(loss.detach()) * len(j)
                losses.append(total / n)
                if epoch == 0:
                    _announce_after_first("amortized SHAP: training", f"{recipe.epochs} epochs over {n:,} states",
                                          time.perf_counter() - t_epoch, 1, recipe.epochs, progress)
                bar.update(1)
                bar.set_postfix(loss=f"{losses[-1]:.3g}")
        layers = [(lin.weight.detach().numpy().T.copy(), lin.bias.detach().numpy().copy())
                  for lin in net if isinstance(lin, torch.nn.Linear)]
        version = torch.__version__
    finally:
        torch.set_num_threads(threads)
    seconds = time.perf_counter() - t0
    network = AmortizedNetwork(layers, mean, std, scale, m)
    what = "all coalitions, A-weighted" if phi_star is not None else \
        f"{sampled[0].shape[1]} paired kernel-sampled coalitions per state"
    return TrainedExplainer(network, {"epoch_losses": losses, "train_time_s": seconds, "n_states": int(n),
                                      "torch_version": version, "threads": 1,
                                      "loss": f"FastSHAP, {what}, outputs / output_scale"})


def predict(network: AmortizedNetwork, X: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Efficient player attributions ``(n, m, o)`` of the network for states ``X`` with ``delta = f(x) - E[f]``."""
    return efficient_normalisation(network.forward(X), delta)


def accuracy_report(phi: np.ndarray, phi_star: np.ndarray, output_names: tuple[str, ...] | list[str],
                    states: str) -> dict[str, Any]:
    """Error of attributions ``phi`` against exact ``phi_star`` (both ``(n, features, outputs)``), JSON-ready."""
    err = np.abs(phi - phi_star)
    l1 = float(np.abs(phi_star).sum(axis=1).mean())
    mae = float(err.mean())
    per_out_l1 = np.abs(phi_star).sum(axis=1).mean(axis=0)
    per_out_mae = err.mean(axis=(0, 1))
    pct = (lambda a, b: float(100.0 * a / b) if b > 0 else 0.0)
    return {"states": states, "n_states": len(phi), "mae": mae, "mean_l1_norm": l1,
            "mae_pct_of_mean_l1": pct(mae, l1),
            "l1_error_pct": pct(float(err.sum(axis=1).mean()), l1),
            "max_abs_error": float(err.max()) if err.size else 0.0,
            "mae_pct_of_mean_l1_per_output": {str(n): pct(float(a), float(b))
                                              for n, a, b in zip(output_names, per_out_mae, per_out_l1)}}


def split_training_states(sample_states: Callable[[int, np.random.Generator], np.ndarray],
                          trajectories: np.ndarray | None, recipe: Recipe, n_holdout: int,
                          rng: np.random.Generator) -> tuple[np.ndarray, int, np.ndarray]:
    """``(training states, how many came from trajectories, held-out trajectory states)``.

    Held-out states are drawn from the *last* tenth of the trajectory states (the last episodes, which no
    training state comes from) so the report is on agent states the network did not see.
    """
    n = recipe.n_train_states
    held = np.zeros((0, 0))
    traj = None if trajectories is None else np.atleast_2d(np.asarray(trajectories, dtype=np.float64))
    n_traj = 0
    parts = []
    if traj is not None and len(traj):
        cut = len(traj) - max(1, len(traj) // 10) if n_holdout > 0 and len(traj) >= 10 else len(traj)
        pool, tail = traj[:cut], traj[cut:]
        n_traj = min(len(pool), round(recipe.trajectory_fraction * n))
        if n_traj:
            parts.append(pool[np.sort(rng.choice(len(pool), n_traj, replace=False))])
        if n_holdout > 0 and len(tail):
            held = tail[np.sort(rng.choice(len(tail), min(n_holdout, len(tail)), replace=False))]
    if n - n_traj > 0:
        parts.insert(0, np.asarray(sample_states(n - n_traj, rng), dtype=np.float64))
    return np.concatenate(parts), n_traj, held
