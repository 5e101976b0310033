"""A plain-numpy FPER buffer that follows Algorithm 1 of the paper line by line.

Float64, loops, no trees: slow and obviously right. The fast buffer is held against it.
"""

from __future__ import annotations

import numpy as np


class ReferenceFPER:
    """Replay memory H with count array C and lifetime pointer L (Algorithm 1, line 3)."""

    def __init__(self, capacity, mu, alpha, eps, lifetime_pointer):
        self.capacity = capacity
        self.mu, self.alpha, self.eps = mu, alpha, eps
        self.lifetime_pointer = lifetime_pointer
        self.items = [None] * capacity
        self.priority = np.zeros(capacity)
        self.td_abs = np.zeros(capacity)
        self.count = np.zeros(capacity, np.int64)
        self.max_priority = 1.0
        self.max_td_abs = 1.0
        self.cursor = 0
        self.size = 0
        self.newest = 0

    @property
    def pointer(self):
        """L points to the filled slot with the lowest absolute TD-error (line 11)."""
        if self.size == 0:
            return 0
        return int(np.argmin(self.td_abs[: self.size]))

    def add(self, item):
        """Line 8: store at L with maximal priority; line 9: reset C(L) = 0."""
        if self.size == self.capacity and self.lifetime_pointer:
            slot = self.pointer
        else:
            slot = self.cursor
            self.cursor = (self.cursor + 1) % self.capacity
        self.items[slot] = item
        self.priority[slot] = self.max_priority
        self.td_abs[slot] = self.max_td_abs
        self.count[slot] = 0
        self.size = min(self.size + 1, self.capacity)
        self.newest = slot

    def probs(self):
        """Eq. (10) over filled slots."""
        scaled = self.priority[: self.size] ** self.alpha
        return scaled / scaled.sum()

    def weights(self, indices, beta):
        """Eq. (11), normalised by the maximum weight over the whole buffer."""
        probs = self.probs()
        w = (self.size * probs) ** (-beta)
        return w[indices] / w.max()

    def update(self, indices, td):
        """Lines 14 and 16, one sample at a time: C(j) += 1, p_j = mu^C(j) |delta_j| + eps."""
        for j in indices:
            self.count[j] += 1
        for j, delta in zip(indices, td, strict=True):
            p = self.mu ** self.count[j] * abs(delta) + self.eps
            self.priority[j] = p
            self.td_abs[j] = abs(delta)
        self.max_priority = max(self.max_priority, float(np.max(self.priority[indices])))
        self.max_td_abs = max(self.max_td_abs, float(np.max(np.abs(td))))
