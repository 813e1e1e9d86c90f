"""The stream encoder: skeleton frames in, datagrams out (fragments, interleaving, syndromes).

Online: :meth:`StreamEncoder.push` takes one frame and returns the datagrams due now; the
simulator and the gateway daemon use this same path.
"""

from __future__ import annotations

import numpy as np

from gateway.skeleton.model import Skeleton
from gateway.stream import packet
from gateway.stream.compact import CompactEncoder
from gateway.stream.interleave import Interleaver
from gateway.stream.layout import FragmentLayout
from gateway.stream.ldpc import float_bits, gallager_matrix, pack_syndromes, syndromes
from gateway.stream.pacing import HeaderClock, pushed_frame
from gateway.stream.params import StreamParams


class StreamEncoder:
    """Turns frames of one skeleton into DATA datagrams of at most ``params.max_payload`` bytes."""

    def __init__(self, skeleton: Skeleton, fps: float, params: StreamParams, stream_id: int,
                 seed: int = 0) -> None:
        if not (fps > 0 and np.isfinite(fps)):
            raise ValueError(f"fps must be positive, got {fps!r}")
        if not 0 <= stream_id < 2**32:
            raise ValueError(f"stream id must fit 32 bits, got {stream_id}")
        self.skeleton = skeleton
        self.fps = float(fps)
        self.stream_id = stream_id
        self.ended = False
        self._core = None
        if params.compact:  # wire v2: its own layout (gateway.stream.compact)
            self._core = CompactEncoder(skeleton, self.fps, params, stream_id)
            self.params = self._core.params
            self._sync()
            return
        self.params = params
        self.layout = FragmentLayout(skeleton)
        self.k = self.layout.fragments_per_frame
        self.interleaver = Interleaver(params, self.k, seed=seed)
        self.per_packet = packet.fragments_per_packet(params.max_payload, params.syndrome_bytes)
        if self.per_packet < 1:
            raise ValueError(f"max_payload {params.max_payload} cannot hold one fragment")
        self.dtype = packet.fragment_dtype(params.syndrome_bytes)
        self.H = (gallager_matrix(params.syndrome_bits, params.column_weight, params.ldpc_seed)
                  if params.uses_ldpc else None)
        # Ring of the frames still to be sent (values) and of their syndromes.
        self._ring = params.span + params.send_offset + 2
        self._values = np.zeros((self._ring, self.k, 3), dtype=np.float32)
        self._syndromes = np.zeros((self._ring, self.k, max(params.syndrome_bytes, 1)), np.uint8)
        self._joint_ids = self.layout.joint_ids.astype(np.uint16)
        self._key_types = self.layout.key_types.astype(np.uint8)
        self.frame = 0  # index of the next frame pushed; also the send clock
        self.sequence = 0
        self._description = packet.describe_stream(skeleton, self.fps, params)
        self._headers = HeaderClock(self.fps, self.params.header_interval_s)
        self.datagrams_sent = 0
        self.bytes_sent = 0
        self.ended = False

    def _sync(self) -> None:
        core = self._core
        self.frame, self.datagrams_sent, self.bytes_sent = (core.frame, core.datagrams_sent,
                                                            core.bytes_sent)
        self.ended = core.ended

    def _delegate(self, call, *args) -> list[bytes]:
        out = call(*args)
        self._sync()
        return out

    # -- datagrams ------------------------------------------------------------------------------
    def _next_sequence(self) -> int:
        seq = self.sequence
        self.sequence = (self.sequence + 1) & 0xFFFFFFFF
        return seq

    def _count(self, datagrams: list[bytes]) -> list[bytes]:
        self.datagrams_sent += len(datagrams)
        self.bytes_sent += sum(len(d) for d in datagrams)
        return datagrams

    def header_datagrams(self) -> list[bytes]:
        """The stream description (skeleton, fps, parameters) as STREAM_HEADER datagrams."""
        if self._core is not None:
            return self._delegate(self._core.header_datagrams)
        out = []
        for part, parts, crc, chunk in packet.header_parts(self._description,
                                                           self.params.max_payload):
            out.append(packet.serialize(packet.HeaderPart(
                self.stream_id, self._next_sequence(), self.frame, part, parts, crc, chunk)))
        return self._count(out)

    def _data_datagrams(self, clock: int) -> list[bytes]:
        frames, slots = self.interleaver.due(clock)
        n = len(frames)
        if n == 0:
            return []
        frags = np.zeros(n, dtype=self.dtype)
        frags["joint_id"] = self._joint_ids[slots]
        frags["key_time"] = frames
        frags["values"] = self._values[frames % self._ring, slots]
        key_type = self._key_types[slots]
        if self.H is not None:
            target = frames + self.params.syndrome_offset
            has = target < self.frame
            frags["syndrome"] = self._syndromes[target % self._ring, slots]
            frags["syndrome"][~has] = 0
            key_type = key_type | np.where(has, packet.HAS_SYNDROME, 0).astype(np.uint8)
        frags["key_type"] = key_type
        packets = -(-n // self.per_packet)
        cuts = [n * i // packets for i in range(packets + 1)]  # equal shares, not a runt
        return [packet.serialize_fragments(self.stream_id, self._next_sequence(), clock,
                                           frags[cuts[i]:cuts[i + 1]])
                for i in range(packets)]

    # -- the online interface -------------------------------------------------------------------
    def push(self, channels: np.ndarray) -> list[bytes]:
        """One frame ``(C,)`` in skeleton channel order → the datagrams to send now."""
        if self._core is not None:
            return self._delegate(self._core.push, channels)
        channels = pushed_frame(channels, self.layout.num_channels, self.ended)
        n = self.frame
        out = self.header_datagrams() if self._headers.due(n) else []
        values = self.layout.to_fragments(channels)
        self._values[n % self._ring] = values
        if self.H is not None:
            self._syndromes[n % self._ring] = pack_syndromes(syndromes(self.H, float_bits(values)))
        self.interleaver.schedule(n)
        self.frame = n + 1  # frame n is now known: fragments due at slot n may carry its syndrome
        out += self._count(self._data_datagrams(n))
        return out

    def flush(self) -> list[bytes]:
        """End of stream: send what the window still holds, then END_OF_STREAM."""
        if self._core is not None:
            return self._delegate(self._core.flush)
        if self.ended:
            return []
        out: list[bytes] = []
        last = self.interleaver.last_slot
        clock = self.frame
        while last is not None and clock <= last:
            out += self._data_datagrams(clock)
            clock += 1
        self.ended = True
        end = packet.serialize(packet.EndOfStream(self.stream_id, self._next_sequence(),
                                                  max(clock - 1, self.frame), self.frame))
        return self._count(out + [end])
