"""The interleaver: which frame slot each fragment is sent in, and in what order within it.

A sliding window: the fragments of frame t are sent at slot ``t + send_offset + r`` with ``r``
drawn (seeded) from ``0..send_spread-1``, and the fragments due at one slot go out in a random
order.  With syndromes the offset is D_L, so when F^t is sent the encoder already has frame
t + D_L whose syndrome it carries; the delay at the encoder stays below D_I frames.
``simple`` sends each frame at its own slot in display order.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from gateway.stream.params import StreamParams


class Interleaver:
    """Schedules ``(frame, slot)`` pairs (slot = index of a fragment within its frame)."""

    def __init__(self, params: StreamParams, fragments_per_frame: int, seed: int = 0) -> None:
        self.offset = params.send_offset
        self.spread = params.send_spread
        self.shuffle = params.method != "simple"
        self.k = fragments_per_frame
        self.rng = np.random.default_rng(seed)
        self._due: dict[int, list[tuple[int, np.ndarray]]] = defaultdict(list)

    def schedule(self, frame: int) -> None:
        """Give every fragment of ``frame`` a send slot."""
        slots = np.arange(self.k)
        if self.spread == 1:
            self._due[frame + self.offset].append((frame, slots))
            return
        delay = self.rng.integers(0, self.spread, self.k)
        order = np.argsort(delay, kind="stable")
        delay, slots = delay[order], slots[order]
        cuts = np.flatnonzero(np.diff(delay)) + 1
        for part, d in zip(np.split(slots, cuts), delay[np.r_[0, cuts]], strict=True):
            self._due[frame + self.offset + int(d)].append((frame, part))

    def due(self, clock: int) -> tuple[np.ndarray, np.ndarray]:
        """Fragments to send at slot ``clock`` as (frames, slots) arrays, in send order."""
        items = self._due.pop(clock, [])
        if not items:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        frames = np.concatenate([np.full(len(s), f, dtype=np.int64) for f, s in items])
        slots = np.concatenate([s for _, s in items])
        if self.shuffle:
            order = self.rng.permutation(len(frames))
            frames, slots = frames[order], slots[order]
        else:
            order = np.lexsort((slots, frames))
            frames, slots = frames[order], slots[order]
        return frames, slots

    @property
    def pending(self) -> int:
        return sum(len(s) for items in self._due.values() for _, s in items)

    @property
    def last_slot(self) -> int | None:
        return max(self._due) if self._due else None
