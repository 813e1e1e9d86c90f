"""Passthrough decoder: frames as they arrive; a missing frame holds the previous pose."""

from __future__ import annotations

import struct

import numpy as np

from gateway.errors import GatewayError
from gateway.formats.bvh import parse_bvh

from .packet import END, FRAME, HEADER, unpack


class StreamDecoder:
    def __init__(self, params=None):
        self.skeleton = None
        self.fps = None
        self.stream_id = None
        self.ended = False
        self.counters = {"received": 0, "duplicate": 0, "late": 0, "lost": 0,
                         "recovered_ldpc": 0, "interpolated": 0, "malformed": 0}
        self._frames: dict[int, np.ndarray] = {}
        self._next = 0
        self._total = None

    def feed(self, datagram: bytes, now=None) -> None:
        parsed = unpack(datagram)
        if parsed is None:
            self.counters["malformed"] += 1
            return
        stream_id, kind, payload = parsed
        self.stream_id = stream_id
        try:
            if kind == HEADER:
                if self.skeleton is None:
                    self.fps = struct.unpack_from("!d", payload)[0]
                    self.skeleton = parse_bvh(payload[8:].decode(), "<header>").skeleton
            elif kind == FRAME:
                (index,) = struct.unpack_from("!I", payload)
                values = np.frombuffer(payload[4:], dtype=">f4").astype(np.float64)
                if self.skeleton is not None and len(values) != self.skeleton.num_channels:
                    raise ValueError("width")
                if index < self._next:
                    self.counters["late"] += 1
                elif index in self._frames:
                    self.counters["duplicate"] += 1
                else:
                    self._frames[index] = values
                    self.counters["received"] += 1
            elif kind == END:
                (self._total,) = struct.unpack_from("!I", payload)
                self.ended = True
            else:
                raise ValueError("kind")
        except (struct.error, ValueError, UnicodeDecodeError, GatewayError):
            self.counters["malformed"] += 1

    def _drain(self, upto) -> list:
        out = []
        last = None
        while self._next < upto:
            values = self._frames.pop(self._next, None)
            if values is None:
                self.counters["lost"] += 1
                values = last
            if values is not None:
                out.append((self._next, values))
                last = values
            self._next += 1
        return out

    def pop_ready(self):
        if not self._frames:
            return []
        return self._drain(max(self._frames) + 1)

    def finish(self):
        upto = self._total if self._total is not None else max(self._frames, default=-1) + 1
        return self._drain(upto)
