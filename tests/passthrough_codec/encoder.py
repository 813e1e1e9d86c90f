"""Passthrough encoder: one frame, one datagram (float32 channels)."""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import numpy as np

from gateway.formats.bvh import format_bvh
from gateway.skeleton.model import Motion

from .packet import END, FRAME, HEADER, pack


@dataclass(frozen=True)
class StreamParams:
    method: str = "ildpc"
    interleave_window: int = 30
    syndrome_offset: int = 15
    syndrome_bits: int = 96
    header_interval_s: float = 1.0


class StreamEncoder:
    def __init__(self, skeleton, fps, params: StreamParams, stream_id: int, seed: int = 0):
        self.skeleton, self.fps, self.params, self.stream_id = skeleton, fps, params, stream_id
        self.index = 0
        self._last_header = None

    def header_datagrams(self) -> list[bytes]:
        text = format_bvh(Motion(self.skeleton, np.zeros((0, self.skeleton.num_channels)),
                                 1.0 / self.fps))
        return [pack(self.stream_id, HEADER, struct.pack("!d", self.fps) + text.encode())]

    def push(self, channels) -> list[bytes]:
        out = []
        now = time.monotonic()
        if self._last_header is None or now - self._last_header >= self.params.header_interval_s:
            out += self.header_datagrams()
            self._last_header = now
        values = np.asarray(channels, dtype=">f4").tobytes()
        out.append(pack(self.stream_id, FRAME, struct.pack("!I", self.index) + values))
        self.index += 1
        return out

    def flush(self) -> list[bytes]:
        return [pack(self.stream_id, END, struct.pack("!I", self.index))] * 3
