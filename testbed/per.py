"""Prioritised sampling (Schaul et al. 2016) over transition slots, with a sum tree.

Batched: `set` and `find` take arrays and walk the tree level by level with numpy, so a batch of
256 costs about 20 vectorised steps whatever the capacity.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class SumTree:
    """Non-negative priorities on `capacity` leaves; internal nodes hold the sums of their children, and a
    twin tree the minimum over their positive leaves (for importance weights normalised over the buffer)."""

    def __init__(self, capacity: int) -> None:
        self.n = 1 << max(0, (capacity - 1).bit_length())
        self.tree = np.zeros(2 * self.n, np.float64)
        self.mins = np.full(2 * self.n, np.inf)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    @property
    def min_positive(self) -> float:
        """The smallest positive priority held (inf when none is)."""
        return float(self.mins[1])

    def get(self, idx: np.ndarray) -> np.ndarray:
        """Priorities of leaves idx (N,) -> (N,)."""
        return self.tree[idx + self.n]

    def set(self, idx: np.ndarray, priority: np.ndarray) -> None:
        """Set leaves idx (N,) to priority (N,) and refresh the sums above them."""
        i = np.asarray(idx, np.int64) + self.n
        self.tree[i] = priority
        self.mins[i] = np.where(self.tree[i] > 0, self.tree[i], np.inf)
        i = np.unique(i // 2)
        while i.size and i[-1] >= 1:
            self.tree[i] = self.tree[2 * i] + self.tree[2 * i + 1]
            self.mins[i] = np.minimum(self.mins[2 * i], self.mins[2 * i + 1])
            if i[-1] == 1:
                break
            i = np.unique(i // 2)

    def find(self, u: np.ndarray) -> np.ndarray:
        """Leaves whose prefix-sum interval holds u (N,) in [0, total) -> (N,) leaf indices."""
        u = np.minimum(np.asarray(u, np.float64), np.nextafter(self.total, 0.0))
        i = np.ones(u.shape[0], np.int64)
        while i[0] < self.n:  # every walker is at the same depth
            left = 2 * i
            go_right = u >= self.tree[left]
            u = u - self.tree[left] * go_right
            i = left + go_right
        return i - self.n

    def state_dict(self) -> dict[str, Any]:
        return {"tree": self.tree.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["tree"].shape != self.tree.shape:
            raise ValueError("priority tree does not fit this capacity")
        self.tree[:] = state["tree"]
        self.mins[self.n:] = np.where(self.tree[self.n:] > 0, self.tree[self.n:], np.inf)  # rebuilt from the leaves
        for level in range(self.n.bit_length() - 1, 0, -1):
            i = np.arange(1 << (level - 1), 1 << level)
            self.mins[i] = np.minimum(self.mins[2 * i], self.mins[2 * i + 1])


def sample_slots(tree: SumTree, n: int, rng: np.random.Generator) -> np.ndarray:
    """n slots drawn in proportion to priority, one from each of n equal strata of the total. -> (n,)."""
    u = (np.arange(n) + rng.random(n)) * (tree.total / n)
    return tree.find(u)


def importance_weights(tree: SumTree, slots: np.ndarray, held: int, beta: float) -> np.ndarray:
    """(held * P(slot))^-beta, divided by the largest weight any held slot could get, that of the smallest
    priority (Schaul et al.; Vecerik et al.'s DDPGfD), so weights do not move with the batch. -> (N,) float32."""
    p = np.maximum(tree.get(slots) / tree.total, 1e-12)
    p_min = max(tree.min_positive / tree.total, 1e-12)
    return ((p / p_min) ** (-beta)).astype(np.float32)
