"""Per-stream figures of the live view: datagram loss measured from send positions (rate, mean
burst length, loss over time) and the decoder's counters as the page shows them."""

from __future__ import annotations

from collections import deque

#: A send slot is judged (received or lost) once the stream is this many slots past it, so
#: datagrams reordered by up to that much are not counted lost.
REORDER_SLOTS = 16
#: A jump further than this (an outage, a restarted encoder, a forged position) restarts the
#: meter instead of counting every slot in between as lost.
MAX_JUMP_SLOTS = 100_000
#: Datagrams a send slot may hold (wire v2 sends a frame in at most 64).
MAX_PACKETS_PER_SLOT = 256
#: Seconds of the loss-over-time history (one bucket per second).
HISTORY_S = 60

#: The decoder's counters the page shows, as ``shown name: counter``.
SHOWN_COUNTERS = {"frames": "frames", "received": "received", "lost": "lost",
                  "repaired": "recovered_ldpc", "interpolated": "interpolated", "late": "late",
                  "malformed": "malformed"}


class LossMeter:
    """Datagram loss of one stream from ``(slot, index)`` send positions (wire v1: the
    sequence number and 0; wire v2: the frame slot and the packet index within it).

    The packets a slot holds are learnt as the highest index seen + 1.  Bursts are runs of
    consecutive lost datagrams in send order (across slots), so ``mean_burst`` is comparable
    with the loss model's.  Memory: one int per slot not yet judged (≤ ``REORDER_SLOTS``)."""

    def __init__(self) -> None:
        self.per_slot = 1
        self.pending: dict[int, int] = {}  # slot -> bitmask of the packet indices received
        self.judged_to: int | None = None  # every slot below this is judged
        self.newest: int | None = None
        self.received = 0
        self.lost = 0
        self.bursts = 0
        self.in_burst = False
        self.restarts = 0
        self.history: deque[tuple[int, int]] = deque(maxlen=HISTORY_S)  # (lost, judged) a second
        self._second = [0, 0]

    def seen(self, slot: int, index: int) -> None:
        if index >= MAX_PACKETS_PER_SLOT:
            return
        newest = self.newest
        if newest is not None and newest - REORDER_SLOTS < slot <= newest:
            # the common case (a slot in the reorder window), with nothing to judge
            if index >= self.per_slot:
                self.per_slot = index + 1
            pending = self.pending
            pending[slot] = pending.get(slot, 0) | (1 << index)
            return
        if newest is None or abs(slot - newest) > MAX_JUMP_SLOTS:
            if self.newest is not None:
                self.restarts += 1
            self.pending.clear()
            self.newest = slot
            self.judged_to = slot
        if slot < self.judged_to:
            return  # later than the reorder margin: the decoder counts it late
        self.per_slot = max(self.per_slot, index + 1)
        self.pending[slot] = self.pending.get(slot, 0) | (1 << index)
        if slot > self.newest:
            self.newest = slot
            self._judge(slot - REORDER_SLOTS)

    def _judge(self, below: int) -> None:
        """Count the slots below ``below``: each slot's mask at once (bit i: packet i came), a
        burst starting at every lost packet whose predecessor in send order was received."""
        per_slot = self.per_slot
        full = (1 << per_slot) - 1
        last = per_slot - 1
        for slot in range(self.judged_to, below):
            lost = full & ~self.pending.pop(slot, 0)
            missing = lost.bit_count()
            self.received += per_slot - missing
            self.lost += missing
            self._second[0] += missing
            self._second[1] += per_slot
            if missing:
                self.bursts += (lost & ~((lost << 1) | self.in_burst)).bit_count()
            self.in_burst = bool(lost >> last)
        self.judged_to = max(self.judged_to, below)

    def flush(self) -> None:
        """Judge every slot up to the newest (the stream ended)."""
        if self.newest is not None:
            self._judge(self.newest + 1)

    def tick(self) -> None:
        """Close the current second of the loss-over-time history."""
        self.history.append((self._second[0], self._second[1]))
        self._second = [0, 0]

    @property
    def loss_rate(self) -> float | None:
        judged = self.received + self.lost
        return self.lost / judged if judged else None

    @property
    def mean_burst(self) -> float | None:
        return self.lost / self.bursts if self.bursts else None

    def sparkline(self) -> list[float | None]:
        """Loss fraction of each second of the history (None: nothing judged that second)."""
        return [round(lost / judged, 4) if judged else None for lost, judged in self.history]


def shown_counters(counters: dict) -> dict[str, int]:
    """The decoder's counters under the names the page shows them."""
    return {shown: int(counters.get(name, 0)) for shown, name in SHOWN_COUNTERS.items()}
