"""The interleaver: which frame slot each fragment is sent in, and in what order within it.

A sliding window: the fragments of frame t are sent at slot ``t + send_offset + r`` with ``r``
drawn (seeded) from ``0..send_spread-1``, and the fragments due at one slot go out in a random
order.  With syndromes the offset is D_L, so when F^t is sent the encoder already has frame
t + D_L whose syndrome it carries; the delay at the encoder stays below D_I frames.
``simple`` sends each frame at its own slot in display order.
"""

from __future__ import annotations

import numpy as np

from gateway.stream.params import StreamParams


class Interleaver:
    """Schedules ``(frame, slot)`` pairs (slot = index of a fragment within its frame).

    A ring of the last ``span`` frames holds each fragment's send clock (−1 once sent), so
    finding what is due is one comparison over a small array.
    """

    def __init__(self, params: StreamParams, fragments_per_frame: int, seed: int = 0) -> None:
        self.offset = params.send_offset
        self.spread = params.send_spread
        self.shuffle = params.method != "simple"
        self.k = fragments_per_frame
        self.rng = np.random.default_rng(seed)
        self._ring = params.span + 1
        self._send_at = np.full((self._ring, self.k), -1, dtype=np.int64)
        self._frame_of = np.full(self._ring, -1, dtype=np.int64)
        self._slots = np.arange(self.k)
        self._rows = np.arange(self._ring)[:, None]

    def schedule(self, frame: int) -> None:
        """Give every fragment of ``frame`` a send slot."""
        row = frame % self._ring
        if (self._send_at[row] >= 0).any():
            raise RuntimeError(f"frame {self._frame_of[row]} still unsent when {frame} arrives")
        self._frame_of[row] = frame
        if self.spread == 1:
            self._send_at[row] = frame + self.offset
        else:
            self._send_at[row] = frame + self.offset + self.rng.integers(0, self.spread, self.k)

    def due(self, clock: int) -> tuple[np.ndarray, np.ndarray]:
        """Fragments to send at slot ``clock`` as (frames, slots) arrays, in send order."""
        rows, slots = np.nonzero(self._send_at == clock)
        self._send_at[rows, slots] = -1
        frames = self._frame_of[rows]
        if self.shuffle:
            order = self.rng.permutation(len(frames))
        else:
            order = np.lexsort((slots, frames))
        return frames[order], slots[order]

    @property
    def pending(self) -> int:
        return int(np.count_nonzero(self._send_at >= 0))

    @property
    def last_slot(self) -> int | None:
        last = int(self._send_at.max())
        return last if last >= 0 else None
