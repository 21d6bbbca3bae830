"""shapiq's Shapley approximators on a saved game, run inside shapiq's own venv by ``bench_shapley_estimators.py``.

    /tmp/shapiq-venv/bin/python benchmarks/shapiq_runner.py GAME.npz 500,2000 3 OUT.json [VARIANT,...]

shapiq's games are scalar: each action is its own game, run with the same seed, so every action's run draws
the same coalitions; their values are computed once for all actions (cached by the coalition matrix) and
the coalitions counted once. Writes ``{method: {budget: [state][seed] -> (n_out, m)]}, "spent": ...}``.
``KernelSHAP`` runs with shapiq's default (no pairing) and as ``KernelSHAP+paired``; ``UnbiasedKernelSHAP``
and ``SVARM`` with ``pairing_trick=True`` too when it helps them (both variants are written).
"""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import shapiq
import shapley_game

VARIANTS = {
    "KernelSHAP": (shapiq.KernelSHAP, {}),
    "KernelSHAP+paired": (shapiq.KernelSHAP, {"pairing_trick": True}),
    "UnbiasedKernelSHAP": (shapiq.UnbiasedKernelSHAP, {}),
    "UnbiasedKernelSHAP+paired": (shapiq.UnbiasedKernelSHAP, {"pairing_trick": True}),
    "PermutationSamplingSV": (shapiq.PermutationSamplingSV, {}),
    "SVARM": (shapiq.SVARM, {}),
    "SVARM+paired": (shapiq.SVARM, {"pairing_trick": True}),
}


def main() -> None:
    game_path, budgets, seeds, out = sys.argv[1], [int(b) for b in sys.argv[2].split(",")], int(sys.argv[3]), sys.argv[4]
    names = sys.argv[5].split(",") if len(sys.argv) > 5 and sys.argv[5] else list(VARIANTS)
    warnings.simplefilter("ignore")  # "sampling might be inefficient" near the full coalition count
    f, bg, states = shapley_game.load(game_path)
    m = bg.shape[1]
    res: dict = {name: {str(b): [] for b in budgets} for name in names}
    res["spent"] = {name: {str(b): [] for b in budgets} for name in names}
    for i, x in enumerate(states):
        game, delta = shapley_game.value_function(f, x, bg)
        n_out = len(delta)
        for name in names:
            cls, kw = VARIANTS[name]
            for b in budgets:
                per_seed = []
                for s in range(seeds):
                    cache: dict[bytes, np.ndarray] = {}
                    rows = [0]

                    def vector(coalitions: np.ndarray) -> np.ndarray:
                        key = np.asarray(coalitions, dtype=bool).tobytes()
                        if key not in cache:
                            cache[key] = game(coalitions)
                            rows[0] += len(coalitions)
                        return cache[key]

                    phi = np.zeros((n_out, m))
                    for o in range(n_out):
                        approx = cls(n=m, random_state=1000 * s + i, **kw)
                        iv = approx.approximate(budget=b, game=lambda c, o=o: vector(c)[:, o])
                        phi[o] = iv.get_n_order_values(1)
                    per_seed.append(phi.tolist())
                    res["spent"][name][str(b)].append(rows[0])
                res[name][str(b)].append(per_seed)
        print(f"shapiq: state {i + 1}/{len(states)} done", flush=True)
    Path(out).write_text(json.dumps(res))


if __name__ == "__main__":
    main()
