"""A plain-numpy FPER buffer that follows Algorithm 1 of the paper line by line.

Float64, loops, no trees: slow and obviously right. The fast buffer is held against it.
"""

from __future__ import annotations

import numpy as np


class ReferenceFPER:
    """Replay memory H with count array C and lifetime pointer L (Algorithm 1, line 3)."""

    def __init__(self, capacity, mu, alpha, eps, lifetime_pointer, pointer_rule="td"):
        self.capacity = capacity
        self.mu, self.alpha, self.eps = mu, alpha, eps
        self.lifetime_pointer = lifetime_pointer
        self.pointer_rule = pointer_rule
        self.items = [None] * capacity
        self.priority = np.zeros(capacity)
        self.td_abs = np.zeros(capacity)
        self.count = np.zeros(capacity, np.int64)
        self.inserted = np.zeros(capacity, np.int64)  # value of `added` after the slot's add
        self.added = 0
        self.max_priority = 1.0
        self.max_td_abs = 1.0
        self.nonfinite_td = 0  # TD errors with non-finite |delta| given to update (ignored)
        self.cursor = 0
        self.size = 0
        self.newest = 0

    def eviction_key(self):
        """What L minimises over filled slots: |delta| (line 11) or, by the "priority" rule, p."""
        key = self.td_abs if self.pointer_rule == "td" else self.priority
        return key[: self.size]

    @property
    def pointer(self):
        """L points to the filled slot with the lowest eviction key (line 11)."""
        if self.size == 0:
            return 0
        return int(np.argmin(self.eviction_key()))

    def ages(self, indices):
        return self.added - self.inserted[indices]

    def add(self, item, slot=None):
        """Line 8: store at L with maximal priority; line 9: reset C(L) = 0.

        ``slot``: where the fast buffer wrote; under the pointer it must be an argmin of the key
        up to float32 rounding (the float64 argmin may differ between near-equal keys), and the
        reference follows it so that the two stay comparable.
        """
        if self.size == self.capacity and self.lifetime_pointer:
            key = self.eviction_key()
            if slot is None:
                slot = self.pointer
            assert key[slot] <= key.min() * (1 + 1e-5), (slot, key[slot], key.min())
        else:
            slot = self.cursor
            self.cursor = (self.cursor + 1) % self.capacity
        self.items[slot] = item
        self.priority[slot] = self.max_priority
        self.td_abs[slot] = self.max_td_abs
        self.count[slot] = 0
        self.added += 1
        self.inserted[slot] = self.added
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
        """Lines 14 and 16, one sample at a time: C(j) += 1, p_j = mu^C(j) |delta_j| + eps.

        The buffer's guards: a pair whose slot is not filled (outside [0, size)) or whose
        |delta| is not finite is dropped before anything else; the non-finite ones are counted.
        """
        finite = [bool(np.isfinite(abs(float(d)))) for d in td]
        self.nonfinite_td += finite.count(False)
        kept = [(int(j), d) for j, d, ok in zip(indices, td, finite, strict=True) if ok]
        kept = [(j, d) for j, d in kept if 0 <= j < self.size]
        if not kept:
            return
        indices = [j for j, _ in kept]
        td = [d for _, d in kept]
        for j in indices:
            self.count[j] += 1
        for j, delta in zip(indices, td, strict=True):
            p = self.mu ** self.count[j] * abs(delta) + self.eps
            self.priority[j] = p
            self.td_abs[j] = abs(delta)
        self.max_priority = max(self.max_priority, float(np.max(self.priority[indices])))
        self.max_td_abs = max(self.max_td_abs, float(np.max(np.abs(td))))

    def freshness(self):
        """(mean age of filled slots, sampling mass on the newest ceil(size / 10) filled slots)."""
        if self.size == 0:
            return float("nan"), float("nan")
        n = self.size
        newest = np.argsort(-self.inserted[:n])[: -(-n // 10)]
        mass = self.probs()
        return float(np.mean(self.ages(np.arange(n)))), float(mass[newest].sum())
