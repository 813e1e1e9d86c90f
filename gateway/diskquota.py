"""Space under one directory held within a byte quota: the bytes live writers reserve before
they write them, and the finished units already stored (a unit is whatever is deleted together:
a session's files, one clip), the oldest finished units deleted first when a reservation needs
the room.  The decoder's session files (``daemon.sinks.SessionQuota``) and the clip store's
clips (``compress.store.ClipStore``) are both kept this way."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Iterable


class DirectoryQuota:
    """``quota_bytes`` over finished units and live reservations.

    A finished unit is ``(order, key, bytes)``, oldest first by ``order`` (a time or a
    sequence number); ``delete(key)`` removes a unit's files when it is pruned (a file already
    gone is the caller's to ignore).  A live writer (any object, by identity) reserves every
    byte before it writes it; a reservation that would pass the quota first prunes the oldest
    finished units, and if live reservations alone still pass it, it is refused.
    ``quota_bytes`` may be changed at any time (a reload); it holds from the next reservation.
    Thread-safe (re-entrant: ``delete`` may call back in)."""

    def __init__(self, quota_bytes: int, delete: Callable[[str], None]) -> None:
        self.quota_bytes = int(quota_bytes)
        self.pruned = 0          # finished units deleted to make room
        self.pruned_bytes = 0
        self._delete = delete
        self._lock = threading.RLock()
        self._live: dict[int, int] = {}  # id(owner) -> bytes reserved
        self._finished: deque[tuple[float, str, int]] = deque()  # (order, key, bytes)
        self._live_bytes = self._finished_bytes = 0  # kept as totals: checked on every write

    @property
    def used_bytes(self) -> int:
        return self._finished_bytes + self._live_bytes

    @property
    def finished_keys(self) -> list[str]:
        """The finished units' keys, oldest first."""
        with self._lock:
            return [key for _, key, _ in self._finished]

    def set_finished(self, units: Iterable[tuple[float, str, int]]) -> None:
        """Replace the finished units by ``units`` ``(order, key, bytes)`` (a directory
        scanned at start)."""
        with self._lock:
            self._finished = deque(sorted(units))
            self._finished_bytes = sum(b for _, _, b in self._finished)

    def finish_unit(self, key: str, nbytes: int, order: float) -> None:
        """A unit now complete, the newest (one whose key is the newest's replaces it: a
        session's summary rewritten, or its next segment)."""
        with self._lock:
            if self._finished and self._finished[-1][1] == key:
                self._finished_bytes -= self._finished.pop()[2]
            self._finished.append((order, key, int(nbytes)))
            self._finished_bytes += int(nbytes)

    def room(self, owner: object, nbytes: int) -> int:
        """Bytes (at most ``nbytes``) ``owner`` may still write, after pruning the oldest
        finished units as far as that makes room for all ``nbytes``."""
        with self._lock:
            while self._finished and self.used_bytes + nbytes > self.quota_bytes:
                self._prune_oldest()
            mine = self._live.get(id(owner), 0)
            return max(0, min(nbytes, self.quota_bytes - self.used_bytes,
                              self.quota_bytes - mine))

    def reserve(self, owner: object, nbytes: int) -> bool:
        """Reserve ``nbytes`` for ``owner`` if they all fit (see :meth:`room`)."""
        with self._lock:
            if self.room(owner, nbytes) < nbytes:
                return False
            self._live[id(owner)] = self._live.get(id(owner), 0) + nbytes
            self._live_bytes += nbytes
            return True

    def release(self, owner: object) -> None:
        """Forget ``owner``'s reservations (written and counted as finished, or given up)."""
        with self._lock:
            self._live_bytes -= self._live.pop(id(owner), 0)

    def _prune_oldest(self) -> None:
        _, key, size = self._finished.popleft()
        self._finished_bytes -= size
        self.pruned += 1
        self.pruned_bytes += size
        self._delete(key)
