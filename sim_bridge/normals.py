"""Standard normals for the compiled kernels: each vehicle's numbers from its own Generator,
drawn in blocks into an array that a kernel reads with a per-vehicle index.

numpy's Generator gives the same sequence however the draws are cut (``standard_normal(5)``
then ``(7)`` is ``standard_normal(12)``), so the block size does not change the numbers a
vehicle gets: the N = 1 owners keep the block sizes the interpreted code drew (that was their
only state), the batch a smaller one (memory N × block floats).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class NormalBlocks:
    """``buf`` (N, block): vehicle i's next numbers from ``buf[i, idx[i]]`` on; a kernel
    takes them and advances ``idx[i]``. :meth:`ensure` refills before a kernel call; a
    vehicle without a Generator (None) has no numbers and must take none."""

    def __init__(self, rngs: Sequence[np.random.Generator | None], block: int):
        self._rngs = list(rngs)
        self.block = int(block)
        n = len(self._rngs)
        self.buf = np.zeros((n, self.block))
        self.idx = np.full(n, self.block, dtype=np.int64)
        self._live = np.array([g is not None for g in self._rngs], dtype=bool)
        self.idx[~self._live] = 0        # no numbers, none taken: never refilled
        self._one = n == 1
        self.ensure(self.block)

    def ensure(self, need: int) -> None:
        """At least ``need`` (≤ block) numbers left for every vehicle with a Generator."""
        idx = self.idx
        if self._one:          # the single vehicle's check, per call: a scalar's cost
            if idx[0] + need <= self.block:
                return
        low = idx > self.block - need
        if not low.any():
            return
        for i in np.flatnonzero(low & self._live):
            k = self.block - int(idx[i])
            row = self.buf[i]
            row[:k] = row[self.block - k:]
            row[k:] = self._rngs[i].standard_normal(self.block - k)
            idx[i] = 0
