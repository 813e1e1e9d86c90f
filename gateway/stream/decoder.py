"""The stream decoder: datagrams in any order → frames, missing keyframes repaired.

Keyframes go into a grid of per-channel curves as they arrive.  A frame is decoded once the
send clock shows its interleave window has closed plus ``lookahead`` frames (so the curves have
neighbours on both sides): missing keyframes are estimated by spline interpolation, those whose
syndrome arrived are corrected by belief propagation and become keyframes, and the rest are
interpolated again from the enlarged set.  The decoder never raises on bad input: it counts
the datagram under a reason and drops it.

What a network can make it hold or do is bounded (``params``' bounds): datagrams held before
the stream header and description parts being reassembled in bytes, per stream and, through a
shared :class:`ByteBudget`, over all streams; the decoding grid before it is allocated; frames
invented across a gap in seconds at a capped rate; and decode work per grant (a service gives
each stream a share per step, frames due beyond it wait).  A stream header that cannot be used
is refused as a whole: the decoder stays unjoined, as if it had never come.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from gateway.skeleton.model import Skeleton
from gateway.stream import packet
from gateway.stream.compact import (
    MARK_INTERPOLATED,
    MARK_RECEIVED,
    MARK_REPAIRED,
    CompactDecoder,
)
from gateway.stream.curves import interpolate
from gateway.stream.layerdecode import LayeredDecoder
from gateway.stream.layout import FragmentLayout
from gateway.stream.ldpc import DEFAULT_BACKEND, SyndromeDecoder, gallager_matrix, unpack_syndromes
from gateway.stream.params import (
    MAX_DATAGRAM_BYTES,
    MAX_DESCRIPTION_BYTES,
    MAX_INVENTED_S,
    MAX_PARTS_BYTES,
    MAX_PENDING_BYTES,
    MAX_STREAM_GRID_BYTES,
    StreamParams,
    bound_frames,
)

log = logging.getLogger(__name__)

#: Datagrams kept while waiting for the stream header (a decoder joining mid-stream); their
#: bytes are bounded by ``MAX_PENDING_BYTES``.
MAX_PENDING = 4096
#: Stream descriptions being reassembled at once; more (forged parts) evict the oldest.
MAX_PARTIAL_DESCRIPTIONS = 8
#: Parts a stream description may have (a 31-joint skeleton needs 2 of 512 bytes).
MAX_HEADER_PARTS = 256
#: Descriptions refused (unusable) remembered by CRC, so their repeats cost no parse.
MAX_REFUSED_DESCRIPTIONS = 8
COUNTERS = ("datagrams", "received", "duplicate", "late", "lost", "recovered_ldpc",
            "interpolated", "malformed", "wrong_stream", "header_parts", "frames", "skipped",
            "data_packets", "end_packets", "pending_overflow")
#: ``malformed_<reason>`` counts of a reassembled description, not of one datagram: every
#: datagram is counted once under ``malformed_<other reason>``, ``wrong_stream``,
#: ``header_parts``, ``data_packets``, ``end_packets``, ``pending_overflow`` or held pending.
DESCRIPTION_REASONS = ("header_blob", "header_content", "header_params", "header_changed",
                       "header_evicted", "header_bounds", "header_budget", "header_unusable")


class ByteBudget:
    """Bytes shared by many decoders (a service's streams): each reserves before it holds
    and releases what it gave up; a reservation beyond the limit is refused."""

    def __init__(self, limit: int) -> None:
        self.limit = int(limit)
        self.used = 0
        self.peak = 0

    def reserve(self, nbytes: int) -> bool:
        if self.used + nbytes > self.limit:
            return False
        self.used += nbytes
        self.peak = max(self.peak, self.used)
        return True

    def release(self, nbytes: int) -> None:
        self.used = max(0, self.used - nbytes)


class StreamDecoder:
    """Decodes one stream; learns skeleton, fps and parameters from its STREAM_HEADER."""

    def __init__(self, params: StreamParams | None = None, bp_backend: str = DEFAULT_BACKEND,
                 batch_frames: int = 4, buffers: ByteBudget | None = None,
                 grids: ByteBudget | None = None, step_cells: float = math.inf) -> None:
        """``batch_frames``: decode closed frames in groups of this many (one interpolation
        and one BP batch each), trading that many frames of extra latency for throughput.
        ``buffers`` / ``grids``: budgets shared with other decoders for held datagrams and
        description parts, and for decoding grids.  ``step_cells``: decode work (frames ×
        channels) per :meth:`grant`; unlimited by default (offline decoding)."""
        self.expected_params = params
        self.buffers, self.grids = buffers, grids
        self.step_cells = step_cells
        self.allowance = step_cells
        self.target = -1
        self._buffered = 0      # bytes held in _pending and _parts (reserved from buffers)
        self._grid_bytes = 0    # bytes of the decoding grid (reserved from grids)
        self._refused: dict[int, None] = {}
        self.bp_backend = bp_backend
        self.batch_frames = max(1, int(batch_frames))
        self.skeleton: Skeleton | None = None
        self.fps: float | None = None
        self.params: StreamParams | None = None
        self.stream_id: int | None = None
        self.ended = False
        self.last_arrival: float | None = None
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._pending: list[bytes] = []
        self._pending_bytes = 0
        self._parts: dict[int, dict[int, bytes]] = {}
        self._parts_bytes: dict[int, int] = {}
        self._description_crc: int | None = None
        self._ready: list[tuple[int, np.ndarray]] = []
        self._end_frames: int | None = None
        self._core: CompactDecoder | None = None  # wire v2 streams decode there
        self._marks: list[np.ndarray] = []
        #: ``(C,)`` uint8 marks (``MARK_*``) of the frames the last :meth:`pop_ready` returned
        self.ready_marks: list[np.ndarray] = []
        #: arrival time (``now`` of :meth:`feed`) of send-clock frame 0, the least delayed
        #: datagram's; frame n was sent about ``send_origin + n / fps`` (None: not yet known)
        self.send_origin: float | None = None

    # -- bookkeeping ----------------------------------------------------------------------------
    def _drop(self, reason: str, detail: str = "") -> None:
        self.counters["malformed"] += 1
        key = f"malformed_{reason}"
        self.counters[key] = self.counters.get(key, 0) + 1
        log.debug("dropped datagram (%s) %s", reason, detail)

    def _start(self, skeleton: Skeleton, fps: float, params: StreamParams, clock: int) -> None:
        self.skeleton, self.fps, self.params = skeleton, fps, params
        self.layout = FragmentLayout(skeleton)
        self.k = self.layout.fragments_per_frame
        self.syndrome_bytes = params.syndrome_bytes
        self.bp = (SyndromeDecoder(gallager_matrix(params.syndrome_bits, params.column_weight,
                                                   params.ldpc_seed), backend=self.bp_backend)
                   if params.uses_ldpc else None)
        self.hold = params.span + params.lookahead  # clock - t at which frame t is decoded
        self.context = max(params.lookahead, params.span) + 4 + self.batch_frames
        self.capacity = self.context + 2 * self.hold + 64
        self.max_gap = max(bound_frames(MAX_INVENTED_S, fps), 4 * self.hold)
        self._reserve_grid(self.capacity * self.k * (12 + 2 + max(self.syndrome_bytes, 1)))
        self.values = np.zeros((self.capacity, self.k, 3), dtype=np.float32)
        self.known = np.zeros((self.capacity, self.k), dtype=bool)
        self.syn = np.zeros((self.capacity, self.k, max(self.syndrome_bytes, 1)), dtype=np.uint8)
        self.syn_known = np.zeros((self.capacity, self.k), dtype=bool)
        self.fallback = np.zeros((self.k, 3))
        self.base = clock
        self.next_out = clock
        self.clock = clock
        self.target = clock - 1

    def _reserve_grid(self, nbytes: int) -> None:
        """Before a grid is allocated: within the per-stream bound and the shared budget."""
        if nbytes > MAX_STREAM_GRID_BYTES or (self.grids is not None
                                              and not self.grids.reserve(nbytes)):
            raise packet.PacketError("header_budget", f"a decoding grid of {nbytes} bytes (at "
                                     f"most {MAX_STREAM_GRID_BYTES} per stream, and what the "
                                     "shared budget has left)")
        self._grid_bytes = nbytes

    # -- input ----------------------------------------------------------------------------------
    def feed(self, datagram: bytes, now: float | None = None) -> None:
        """Take one datagram; bad ones are counted under ``malformed_<reason>`` and dropped."""
        try:
            self._feed(datagram, now)
        except Exception as exc:  # last line of defence: a decoder never dies on its input
            self._drop("internal", repr(exc))
            log.exception("unexpected error on a datagram")

    def _feed(self, datagram: bytes, now: float | None) -> None:
        self.counters["datagrams"] += 1
        self.last_arrival = now
        if len(datagram) > MAX_DATAGRAM_BYTES:  # before anything is copied or parsed
            self._drop("oversized", f"{len(datagram)} bytes")
            return
        if self._core is not None:
            clock = self._core.clock
            self._core.feed(datagram)
            self.ended = self._core.ended
            if not self._core.last_tail:  # a flush sends slots ahead of their time
                self._clock_seen(clock, self._core.clock, now)
            return
        clock = self.clock if self.params is not None else None
        self._feed_v1(datagram)
        if clock is not None:
            self._clock_seen(clock, self.clock, now)

    def _clock_seen(self, before: int, after: int, now: float | None) -> None:
        """A datagram that moved the send clock on dates it: the earliest such arrival (less the
        frames' time) is the send clock's origin in the receiver's time."""
        if now is None or after <= before or not self.fps:
            return
        origin = now - after / self.fps
        if self.send_origin is None or origin < self.send_origin:
            self.send_origin = origin

    def _feed_v1(self, datagram: bytes) -> None:
        try:
            pkt = packet.parse(datagram, self.syndrome_bytes if self.params else None)
        except packet.PacketError as exc:
            self._drop(exc.reason, str(exc))
            return
        if self.stream_id is not None and pkt.stream_id != self.stream_id:
            self.counters["wrong_stream"] += 1
            return
        if isinstance(pkt, packet.HeaderPart):
            self._header_part(pkt)
        elif self.params is None:
            self._hold(bytes(datagram))
        elif isinstance(pkt, packet.DataPacket):
            self._data(pkt)
        else:
            self._end(pkt)

    def _hold(self, datagram: bytes) -> None:
        """Keep a datagram that came before the stream header, within the byte bounds."""
        size = len(datagram)
        if (len(self._pending) >= MAX_PENDING or self._pending_bytes + size > MAX_PENDING_BYTES
                or not self._take(size)):
            self.counters["pending_overflow"] += 1
            return
        self._pending.append(datagram)
        self._pending_bytes += size

    def _take(self, nbytes: int) -> bool:
        if self.buffers is not None and not self.buffers.reserve(nbytes):
            return False
        self._buffered += nbytes
        return True

    def _give(self, nbytes: int) -> None:
        self._buffered -= nbytes
        if self.buffers is not None:
            self.buffers.release(nbytes)

    def _forget_parts(self, crc: int) -> None:
        self._parts.pop(crc, None)
        self._give(self._parts_bytes.pop(crc, 0))

    def _header_part(self, part: packet.HeaderPart) -> None:
        if part.parts > MAX_HEADER_PARTS or (part.parts - 1) * len(part.chunk) > \
                MAX_DESCRIPTION_BYTES:
            self._drop("header_size", f"a description of {part.parts} parts")
            return
        self.counters["header_parts"] += 1
        if self.params is not None and part.blob_crc == self._description_crc:
            return  # the periodic repeat of the header we have
        if part.blob_crc in self._refused:
            return  # the repeat of a header refused already (counted once, when it was)
        chunks = self._parts.get(part.blob_crc)
        if chunks is None:
            # Bounded: CRC-valid parts of descriptions that never complete must not pile up.
            while len(self._parts) >= MAX_PARTIAL_DESCRIPTIONS:
                self._forget_parts(next(iter(self._parts)))
                self._drop("header_evicted", "an incomplete stream description")
            chunks = self._parts[part.blob_crc] = {}
            self._parts_bytes[part.blob_crc] = 0
        if part.part not in chunks:
            size = len(part.chunk)
            while (sum(self._parts_bytes.values()) + size > MAX_PARTS_BYTES
                   and len(self._parts) > 1):
                oldest = next(c for c in self._parts if c != part.blob_crc)
                self._forget_parts(oldest)
                self._drop("header_evicted", "an incomplete stream description")
            if sum(self._parts_bytes.values()) + size > MAX_PARTS_BYTES or not self._take(size):
                self._forget_parts(part.blob_crc)
                self._drop("header_evicted", "no room for a stream description")
                return
            chunks[part.part] = part.chunk
            self._parts_bytes[part.blob_crc] += size
        if len(chunks) < part.parts:
            return
        blob = b"".join(chunks[i] for i in range(part.parts) if i in chunks)
        complete = len(chunks) == part.parts
        self._forget_parts(part.blob_crc)
        if not complete or packet.blob_crc(blob) != part.blob_crc:
            self._drop("header_blob", "stream header parts do not make the described blob")
            return
        try:
            skeleton, fps, params = packet.read_stream_description(blob)
        except packet.PacketError as exc:
            self._refuse(part.blob_crc, exc.reason, str(exc))
            return
        if self.expected_params is not None and params != self.expected_params:
            self._drop("header_params", f"stream parameters {params} differ from the expected")
            return
        if self.params is not None:
            if params == self.params and skeleton.fingerprint() == self.skeleton.fingerprint():
                self._description_crc = part.blob_crc
                return
            self._drop("header_changed", "a different stream header mid-stream")
            return
        try:
            self._join(skeleton, fps, params, part, blob)
        except packet.PacketError as exc:
            self._refuse(part.blob_crc, exc.reason, str(exc))
        except Exception as exc:  # noqa: BLE001 - parameters StreamParams passes but the
            # codec cannot use (translation_step 0, a plan that does not fit): refused whole
            self._refuse(part.blob_crc, "header_unusable", repr(exc))

    def _refuse(self, crc: int, reason: str, detail: str) -> None:
        """A description that cannot be used: counted once, its repeats ignored; the decoder
        stays as it was (unjoined, its pending datagrams kept)."""
        self._drop(reason, detail)
        self._refused[crc] = None
        while len(self._refused) > MAX_REFUSED_DESCRIPTIONS:
            del self._refused[next(iter(self._refused))]

    def _join(self, skeleton: Skeleton, fps: float, params: StreamParams,
              part: packet.HeaderPart, blob: bytes) -> None:
        """Start decoding the stream; nothing changes unless all of it succeeds."""
        pending = self._pending
        if params.compact:
            start = part.clock
            for d in pending:  # datagrams that came before the header: start at the oldest
                try:
                    p = packet.parse(d)
                except packet.PacketError:
                    continue
                if isinstance(p, packet.CompactPacket) and p.stream_id == part.stream_id:
                    start = min(start, p.frame)
            reserve = self.grids.reserve if self.grids is not None else None
            kind = LayeredDecoder if params.method == "v3" else CompactDecoder
            core = kind(skeleton, fps, params, part.stream_id, start, blob,
                        self.counters, self.batch_frames, reserve)
            self._grid_bytes = core.grid_bytes
            core.allowance = self.allowance
            self.skeleton, self.fps, self.params = skeleton, fps, params
        else:
            start = part.clock
            for d in pending:  # start at the oldest frame we hold fragments of
                try:
                    p = packet.parse(d, params.syndrome_bytes)
                except packet.PacketError:
                    continue
                if isinstance(p, packet.DataPacket) and p.stream_id == part.stream_id:
                    start = min(start, int(p.fragments["key_time"].min()))
            try:
                self._start(skeleton, fps, params, start)
            except Exception:
                self.skeleton = self.fps = self.params = None
                raise
            core = None
        self.stream_id = part.stream_id
        self._description_crc = part.blob_crc
        self._pending = []
        self._give(self._pending_bytes)
        self._pending_bytes = 0
        self._core = core
        for d in pending:
            self.counters["datagrams"] -= 1  # counted once already
            self._feed(d, self.last_arrival)

    def _end(self, end: packet.EndOfStream) -> None:
        if end.frames < max(self._newest_frame() + 1, self.next_out):
            # fewer frames than the stream has shown: forged or corrupt, never the end
            self._drop("end_contradicts", f"end at {end.frames} frames")
            return
        self.counters["end_packets"] += 1
        self.ended = True
        if end.frames - self.next_out > self.max_gap:
            # An end far beyond anything held (forged, or after an outage longer than the
            # grid): end at the newest frame received; the gap is skipped, never invented.
            newest = self._newest_frame()
            self._decode_through(newest)
            self.counters["skipped"] += end.frames - self.next_out
            self._end_frames = self.next_out
        else:
            self._end_frames = end.frames
        self._advance(max(self.clock, end.clock))

    def _data(self, pkt: packet.DataPacket) -> None:
        frags = pkt.fragments
        n = len(frags)
        t = frags["key_time"].astype(np.int64)
        joint = frags["joint_id"].astype(np.int64)
        key_type = frags["key_type"]
        kind = (key_type & packet.KEY_TYPE_MASK).astype(np.int64)
        valid = (joint < len(self.layout.slot_of)) & (kind < 2) & (
            (key_type & ~np.uint8(packet.KEY_TYPE_MASK | packet.HAS_SYNDROME)) == 0)
        slot = np.where(valid, self.layout.slot_of[np.minimum(joint, len(self.layout.slot_of) - 1),
                                                   np.minimum(kind, 1)], -1)
        valid &= slot >= 0
        valid &= np.all(np.isfinite(frags["values"]), axis=1)
        # A fragment must belong to a frame whose window was open at the packet's clock.
        valid &= (t <= pkt.clock) & (t > pkt.clock - self.params.span - 1)
        if not valid.all():
            self._drop("fragment", f"{np.count_nonzero(~valid)} of {n} fragments invalid")
            return
        self.counters["data_packets"] += 1
        self._advance_clock(pkt.clock)
        late = t < self.next_out
        self.counters["late"] += int(np.count_nonzero(late))
        ok = ~late
        if ok.any():  # room for the newest fragment and the syndrome it carries
            self._make_room(int(t[ok].max()) + self.params.send_offset)
        t, slot, frags = t[ok], slot[ok], frags[ok]
        rows = t - self.base
        inside = rows < self.capacity
        self.counters["skipped"] += int(np.count_nonzero(~inside))
        rows, slot, frags = rows[inside], slot[inside], frags[inside]
        dup = self.known[rows, slot]
        self.counters["duplicate"] += int(np.count_nonzero(dup))
        new = ~dup
        self.counters["received"] += int(np.count_nonzero(new))
        self.values[rows[new], slot[new]] = frags["values"][new]
        self.known[rows[new], slot[new]] = True
        if self.bp is not None:
            has = (frags["key_type"] & packet.HAS_SYNDROME) != 0
            target = rows + self.params.syndrome_offset
            use = has & (target < self.capacity)
            self.syn[target[use], slot[use]] = frags["syndrome"][use]
            self.syn_known[target[use], slot[use]] = True
        self._advance(self.clock)

    # -- the window -----------------------------------------------------------------------------
    def _advance_clock(self, clock: int) -> None:
        if clock > self.clock:
            self.clock = clock

    def _make_room(self, newest: int) -> None:
        """Shift the grid so frame ``newest`` fits, keeping ``context`` decoded frames before."""
        if newest - self.base < self.capacity:
            return
        # Shift as far as the context allows, so the grid fills up again only slowly.
        keep_from = max(self.next_out - self.context, self.base)
        shift = keep_from - self.base
        if shift <= 0:
            return
        for a in (self.values, self.known, self.syn, self.syn_known):
            a[:-shift] = a[shift:]
            a[-shift:] = 0
        self.base = keep_from

    def _advance(self, clock: int) -> None:
        """Decode every frame whose window (plus lookahead) the clock has passed."""
        self._advance_clock(clock)
        if self.ended and self._end_frames is not None:
            last = self._end_frames - 1
        else:
            last = self.clock - self.hold
            if last - self.next_out + 1 < self.batch_frames:
                return
        self._decode_through(last)

    def _decode_through(self, last: int) -> None:
        if last - self.next_out > self.max_gap:
            # A clock far ahead (a long outage, a restarted encoder, a forged index): do not
            # invent minutes of frames (bounded in seconds at a capped rate, MAX_INVENTED_S);
            # skip to where the keyframes are.
            self.counters["skipped"] += last - self.next_out + 1
            self._reset_at(last + 1)
            return
        self.target = max(self.target, last)
        k = max(self.k, 1)
        while self.next_out <= self.target and self.allowance > 0:
            stop = self.target
            if self.allowance != math.inf:
                stop = min(stop, self.next_out + max(self.batch_frames,
                                                     int(self.allowance // (3 * k))) - 1)
            self._make_room(min(stop, self.next_out + self.capacity // 2))
            stop = min(stop, self.base + self.capacity - 1)
            self.allowance -= (stop - self.next_out + 1) * 3 * k
            self._decode(self.next_out, stop)

    def _reset_at(self, frame: int) -> None:
        for a in (self.values, self.known, self.syn, self.syn_known):
            a[:] = 0
        self.base = self.next_out = frame
        self.target = frame - 1

    def _decode(self, first: int, last: int) -> None:
        rows = np.arange(first - self.base, last - self.base + 1)
        missing = ~self.known[rows]
        mr, mc = np.nonzero(missing)
        mr = rows[mr]
        self.counters["lost"] += len(mr)
        est = np.zeros((0, 3), dtype=np.float32)
        if len(mr):
            est, sigma = interpolate(self.values, self.known, mr, mc, self.fallback)
            if self.bp is not None:
                with_syn = self.syn_known[mr, mc]
                if with_syn.any():
                    sr, sc = mr[with_syn], mc[with_syn]
                    syn = unpack_syndromes(self.syn[sr, sc], self.params.syndrome_bits)
                    fixed, ok = self.bp.decode(est[with_syn], sigma[with_syn], syn)
                    if ok.any():
                        self.values[sr[ok], sc[ok]] = fixed[ok]
                        self.known[sr[ok], sc[ok]] = True
                        self.counters["recovered_ldpc"] += int(np.count_nonzero(ok))
                        still = ~self.known[mr, mc]
                        mr, mc = mr[still], mc[still]
                        est, _ = interpolate(self.values, self.known, mr, mc, self.fallback)
            self.counters["interpolated"] += len(mr)
        frame_values = self.values[rows].copy()
        frame_values[mr - rows[0], mc] = est
        slot_marks = np.where(missing, MARK_REPAIRED, MARK_RECEIVED).astype(np.uint8)
        slot_marks[mr - rows[0], mc] = MARK_INTERPOLATED
        self._marks.extend(slot_marks[:, self.layout.channel_slot])
        for i, r in enumerate(rows):
            self._ready.append((int(self.base + r), self.layout.to_channels(frame_values[i])))
        self.fallback = frame_values[-1].astype(np.float64)
        self.counters["frames"] += len(rows)
        self.next_out = last + 1

    def datagram_outcomes(self) -> dict[str, int]:
        """Where each datagram fed went, one outcome each: sums to ``counters["datagrams"]``."""
        out = {k: self.counters[k] for k in ("data_packets", "end_packets", "header_parts",
                                             "wrong_stream", "pending_overflow")}
        out["pending"] = len(self._pending)
        for key, value in self.counters.items():
            reason = key.removeprefix("malformed_")
            if reason != key and reason not in DESCRIPTION_REASONS:
                out[key] = value
        return out

    # -- decode work ----------------------------------------------------------------------------
    def grant(self, cells: float | None = None) -> None:
        """A new share of decode work (``cells``, default ``step_cells``): frames that are due
        and waited for it are decoded now, as far as it reaches."""
        self.allowance = self.step_cells if cells is None else cells
        if self._core is not None:
            self._core.resume(self.allowance)
        elif self.params is not None and self.next_out <= self.target:
            self._decode_through(self.target)

    @property
    def caught_up(self) -> bool:
        """No frame that is due waits for decode work."""
        if self._core is not None:
            return self._core.caught_up
        return self.params is None or self.next_out > self.target

    @property
    def done(self) -> bool:
        """Ended, and every frame it will produce decoded."""
        return self.ended and self.caught_up

    @property
    def held_bytes(self) -> int:
        """Bytes this decoder holds against the shared budgets (buffers and grid)."""
        return self._buffered + self._grid_bytes

    def release(self) -> None:
        """Give the shared budgets back what this decoder reserved (its session is gone)."""
        if self.buffers is not None:
            self.buffers.release(self._buffered)
        if self.grids is not None:
            self.grids.release(self._grid_bytes)
        self._buffered = self._grid_bytes = 0

    # -- output ---------------------------------------------------------------------------------
    def pop_ready(self) -> list[tuple[int, np.ndarray]]:
        """Frames decoded so far, ``(frame_index, channels (C,))`` in frame order."""
        if self._core is not None:
            ready = self._core.pop_ready()
            self.ready_marks = self._core.ready_marks
            return ready
        ready, self._ready = self._ready, []
        self.ready_marks, self._marks = self._marks, []
        return ready

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """Everything left (at END_OF_STREAM or when the stream went idle), as far as the
        decode allowance reaches (the rest follows :meth:`grant`; :attr:`caught_up` says when
        all is out).  Without an END_OF_STREAM the decoder stays open: frames after the ones
        flushed still decode.  Never raises: a failure is counted (``finish_failed``)."""
        try:
            if self._core is not None:
                self.ended = True
                ready = self._core.finish()
                self.ready_marks = self._core.ready_marks
                return ready
            if self.params is not None:
                last = (self._end_frames - 1 if self._end_frames is not None
                        else self._newest_frame())
                self._decode_through(last)
        except Exception as exc:  # noqa: BLE001 - what is decoded so far is still delivered
            self.counters["finish_failed"] = self.counters.get("finish_failed", 0) + 1
            log.exception("unexpected error finishing a stream: %r", exc)
            if self._core is not None:
                self._core.target = self._core.next_out - 1
            else:
                self.target = self.next_out - 1
        return self.pop_ready()

    def _newest_frame(self) -> int:
        """The newest frame a keyframe was received for; ``next_out − 1`` when none is held."""
        rows = np.flatnonzero(self.known.any(axis=1))
        return int(self.base + rows[-1]) if rows.size else self.next_out - 1
