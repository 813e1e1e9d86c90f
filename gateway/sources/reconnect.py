"""Reopen a source that went away, with exponential backoff, behind the same Source interface."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from gateway.skeleton.model import Skeleton
from gateway.sources.base import SkeletonFrame, Source, SourceUnavailable

log = logging.getLogger(__name__)


class Reconnecting(Source):
    """Wraps a source: when it raises :class:`SourceUnavailable`, close it and try to reopen
    after 0.5 s, 1 s, 2 s ... up to ``max_delay``.  While it is away ``read`` raises
    ``TimeoutError`` (the caller's loop carries on) and ``state`` is ``reconnecting``."""

    def __init__(self, source: Source, first_delay: float = 0.5, max_delay: float = 30.0,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.inner = source
        self.kind = source.kind
        self.first_delay, self.max_delay = first_delay, max_delay
        self._clock, self._sleep = clock, sleep
        self._delay = first_delay
        self._retry_at: float | None = None
        self.failures = 0
        self.last_error = ""

    @property
    def skeleton(self) -> Skeleton:
        return self.inner.skeleton

    @property
    def nominal_fps(self) -> float:
        return self.inner.nominal_fps

    @property
    def state(self) -> str:
        return "reconnecting" if self._retry_at is not None else self.inner.state

    def _lost(self, exc: SourceUnavailable) -> None:
        self.failures += 1
        self.last_error = str(exc)
        log.warning("source %s unavailable (%s); retrying in %.1f s", self.kind, exc,
                    self._delay)
        try:
            self.inner.close()
        except Exception as close_exc:  # a vanished device may not close cleanly
            log.debug("ignored while closing %s: %s", self.kind, close_exc)
        self._retry_at = self._clock() + self._delay
        self._delay = min(self._delay * 2, self.max_delay)

    def open(self) -> None:
        try:
            self.inner.open()
            self._retry_at, self._delay = None, self.first_delay
        except SourceUnavailable as exc:
            self._lost(exc)

    def read(self, timeout: float | None = None) -> SkeletonFrame | None:
        if self._retry_at is not None:
            wait = self._retry_at - self._clock()
            if wait > 0:
                if timeout is not None and wait > timeout:
                    self._sleep(timeout)
                    raise TimeoutError(f"{self.kind} reconnecting: {self.last_error}")
                self._sleep(wait)
            self.open()
            if self._retry_at is not None:
                raise TimeoutError(f"{self.kind} reconnecting: {self.last_error}")
        try:
            return self.inner.read(timeout)
        except SourceUnavailable as exc:
            self._lost(exc)
            raise TimeoutError(f"{self.kind} lost: {exc}") from exc

    def close(self) -> None:
        self._retry_at = None
        self.inner.close()
