"""The counterfactual search on hand-built trees: Algorithm 2 ordering, exact leaf solves, regions and bounds."""
from __future__ import annotations

import numpy as np
import pytest

from xaiframe_cfe.constraints import CircleConstraint, FunctionConstraint, check_consistent, enforce
from xaiframe_cfe.feature_maps import PendulumAngleMap
from xaiframe_cfe.ordering import LeafOrder
from xaiframe_cfe.search import Evaluation, LeafIndex
from xaiframe_cfe.solver import Objective
from xaiframe_lmt.structure import TreeArrays


def build_tree(splits: dict, leaves: dict, n_features: int, n_outputs: int) -> TreeArrays:
    """``splits[node] = (feature, threshold, left, right)``, ``leaves[node] = (W (n_out, m), b (n_out,))``."""
    n = len(splits) + len(leaves)
    feature = np.full(n, -1)
    threshold = np.full(n, np.nan)
    left = np.full(n, -1)
    right = np.full(n, -1)
    parent = np.full(n, -1)
    depth = np.zeros(n, dtype=np.int64)
    coef = np.zeros((n, n_outputs, n_features))
    intercept = np.zeros((n, n_outputs))
    for node, (f, t, l, r) in splits.items():
        feature[node], threshold[node], left[node], right[node] = f, t, l, r
        parent[l] = parent[r] = node
    for node in range(n):  # parents have smaller ids in these fixtures
        if parent[node] >= 0:
            depth[node] = depth[parent[node]] + 1
    for node, (W, b) in leaves.items():
        coef[node] = np.asarray(W, dtype=float).reshape(n_outputs, n_features)
        intercept[node] = np.asarray(b, dtype=float).reshape(n_outputs)
    return TreeArrays(feature, threshold, left, right, parent, depth, coef, intercept, np.full(n, 100))


#        0: x0 <= 0
#      /            \
#   1: x1 <= 0     2: x0 <= 1
#   /      \        /     \
#  3     4: x0<=-1  5      6
#         /   \
#        7     8
SPLITS = {0: (0, 0.0, 1, 2), 1: (1, 0.0, 3, 4), 2: (0, 1.0, 5, 6), 4: (0, -1.0, 7, 8)}
LEAF_IDS = (3, 5, 6, 7, 8)


def small_tree(n_outputs: int = 1, seed: int = 0) -> TreeArrays:
    rng = np.random.default_rng(seed)
    return build_tree(SPLITS, {k: (rng.normal(size=(n_outputs, 2)), rng.normal(size=n_outputs)) for k in LEAF_IDS},
                      2, n_outputs)


def reference_algorithm2(tree: TreeArrays, leaf: int) -> list[int]:
    """Algorithm 2 as printed (plus the root): walk up, traverse each subtree depth-first, add unseen leaves."""
    def dfs(node):
        if tree.feature[node] < 0:
            return [node]
        return dfs(tree.left[node]) + dfs(tree.right[node])

    out = [leaf]
    node = tree.parent[leaf]
    while node >= 0:
        out += [l for l in dfs(node) if l not in out]
        node = tree.parent[node]
    return out


def random_tree(rng: np.random.Generator, n_splits: int, m: int = 3, n_out: int = 2) -> TreeArrays:
    splits, leaves, frontier, next_id = {}, {}, [0], 1
    boxes = {0: (np.zeros(m), np.ones(m))}
    for _ in range(n_splits):
        node = frontier.pop(rng.integers(len(frontier)))
        lo, hi = boxes[node]
        f = int(rng.integers(m))
        t = float(rng.uniform(lo[f], hi[f]))
        l, r = next_id, next_id + 1
        next_id += 2
        splits[node] = (f, t, l, r)
        hl, lr = hi.copy(), lo.copy()
        hl[f], lr[f] = t, t
        boxes[l], boxes[r] = (lo, hl), (lr, hi)
        frontier += [l, r]
    for node in frontier:
        leaves[node] = (rng.normal(size=(n_out, m)) * 3, rng.normal(size=n_out))
    return build_tree(splits, leaves, m, n_out)


# ------------------------------------------------------------------ ordering
def test_leaf_order_matches_algorithm2_by_hand():
    order = LeafOrder.from_tree(small_tree())
    assert order.order(8)[0].tolist() == [8, 7, 3, 5, 6]
    assert order.order(5)[0].tolist() == [5, 6, 3, 7, 8]
    assert order.order(3)[0].tolist() == [3, 7, 8, 5, 6]
    assert order.order(8)[1].tolist() == [0, 1, 2, 3, 3]  # levels up to the common ancestor
    assert order.order(8, limit=2)[0].tolist() == [8, 7]


def test_leaf_order_matches_reference_on_random_trees():
    rng = np.random.default_rng(1)
    for _ in range(20):
        tree = random_tree(rng, int(rng.integers(1, 40)))
        order = LeafOrder.from_tree(tree)
        for leaf in tree.leaves:
            full = order.order(int(leaf))[0].tolist()
            assert full == reference_algorithm2(tree, int(leaf))
            k = int(rng.integers(1, len(full) + 1))
            assert order.order(int(leaf), limit=k)[0].tolist() == full[:k]


def test_leaf_order_rejects_internal_node():
    with pytest.raises(ValueError, match="not a leaf"):
        LeafOrder.from_tree(small_tree()).order(1)


# ---------------------------------------------------------- exact leaf solve
def objective(m, n_out, contrast=False, norm="l1", tau=0.1, ws=0.05, ws_out=None):
    return Objective(1.0, 1.0, ws, norm, np.ones(m), np.full(n_out, 4.0), contrast=contrast,
                     output_change_fraction=tau, output_sparsity_weight=ws_out)


def relaxed_valid(obj, Y, y, y_ref):
    """The constraint the exact solve enforces: eq. 1's validity, or eq. 2's linear relaxation (progress)."""
    if obj.contrast:
        return obj.progress(Y, y, y_ref) >= obj.output_change_fraction * (1 - 1e-9)
    return obj.valid(Y, y, y_ref, rtol=1e-9)


def single_leaf(W, b) -> TreeArrays:
    W = np.atleast_2d(np.asarray(W, dtype=float))
    return build_tree({}, {0: (W, b)}, W.shape[1], W.shape[0])


def test_analytic_optimum_on_a_linear_black_box():
    # y = 2 x0 + 8 x1 - 4.5 on [0,1]^2, actions in [-2, 2]; at x = (.5, .5), y = .5.
    # Moving x1 down until y hits -2 (d1 = -0.3125) costs 0.3125 - (2.5/4)^2 + 0.05 = -0.028125,
    # better than every other vertex (worked out by hand; see the solver docstring for why vertices).
    idx = LeafIndex(single_leaf([[2.0, 8.0]], [-4.5]), [0, 0], [1, 1], [-2], [2])
    obj = objective(2, 1)
    z = np.array([0.5, 0.5])
    f = lambda X: np.clip(X @ np.array([2.0, 8.0]) - 4.5, -2, 2)[:, None]  # noqa: E731
    y = f(z[None])[0]

    def evaluate(Z):
        A = f(Z)
        ch = obj.change(A, y, y)
        return Evaluation(Z, A, ch >= 0.1, obj.cost(Z - z, A, y, y), ch)

    res = idx.search(z, y, y, obj, evaluate, num_exp=1, max_leaves=64, max_changed=2, candidates_per_leaf=3)
    best = res.ranked(1)[0]
    np.testing.assert_allclose(res.state[best], [0.5, 0.1875], atol=1e-12)
    assert res.cost[best] == pytest.approx(-0.028125, abs=1e-12)
    assert res.action[best][0] == pytest.approx(-2.0)


def grid_minimum(idx, leaf, z, y, y_ref, obj, n=301):
    """Brute force over a grid of the leaf's box (all supports, m = 2), same constraints as the solver."""
    lo, hi = idx.lo[leaf], idx.hi[leaf]
    g0 = np.unique(np.r_[np.linspace(lo[0], hi[0], n), z[0] if lo[0] <= z[0] <= hi[0] else lo[0]])
    g1 = np.unique(np.r_[np.linspace(lo[1], hi[1], n), z[1] if lo[1] <= z[1] <= hi[1] else lo[1]])
    Z = np.stack(np.meshgrid(g0, g1, indexing="ij"), -1).reshape(-1, 2)
    Y = idx.predict_in(Z, np.full(len(Z), leaf))
    ok = np.all((Y >= idx.out_low - 1e-9) & (Y <= idx.out_high + 1e-9), axis=1) & (obj.n_changed(Z - z) > 0)
    ok &= relaxed_valid(obj, Y, y, y_ref)
    c = obj.cost(Z - z, Y, y_ref, y)
    return (c[ok].min(), Z[ok][np.argmin(c[ok])]) if ok.any() else (np.inf, None)


@pytest.mark.parametrize("contrast,norm", [(False, "l1"), (True, "l1"), (False, "l2sq"), (True, "l2sq")])
def test_leaf_solve_is_never_beaten_by_brute_force(contrast, norm):
    rng = np.random.default_rng(7 + contrast + 2 * (norm == "l1"))
    for trial in range(25):
        W = rng.normal(size=(2, 2)) * rng.choice([0.5, 3.0, 10.0])
        b = rng.normal(size=2)
        idx = LeafIndex(single_leaf(W, b), [0, 0], [1, 1], [-2, -2], [2, 2])
        if not idx.usable[0]:
            continue
        z = rng.uniform(0, 1, 2)
        y = np.clip(W @ z + b, -2, 2)
        y_ref = rng.uniform(-2, 2, 2) if contrast else y
        # eq. 4's output sparsity is piecewise constant and outside the exact solve (it only re-ranks)
        obj = objective(2, 2, contrast=contrast, norm=norm, ws_out=0.0)
        Z, P, cost, pv, _ = idx.candidates(z, np.array([0]), y_ref, y, obj, max_changed=2)
        ok = relaxed_valid(obj, idx.predict_in(Z, np.zeros(len(Z), dtype=int)), y, y_ref)
        best = cost[ok].min() if ok.any() else np.inf
        grid_best, _ = grid_minimum(idx, 0, z, y, y_ref, obj)
        # no grid point beats the enumeration, and the enumeration is not far from the grid's best
        assert best <= grid_best + 1e-9, (trial, best, grid_best)
        if np.isfinite(grid_best):
            assert best >= grid_best - 0.05, (trial, best, grid_best)


def test_candidates_lie_in_their_leaf_and_the_bounds():
    rng = np.random.default_rng(3)
    for _ in range(10):
        tree = random_tree(rng, 25, m=3, n_out=2)
        in_lo, in_hi = np.full(3, 0.1), np.full(3, 0.9)
        out_lo, out_hi = np.array([-2.0, -1.5]), np.array([2.0, 1.0])
        idx = LeafIndex(tree, in_lo, in_hi, out_lo, out_hi)
        z = rng.uniform(0.1, 0.9, 3)
        y = np.clip(tree.predict(z[None])[0], out_lo, out_hi)
        obj = Objective(1.0, 1.0, 0.05, "l1", np.full(3, 0.8), out_hi - out_lo, output_change_fraction=0.1)
        order, _ = idx.order.order(idx.leaf_of(z), 10)
        Z, P, cost, pv, used = idx.candidates(z, order, y, y, obj, max_changed=3)
        assert len(Z) > 0
        np.testing.assert_array_equal(tree.apply(Z), used[P])  # inside the leaf's region (strict > on right)
        assert np.all((Z >= in_lo) & (Z <= in_hi))
        Yc = idx.predict_in(Z, used[P])
        assert np.all((Yc >= out_lo - 1e-9) & (Yc <= out_hi + 1e-9))
        assert np.all(obj.n_changed(Z - z) <= 3)


def test_leaves_outside_the_bounds_or_with_impossible_outputs_are_skipped():
    # leaf 3 (x0 <= 0, x1 <= 0) lies outside inputs [0.5, 2]; leaf 5 predicts 10 everywhere (> action bound 5)
    tree = build_tree(SPLITS, {3: ([[1.0, 0]], [0]), 5: ([[0, 0.0]], [10.0]), 6: ([[1.0, 1]], [0]),
                               7: ([[1.0, 0]], [0]), 8: ([[0, 1.0]], [0])}, 2, 1)
    idx = LeafIndex(tree, [0.5, -2], [2, 2], [-5], [5])
    assert not idx.usable[3] and not idx.usable[5] and idx.usable[6]


# ------------------------------------------------------------ requested contrast
def test_contrast_mode_moves_the_prediction_towards_the_target():
    rng = np.random.default_rng(11)
    tree = random_tree(rng, 15, m=3, n_out=2)
    out_lo, out_hi = np.full(2, -3.0), np.full(2, 3.0)
    idx = LeafIndex(tree, np.zeros(3), np.ones(3), out_lo, out_hi)
    f = lambda X: np.clip(tree.predict(X), out_lo, out_hi)  # noqa: E731 - black box equals the tree
    moved = 0
    for _ in range(20):
        z = rng.uniform(0, 1, 3)
        y = f(z[None])[0]
        target = rng.uniform(-3, 3, 2)
        obj = Objective(1.0, 1.0, 0.05, "l1", np.ones(3), out_hi - out_lo, contrast=True,
                        output_change_fraction=0.05)

        def evaluate(Z):
            A = f(Z)
            return Evaluation(Z, A, obj.valid(A, y, target), obj.cost(Z - z, A, target, y), obj.change(A, y, target))

        res = idx.search(z, y, target, obj, evaluate, 1, 64, 3, 3)
        for i in res.ranked(1):  # the black box's action got closer to the target by the threshold
            assert np.linalg.norm((res.action[i] - target) / 6) <= np.linalg.norm((y - target) / 6) - 0.05 + 1e-12
            moved += 1
    assert moved >= 10


# ------------------------------------------------------------------ constraints
def test_enforce_puts_candidates_on_the_circle_inside_their_box():
    circle = CircleConstraint("x", "y", 1.0).bind(("x", "y", "w"))
    rng = np.random.default_rng(0)
    Z = rng.uniform(-1, 1, (200, 3))
    lo = np.tile([-1.0, -1.0, -1.0], (200, 1))
    hi = np.tile([1.0, 1.0, 1.0], (200, 1))
    lo[:100, 0] = 0.2  # half of them in a box that cuts the circle
    ident = lambda A: np.array(A)  # noqa: E731
    out, ok = enforce(Z, lo, hi, [circle], ident, ident, 1e-6, np.full(3, 1e-9))
    assert ok.mean() > 0.9
    r = out[ok, 0] ** 2 + out[ok, 1] ** 2
    np.testing.assert_allclose(r, 1.0, atol=1e-6)
    assert np.all(out[ok] >= lo[ok] - 1e-9) and np.all(out[ok] <= hi[ok] + 1e-9)


def test_function_constraint_projects_by_newton():
    c = FunctionConstraint(lambda X: X[:, 0] + 2 * X[:, 1] - 1.0, label="x + 2y = 1").bind(("x", "y"))
    X = np.random.default_rng(0).normal(size=(50, 2))
    np.testing.assert_allclose(c.residual(c.project(X)), 0.0, atol=1e-9)


def test_contradictory_constraints_are_rejected():
    names = ("x", "y", "w")
    cs = [CircleConstraint("x", "y", 1.0).bind(names), CircleConstraint("x", "y", 0.5).bind(names)]
    X = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    with pytest.raises(ValueError, match="contradict"):
        check_consistent(cs, X, np.full(3, -1.0), np.full(3, 1.0), 1e-6)
    # a circle of radius 2 cannot fit in the box [-1, 1]^2 either
    with pytest.raises(ValueError, match="contradict"):
        check_consistent([CircleConstraint("x", "y", 2.0).bind(names)], X, np.full(3, -1.0), np.full(3, 1.0), 1e-6)
    check_consistent(cs[:1], X, np.full(3, -1.0), np.full(3, 1.0), 1e-6)  # one circle alone is fine


def test_pendulum_angle_map_round_trips_onto_the_circle():
    fm = PendulumAngleMap().bind(("x", "y", "theta_dot"), np.array([-1, -1, -8.0]), np.array([1, 1, 8.0]),
                                 ("m", "m", "rad/s"))
    assert fm.names == ("theta", "theta_dot") and fm.units == ("rad", "rad/s")
    np.testing.assert_allclose(fm.low, [-np.pi, -8]) and np.testing.assert_allclose(fm.high, [np.pi, 8])
    th = np.random.default_rng(0).uniform(-np.pi, np.pi, 100)
    X = np.column_stack([np.cos(th), np.sin(th), th])
    np.testing.assert_allclose(fm.inverse(fm.forward(X)), X, atol=1e-12)
    Z = np.random.default_rng(1).uniform([-np.pi, -8], [np.pi, 8], (100, 2))
    Xi = fm.inverse(Z)
    np.testing.assert_allclose(Xi[:, 0] ** 2 + Xi[:, 1] ** 2, 1.0, atol=1e-12)
    with pytest.raises(ValueError, match="needs feature"):
        PendulumAngleMap().bind(("a", "b"), np.zeros(2), np.ones(2))


def test_support_pruning_never_drops_a_best_candidate():
    # growing supports stops once a leaf's best ones beat a bound on any larger support: same best costs
    rng = np.random.default_rng(5)
    for _ in range(5):
        tree = random_tree(rng, 30, m=4, n_out=3)
        out_lo, out_hi = np.full(3, -2.0), np.full(3, 2.0)
        idx = LeafIndex(tree, np.zeros(4), np.ones(4), out_lo, out_hi)
        z = rng.uniform(0, 1, 4)
        y = np.clip(tree.predict(z[None])[0], out_lo, out_hi)
        obj = Objective(1.0, 1.0, 0.2, "l1", np.ones(4), out_hi - out_lo, output_change_fraction=0.1)
        order, _ = idx.order.order(idx.leaf_of(z), 12)
        pruned = idx.candidates(z, order, y, y, obj, max_changed=3, keep_best=2)
        full = idx.candidates(z, order, y, y, obj, max_changed=3, keep_best=10 ** 9)
        assert len(pruned[0]) <= len(full[0])
        for p in np.unique(full[1]):
            best_full = np.sort(full[2][(full[1] == p) & full[3]])[:2]
            best_pruned = np.sort(pruned[2][(pruned[1] == p) & pruned[3]])[:2]
            np.testing.assert_allclose(best_pruned, best_full, atol=1e-12)
