"""Leaf ordering by tree distance (thesis Paper E, Algorithm 2), precomputed once per tree.

Algorithm 2 starts at the leaf of the state, moves to its parent, lists the
leaves of that subtree in the order a depth-first traversal finds them, moves
up again, and so on until the root. Read literally the loop stops *before*
the root's subtree is traversed, which would drop the other half of the
tree; we include the root, so every leaf is ordered (Fig. 1 of the paper
orders all of them).

Why it is fast here: in a depth-first (pre-order, left child first) listing of
the leaves, the leaves of any subtree form one contiguous slice. Walking up
from leaf ``L``, the leaves newly found at ancestor ``a`` are exactly the
leaves of the child of ``a`` we did not come from, i.e. one slice. So with
the listing and each node's slice precomputed (``O(n_nodes)``, once per
tree), the first ``k`` leaves of the order cost ``O(depth + k)``; only as many
leaves as the search needs are ordered, which the paper names as the remedy
for its bottleneck (ordering all leaves).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LeafOrder"]


@dataclass(frozen=True)
class LeafOrder:
    """Precomputed depth-first leaf listing of a tree and every node's slice of it."""

    dfs_leaves: np.ndarray  # (n_leaves,) leaf node ids in depth-first, left-first order
    start: np.ndarray  # (n_nodes,) first index of the node's leaves in dfs_leaves
    stop: np.ndarray  # (n_nodes,) one past the last index
    parent: np.ndarray  # (n_nodes,)
    sibling: np.ndarray  # (n_nodes,) the other child of the parent, -1 at the root

    @classmethod
    def from_tree(cls, tree) -> "LeafOrder":
        """Build from a ``TreeArrays``-like object (``left``, ``right``, ``parent``, ``feature``)."""
        left = np.asarray(tree.left, dtype=np.int64)
        right = np.asarray(tree.right, dtype=np.int64)
        parent = np.asarray(tree.parent, dtype=np.int64)
        is_leaf = np.asarray(tree.feature) < 0
        n = len(left)
        if n == 0:
            raise ValueError("the tree has no nodes")
        start = np.zeros(n, dtype=np.int64)
        stop = np.zeros(n, dtype=np.int64)
        leaves: list[int] = []
        # iterative pre-order walk; a node's slice closes once its whole subtree is done
        stack: list[tuple[int, bool]] = [(0, False)]
        seen = 0
        while stack:
            node, done = stack.pop()
            if done:
                stop[node] = len(leaves)
                continue
            seen += 1
            if seen > n:
                raise ValueError("the tree's child links contain a cycle")
            start[node] = len(leaves)
            if is_leaf[node]:
                leaves.append(node)
                stop[node] = len(leaves)
                continue
            l, r = int(left[node]), int(right[node])
            if not (0 <= l < n and 0 <= r < n):
                raise ValueError(f"internal node {node} has child ids {l}, {r} outside 0..{n - 1}")
            stack.append((node, True))
            stack.append((r, False))
            stack.append((l, False))
        sibling = np.full(n, -1, dtype=np.int64)
        internal = np.flatnonzero(~is_leaf)
        sibling[left[internal]] = right[internal]
        sibling[right[internal]] = left[internal]
        return cls(np.asarray(leaves, dtype=np.int64), start, stop, parent, sibling)

    @property
    def n_leaves(self) -> int:
        return len(self.dfs_leaves)

    def order(self, leaf: int, limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The first ``limit`` leaves (all when None) by tree distance from ``leaf``.

        Returns ``(leaves, levels)``: ``levels[i]`` is how many steps up from
        ``leaf`` the common ancestor with ``leaves[i]`` is (0 for ``leaf``
        itself), the key Algorithm 2 orders by.
        """
        leaf = int(leaf)
        if not (0 <= leaf < len(self.start)) or self.stop[leaf] - self.start[leaf] != 1 \
                or self.dfs_leaves[self.start[leaf]] != leaf:
            raise ValueError(f"node {leaf} is not a leaf of this tree")
        limit = self.n_leaves if limit is None else max(int(limit), 0)
        parts = [np.array([leaf], dtype=np.int64)]
        levels = [np.zeros(1, dtype=np.int64)]
        count, node, level = 1, leaf, 0
        while count < limit and self.parent[node] >= 0:
            sib = self.sibling[node]
            level += 1
            part = self.dfs_leaves[self.start[sib]:self.stop[sib]]
            parts.append(part)
            levels.append(np.full(len(part), level, dtype=np.int64))
            count += len(part)
            node = self.parent[node]
        return np.concatenate(parts)[:limit], np.concatenate(levels)[:limit]
