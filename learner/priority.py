"""Proportional prioritized replay (Schaul et al. 2016, as Ape-X uses it; Horgan et al. 2018).

A transition i is drawn with probability P(i) = p_i^alpha / sum_k p_k^alpha, p_i = |delta_i| +
`EPSILON` its latest TD error, and its loss is weighted by w_i = (N P(i))^-beta / max_j w_j,
which undoes the bias of the non-uniform draw as beta goes to 1. Normalising by the batch's
largest weight (as Ape-X does) cancels N, so w_i = (P(i) / P_min)^-beta over the batch.
A new transition gets the largest priority seen so far, so it is replayed at least once soon.

`SumTree` holds the p_i^alpha in the leaves of a binary tree whose inner nodes are the sums of
their children: setting a priority and drawing by a prefix sum each touch log2(capacity)
nodes, vectorised over a batch with numpy.
"""

from __future__ import annotations

import numpy as np

EPSILON = 1e-6
"""Added to |delta| so that no stored transition has priority 0."""


class SumTree:
    """Non-negative values over `capacity` slots; draws slots in proportion to them."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.capacity = capacity
        self._leaves = 1 << max(0, (capacity - 1).bit_length())  # a power of two >= capacity
        self._depth = self._leaves.bit_length() - 1  # levels above the leaves
        self._tree = np.zeros(2 * self._leaves, np.float64)  # node k's children: 2k, 2k + 1

    @property
    def total(self) -> float:
        return float(self._tree[1])

    def values(self) -> np.ndarray:
        """A copy of the slots' values."""
        return self._tree[self._leaves:self._leaves + self.capacity].copy()

    def get(self, slots: np.ndarray) -> np.ndarray:
        return self._tree[self._leaves + np.asarray(slots, np.int64)]

    def set(self, slots: np.ndarray | int, values: np.ndarray | float) -> None:
        """Set the values of `slots` (a later duplicate wins) and the sums above them."""
        slots = np.atleast_1d(np.asarray(slots, np.int64))
        values = np.broadcast_to(np.asarray(values, np.float64), slots.shape)
        if slots.size and (slots.min() < 0 or slots.max() >= self.capacity):
            raise IndexError(f"slot out of range [0, {self.capacity})")
        if np.any(values < 0) or not np.all(np.isfinite(values)):
            raise ValueError("values must be finite and >= 0")
        nodes = slots + self._leaves
        self._tree[nodes] = values
        for _ in range(self._depth):
            nodes = np.unique(nodes >> 1)
            self._tree[nodes] = self._tree[2 * nodes] + self._tree[2 * nodes + 1]

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """For each prefix sum in [0, total), the slot whose value's interval holds it."""
        prefix = np.array(prefix, np.float64)
        nodes = np.ones(prefix.shape, np.int64)
        for _ in range(self._depth):
            left = self._tree[2 * nodes]
            right = prefix >= left
            prefix -= np.where(right, left, 0.0)
            nodes = 2 * nodes + right
        return np.minimum(nodes - self._leaves, self.capacity - 1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """`n` slots drawn in proportion to their values, one from each of n equal strata of
        the total (Schaul et al.'s stratified draw); `ValueError` when every value is 0."""
        total = self.total
        if total <= 0.0:
            raise ValueError("cannot sample: every priority is 0")
        prefix = (np.arange(n) + rng.random(n)) * (total / n)
        return self.find(np.minimum(prefix, np.nextafter(total, 0.0)))


def importance_weights(probabilities: np.ndarray, beta: float) -> np.ndarray:
    """w_i = (P_i / min_j P_j)^-beta: the batch's importance weights, largest 1 (float32)."""
    probabilities = np.asarray(probabilities, np.float64)
    return ((probabilities / probabilities.min()) ** -beta).astype(np.float32)
