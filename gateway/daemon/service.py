"""What both services share: signal flags, the watchdog heartbeat and periodic status."""

from __future__ import annotations

import logging
import signal
import time
from collections.abc import Callable
from typing import Any

from gateway.config import LogSettings
from gateway.daemon.systemd import Notifier, set_level, watchdog_interval
from gateway.errors import GatewayError


class Service:
    """A main loop driven by flags: SIGTERM/SIGINT ask it to stop, SIGHUP to reload.

    The watchdog is pinged from :meth:`tick`, which the main loop calls every iteration, so a
    loop that stalls (a blocked read, a busy decode) stops the pings and systemd restarts us.
    """

    name = "service"

    def __init__(self, notifier: Notifier | None = None, status_interval_s: float = 1.0,
                 report_interval_s: float = 10.0) -> None:
        self.notifier = notifier if notifier is not None else Notifier()
        self.watchdog_s = watchdog_interval()
        self.status_interval_s = status_interval_s
        self.report_interval_s = report_interval_s
        self.stop_requested = False
        self.reload_requested = False
        self.log = logging.getLogger(f"gateway.{self.name}")
        now = time.monotonic()
        self._next_ping = now
        self._next_status = now
        self._next_report = now + report_interval_s

    def install_signals(self) -> None:
        signal.signal(signal.SIGTERM, self._on_stop)
        signal.signal(signal.SIGINT, self._on_stop)
        signal.signal(signal.SIGHUP, self._on_reload)

    def _on_stop(self, signum, frame) -> None:
        self.stop_requested = True

    def _on_reload(self, signum, frame) -> None:
        self.reload_requested = True

    def tick(self, now: float | None = None) -> None:
        """Ping the watchdog and refresh ``STATUS=``/the journal report when due."""
        now = time.monotonic() if now is None else now
        if self.watchdog_s is not None and now >= self._next_ping:
            self.notifier.watchdog()
            self._next_ping = now + self.watchdog_s
        if now >= self._next_status:
            self.notifier.status(self.status_line(now))
            self._next_status = now + self.status_interval_s
        if now >= self._next_report:
            self.report(now)
            self._next_report = now + self.report_interval_s

    def sleep(self, seconds: float, slice_s: float = 0.05) -> None:
        """Sleep without going deaf: signals and the watchdog are served every ``slice_s``."""
        end = time.monotonic() + seconds
        while not self.stop_requested:
            now = time.monotonic()
            if now >= end:
                return
            self.tick(now)
            time.sleep(min(slice_s, end - now))

    def load_reloaded(self, load: Callable[[], Any] | None) -> Any | None:
        """The new configuration a SIGHUP asked for, or None (no loader, or it failed: then the
        journal says why and the service carries on with what it has)."""
        self.reload_requested = False
        if load is None:
            return None
        self.notifier.reloading()
        try:
            return load()
        except GatewayError as exc:
            self.log.error("reload failed, keeping the running configuration: %s", exc)
            self.notifier.ready(self.status_line(time.monotonic()))
            return None

    def apply_log_settings(self, log: LogSettings) -> None:
        set_level(log.level)
        self.status_interval_s = log.status_interval_s
        self.report_interval_s = log.report_interval_s

    def status_line(self, now: float) -> str:
        raise NotImplementedError

    def report(self, now: float) -> None:
        self.log.info("%s", self.status_line(now))


class Rate:
    """Events per second over the last status interval."""

    def __init__(self, window_s: float = 0.5) -> None:
        self.count = 0
        self.window_s = window_s
        self._mark = 0
        self._since = time.monotonic()
        self._rate = 0.0

    def add(self, n: int = 1) -> None:
        self.count += n

    def per_second(self, now: float) -> float:
        """The rate since the last reading (kept when read again within ``window_s``)."""
        elapsed = now - self._since
        if elapsed >= self.window_s:
            self._rate = (self.count - self._mark) / elapsed
            self._mark, self._since = self.count, now
        return self._rate
