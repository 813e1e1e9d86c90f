"""A dependency-free progress bar on stderr for long command-line runs."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """Draws ``stage [#####.....] k/n`` on one stderr line, only once a run has lasted
    ``delay`` seconds (short runs stay quiet) and only when ``enabled``."""

    def __init__(self, enabled: bool = True, width: int = 30, delay: float = 0.5,
                 stream=None) -> None:
        self.enabled = enabled
        self.width = width
        self.delay = delay
        self.stream = stream if stream is not None else sys.stderr
        self.started = time.monotonic()
        self.drawn = False

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled or time.monotonic() - self.started < self.delay:
            return
        total = max(total, 1)
        filled = int(self.width * min(done, total) / total)
        bar = "#" * filled + "." * (self.width - filled)
        elapsed = time.monotonic() - self.started
        self.stream.write(f"\r{stage:>9} [{bar}] {done}/{total} {elapsed:6.1f} s")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False
