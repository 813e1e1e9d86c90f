"""What every encoder's ``push`` shares: the check of the frame it is given and the clock that
repeats the stream header so a decoder can join mid-stream."""

from __future__ import annotations

import numpy as np


def pushed_frame(channels, num_channels: int, ended: bool) -> np.ndarray:
    """``channels`` as the ``(num_channels,)`` float64 frame to send; an error once the stream
    has ended or when the shape does not fit the skeleton."""
    if ended:
        raise RuntimeError("push after flush: the stream has ended")
    channels = np.asarray(channels, dtype=np.float64)
    if channels.shape != (num_channels,):
        raise ValueError(f"frame has shape {channels.shape}, the skeleton has "
                         f"{num_channels} channels")
    return channels


class HeaderClock:
    """Due at frame 0 and then every ``interval_s`` of stream time."""

    def __init__(self, fps: float, interval_s: float) -> None:
        self.fps, self.interval_s = fps, interval_s
        self.next_s = 0.0

    def due(self, frame: int) -> bool:
        if frame / self.fps < self.next_s:
            return False
        self.next_s += self.interval_s
        return True
