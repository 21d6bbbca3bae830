"""``xaiframe_shap.estimators``: the cubic regression adjustment and the per-row null players (issue 26 item 2)."""
from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest

from xaiframe_shap import paired_fit
from xaiframe_shap.estimators import estimate, per_background
from xaiframe_shap.sampled import exact_map


def _net(m: int, seed: int = 0):
    r = np.random.default_rng(seed)
    W1, W2 = r.normal(size=(m, 24)), r.normal(size=(24, 2)) * 0.6
    return lambda X: np.tanh(np.tanh(X @ W1) @ W2)


def _row_games(f, x, bg):
    fb = f(bg)

    def row_game(masks, rows):
        return f(np.where(masks, x, bg[rows])) - fb[rows]

    return row_game, f(x[None])[0] - fb


def _exact_rows(row_game, deltas, m):
    """The exact φ of the mean of the rows' games, ``(n_out, m)``."""
    Z, L, a = exact_map(m)
    phis = [(L @ row_game(Z, np.full(len(Z), k)) + np.outer(a, deltas[k])).T for k in range(len(deltas))]
    return np.mean(phis, axis=0)


def test_cubic_is_exact_for_a_game_of_degree_three(monkeypatch):
    """A multilinear game of degree 3 (triples in): the cubic fit recovers it from a sample (no ridge)."""
    monkeypatch.setattr(paired_fit, "CUBIC_RIDGE", 0.0)
    m = 10
    r = np.random.default_rng(0)
    a, b = r.normal(size=m), {p: r.normal() for p in combinations(range(m), 2)}
    c = {t: r.normal() for t in combinations(range(m), 3)}

    def game(masks):
        z = np.asarray(masks, dtype=np.float64)
        v = z @ a + sum(bb * z[:, i] * z[:, j] for (i, j), bb in b.items())
        v += sum(cc * z[:, i] * z[:, j] * z[:, k] for (i, j, k), cc in c.items())
        return v[:, None]

    truth = a + np.array([sum(bb for p, bb in b.items() if i in p) / 2 + sum(cc for t, cc in c.items() if i in t) / 3
                          for i in range(m)])
    delta = game(np.ones((1, m), dtype=bool))[0]
    res = estimate("cubic", game, m, delta, 800, np.random.default_rng(1))
    assert not res.exact and res.n_coalitions <= 800
    np.testing.assert_allclose(res.phi[0], truth, atol=1e-8)
    # the linear regression does not recover it at the same rows
    lin = estimate("neyman", game, m, delta, 800, np.random.default_rng(1))
    assert np.max(np.abs(lin.phi[0] - truth)) > 1e-4


def test_cubic_beats_neyman_on_a_network_at_equal_rows():
    m, k = 10, 4
    f = _net(m)
    r = np.random.default_rng(3)
    x, bg = r.normal(size=m), r.normal(size=(k, m))
    row_game, deltas = _row_games(f, x, bg)
    exact = _exact_rows(row_game, deltas, m)
    err = {}
    for name in ("neyman", "cubic"):
        e = []
        for seed in range(10):
            calls = []

            def counted(masks, rows):
                calls.append(len(masks))
                return row_game(masks, rows)

            res = per_background(name, counted, m, np.ones(k), deltas, 400, np.random.default_rng(seed))
            assert sum(calls) <= 400 * k and res.n_coalitions <= 400
            np.testing.assert_allclose(res.phi.sum(axis=1), deltas.mean(axis=0), atol=1e-12)
            e.append(np.linalg.norm(res.phi - exact))
        err[name] = np.mean(e)
    assert err["cubic"] < 0.85 * err["neyman"], err


def test_cubic_standard_error_is_not_overconfident():
    m, k = 10, 4
    f = _net(m, seed=2)
    r = np.random.default_rng(5)
    x, bg = r.normal(size=m), r.normal(size=(k, m))
    row_game, deltas = _row_games(f, x, bg)
    exact = _exact_rows(row_game, deltas, m)
    z = []
    for seed in range(20):
        res = per_background("cubic", row_game, m, np.ones(k), deltas, 300, np.random.default_rng(100 + seed))
        z.extend((np.abs(res.phi - exact) / res.std_errors).ravel())
    z = np.asarray(z)
    assert np.mean(z <= 2) >= 0.9 and np.mean(z <= 1) >= 0.55, (np.mean(z <= 1), np.mean(z <= 2))


@pytest.mark.parametrize("name", ["leverage", "neyman", "cubic", "permutation"])
def test_null_players_get_zero_and_cost_nothing(name):
    """Features equal to a background row's value: exactly 0 there, the row's game played on the others."""
    m, k = 9, 3
    f = _net(m, seed=1)
    r = np.random.default_rng(7)
    x, bg = r.normal(size=m), r.normal(size=(k, m))
    bg[0, :4] = x[:4]  # row 0: features 0-3 are null
    bg[1, :] = x  # row 1: nothing moves
    bg[2, :8] = x[:8]  # row 2: only feature 8 moves
    row_game, deltas = _row_games(f, x, bg)
    active = x[None, :] != bg
    exact = _exact_rows(row_game, deltas, m)
    calls = []

    def counted(masks, rows):
        calls.append(np.asarray(rows).copy())
        return row_game(masks, rows)

    res = per_background(name, counted, m, np.ones(k), deltas, 2 ** 5, np.random.default_rng(0), active=active)
    rows = np.concatenate(calls) if calls else np.zeros(0, dtype=int)
    assert set(rows.tolist()) <= {0}  # rows 1 and 2 are exact without the black box
    np.testing.assert_allclose(res.phi.sum(axis=1), deltas.mean(axis=0), atol=1e-12)
    if name != "permutation":  # 5 active players: 30 coalitions, all in (the others' budget passed on)
        assert res.exact
        np.testing.assert_allclose(res.phi, exact, atol=1e-12)
    one = per_background(name, row_game, m, np.ones(1), deltas[:1], 2 ** 5, np.random.default_rng(0),
                         active=active[:1])
    assert np.all(one.phi[:, :4] == 0.0) and np.all(one.std_errors[:, :4] == 0.0)


def test_null_players_shared_draw_and_budget():
    """``estimate`` with ``active``: nulls get 0, the rest matches the exact values; the budget holds."""
    m = 8
    f = _net(m, seed=4)
    r = np.random.default_rng(9)
    x, bg = r.normal(size=m), r.normal(size=(3, m))
    bg[:, 5:] = x[5:]
    fb = f(bg).mean(axis=0)

    def game(masks):
        X = np.where(np.asarray(masks, dtype=bool)[:, None, :], x, bg[None])
        return f(X.reshape(-1, m)).reshape(len(masks), 3, -1).mean(axis=1) - fb

    delta = f(x[None])[0] - fb
    Z, L, a = exact_map(m)
    exact = (L @ game(Z) + np.outer(a, delta)).T
    for name in ("neyman", "cubic"):
        res = estimate(name, game, m, delta, 30, np.random.default_rng(0), active=(x != bg).any(axis=0))
        assert res.exact and res.n_coalitions <= 30
        np.testing.assert_allclose(res.phi, exact, atol=1e-10)
        assert np.all(res.phi[:, 5:] == 0.0)
