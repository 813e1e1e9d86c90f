"""Wire v2 encoder and decoder cores (methods ``v2``, ``repetition``, ``erasure``), driven
through :class:`~gateway.stream.encoder.StreamEncoder` / :class:`~gateway.stream.decoder.
StreamDecoder`.

Encoder: each frame is quantised to 16-bit codes (``quantise``); every frame slot sends the
same packet layout (``rate``), each field a code or a coset syndrome of a recent frame, so
packets need neither ids nor timestamps.  Decoder: codes go into a ``(frames, channels)`` grid;
a frame is decoded ``added_delay_frames`` after it was captured: lost codes with a repair are
peeled from the edges of each gap inward — spline estimate, its expected error from the
online residual model (``softinfo``), MAP coset decoding, accepted only when the side
information makes it near certain — and what is left is interpolated.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable

import numpy as np

from gateway.skeleton.model import Skeleton, guess_unit_cm
from gateway.stream import packet
from gateway.stream.curves import (
    band,
    interpolate,
    interpolate_near,
    neighbours,
    neighbours_at,
)
from gateway.stream.erasure import ReedSolomon
from gateway.stream.groupcode import GROUP_CHANNELS, GroupSyndromeCode
from gateway.stream.layered import LayeredPlan
from gateway.stream.pacing import HeaderClock, pushed_frame
from gateway.stream.params import (
    AUTO_BYTES_PER_CHANNEL,
    MAX_INVENTED_S,
    MAX_STREAM_GRID_BYTES,
    StreamParams,
    bound_frames,
)
from gateway.stream.quantise import Quantiser, default_translation_step
from gateway.stream.rate import (
    NARROW,
    SYSTEMATIC,
    WIDE,
    ErasurePlan,
    PiecePlan,
    bytes_per_frame,
    decoder_batch,
    hold_frames,
    packets_per_frame,
    repair_fields,
)
from gateway.stream.softinfo import ResidualModel, cell_mean, coset_decode, local_curvature

log = logging.getLogger(__name__)

#: A coset decision is kept when the side information gives it this posterior probability.
ACCEPT = 0.999
#: The residual model's spread, made for near-certain coset decisions (safety ×2, the worse of
#: the local and the running curvature), is about 10× too wide as a BP prior; much narrower
#: turns BP overconfident (it converges to wrong words).  Measured: docs/tuning.md.
BP_SIGMA_SCALE = 0.1
#: Peeling rounds per decode (each round can extend every gap's known edges by one frame).
MAX_PEEL = 24
#: Decoded frames kept before the next one to decode (anchors of the curves).
CONTEXT = 48
#: A frame index further than this ahead of the next frame to decode (a long outage, a
#: restarted encoder, a forged index) restarts the grid there instead of interpolating
#: across: bridging costs ~30 µs per frame, and a pose curve over minutes is fiction anyway.
#: Counted at the stream's rate capped at ``params.BOUND_FPS``, so a forged fps cannot
#: stretch it.
MAX_GAP_S = MAX_INVENTED_S


#: Keyframe datagrams of a v2 stream are stored together, just before the decode that reads
#: them (one scatter per batch, not per datagram); at most this many bytes of bodies, and this
#: many datagrams (a packet may carry no field), wait.
PENDING_BYTES = 8192
PENDING_DATAGRAMS = 256


#: How each decoded keyframe came to be, per frame and channel (``ready_marks``, for viewers).
MARK_RECEIVED, MARK_REPAIRED, MARK_INTERPOLATED = 0, 1, 2


def frame_marks(arrived: np.ndarray, known: np.ndarray) -> np.ndarray:
    """``(F, C)`` uint8 marks: received (``arrived``: its code, or in v3 a coarse copy, came),
    repaired (known, not received) or interpolated (neither)."""
    return np.where(arrived, MARK_RECEIVED,
                    np.where(known, MARK_REPAIRED, MARK_INTERPOLATED)).astype(np.uint8)


def resolve(params: StreamParams, skeleton: Skeleton, fps: float) -> StreamParams:
    """The parameters as the stream header states them (translation step and an automatic
    budget made explicit, so the decoder never recomputes them)."""
    changes: dict = {}
    if not params.translation_step:
        changes["translation_step"] = default_translation_step(skeleton)
    if not params.budget:
        auto = AUTO_BYTES_PER_CHANNEL * skeleton.num_channels * fps
        changes["budget"] = float(min(max(round(auto), 100), 10_000_000))
    return dataclasses.replace(params, **changes) if changes else params


def header_bytes_per_frame(description: bytes, params: StreamParams, fps: float) -> float:
    """The periodic stream header's share of the budget (both ends know the description)."""
    parts = packet.header_parts(description, params.max_payload)
    size = sum(packet.HEADER_SIZE + packet.HEADER_PART_SIZE + len(c) for *_, c in parts)
    return size / (params.header_interval_s * fps)


def _group_code(plan) -> tuple[GroupSyndromeCode | None, np.ndarray, np.ndarray]:
    """``v2-ldpc``'s syndrome code and the ``(groups, 6)`` channel table (padding: channel of
    the group's first slot, ``present`` False)."""
    if isinstance(plan, ErasurePlan) or not plan.syndrome_bits:
        return None, np.zeros((0, GROUP_CHANNELS), np.int64), np.zeros((0, GROUP_CHANNELS), bool)
    G = len(plan.groups)
    chans = np.zeros((G, GROUP_CHANNELS), np.int64)
    present = np.zeros((G, GROUP_CHANNELS), bool)
    for g, members in enumerate(plan.groups):
        chans[g] = members[0]
        chans[g, :len(members)] = members
        present[g, :len(members)] = True
    code = GroupSyndromeCode(plan.syndrome_bits, int(plan.copies.max(initial=1)),
                             plan.column_weight, plan.seed, plan.gray)
    return code, chans, present


#: Plans built lately, by description and parameters: a stream header repeated under many
#: stream ids builds its plan once.  Only plans of at most PLAN_CACHE_BYTES per frame are kept
#: (a plan's arrays grow with its bits per frame).
_PLANS: dict[tuple, object] = {}
PLAN_CACHE = 8
PLAN_CACHE_BYTES = 8192


def _plan(params: StreamParams, fps: float, quantiser: Quantiser, skeleton: Skeleton,
          description: bytes):
    """``(plan, (syndrome code, group channels, present))``, shared by every coder of the
    same description (neither changes once built)."""
    key = (packet.blob_crc(description), len(description), params, fps,
           quantiser.num_channels, packet.skeleton_hash(skeleton.fingerprint()))
    built = _PLANS.pop(key, None)
    if built is None:
        plan = _build_plan(params, fps, quantiser, skeleton, description)
        built = plan, _group_code(plan)
    if bytes_per_frame(params, fps) <= PLAN_CACHE_BYTES:
        _PLANS[key] = built
        while len(_PLANS) > PLAN_CACHE:
            del _PLANS[next(iter(_PLANS))]
    return built


def _build_plan(params: StreamParams, fps: float, quantiser: Quantiser, skeleton: Skeleton,
                description: bytes):
    overhead = header_bytes_per_frame(description, params, fps)
    if params.method == "erasure":
        return ErasurePlan(params, fps, quantiser.num_channels, overhead)
    if params.method == "v3":  # layered coset copies (gateway.stream.layered)
        return LayeredPlan(params, fps, quantiser, guess_unit_cm(skeleton)[0], overhead)
    return PiecePlan(params, fps, quantiser, guess_unit_cm(skeleton)[0], overhead)


class _Scatter:
    """Where one packet index's fields land in a decoder's flat ``(frames × channels)`` grids,
    per field kind: cell = (slot − base) · channels + offset, the same for every slot."""

    def __init__(self, fields: dict, channels: int) -> None:
        delay, chan, kind = fields["delay"], fields["channel"], fields["kind"]
        self.delay_min = int(delay.min(initial=0))
        self.delay_max = int(delay.max(initial=0))
        self.fields = len(delay)
        offsets = chan - delay * channels
        self.systematic, self.wide, self.narrow = (np.flatnonzero(kind == k)
                                                   for k in (SYSTEMATIC, WIDE, NARROW))
        self.systematic_cells = offsets[self.systematic]
        self.wide_cells = offsets[self.wide]
        self.narrow_cells = offsets[self.narrow]


def _distinct(cells: np.ndarray) -> bool:
    """No value occurs twice in ``cells``."""
    ordered = np.sort(cells)
    return bool((ordered[1:] != ordered[:-1]).all())


def last_arrivals(cells: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(cells, vals)`` in order of arrival reduced to the last value of each cell (the one a
    store of each in turn leaves)."""
    if _distinct(cells):
        return cells, vals
    # The last arrival of each cell: the first one of the reversed order.
    cells, last = np.unique(cells[::-1], return_index=True)
    return cells, vals[::-1][last]


class _BulkLayout:
    """Every packet index's fields padded to one table ``(packets, fields)`` (padding: not
    ``real``) with where each field's bits lie in the body, so that many datagrams unpack at once:
    a field (at most 16 bits, most significant first) lies within the four bytes from its
    first bit's byte."""

    def __init__(self, plan: PiecePlan, channels: int) -> None:
        P, F = len(plan.fields), max(len(f["delay"]) for f in plan.fields)
        self.body_bytes = max(f["nbytes"] for f in plan.fields) + 3  # room for the last window
        self.fields = F
        self.delay = np.zeros((P, F), np.int64)
        self.channel = np.zeros((P, F), np.int64)
        self.kind = np.full((P, F), -1, np.int64)
        self.real = np.zeros((P, F), bool)  # a field, not padding
        self.byte = np.zeros((P, F), np.int64)
        self.shift = np.zeros((P, F), np.uint32)
        self.mask = np.zeros((P, F), np.uint32)
        for i, f in enumerate(plan.fields):
            n = len(f["delay"])
            self.delay[i, :n], self.channel[i, :n], self.kind[i, :n] = (
                f["delay"], f["channel"], f["kind"])
            self.real[i, :n] = True
            start, width = f["starts"], f["width"]
            self.byte[i, :n] = start // 8
            self.shift[i, :n] = 32 - start % 8 - width
            self.mask[i, :n] = (1 << width) - 1

    def unpack(self, index: np.ndarray, bodies: list[bytes]) -> np.ndarray:
        """``(datagrams, fields)`` field values of bodies of packets ``index`` (each body of
        its index's length): :meth:`PiecePlan.unpack` of each, padded with 0."""
        raw = b"".join(b.ljust(self.body_bytes, b"\0") for b in bodies)
        data = np.frombuffer(raw, np.uint8).reshape(len(index), self.body_bytes)
        at = self.byte[index] + (np.arange(len(index)) * self.body_bytes)[:, None]
        flat = data.reshape(-1).astype(np.uint32)
        word = (flat[at] << 24) | (flat[at + 1] << 16) | (flat[at + 2] << 8) | flat[at + 3]
        return ((word >> self.shift[index]) & self.mask[index]).astype(np.int64)


class CompactEncoder:
    def __init__(self, skeleton: Skeleton, fps: float, params: StreamParams, stream_id: int
                 ) -> None:
        self.params = resolve(params, skeleton, fps)
        self.fps = fps
        self.stream_id = stream_id
        self.description = packet.describe_stream(skeleton, fps, self.params)
        # Everything the decoder derives from the skeleton (hash, unit, layout) is derived here
        # from the skeleton as the stream header describes it, offsets rounded as sent.
        skeleton = packet.read_stream_description(self.description)[0]
        self.quantiser = Quantiser(skeleton, self.params.translation_step, self.params.quant_bits)
        self.plan, group = _plan(self.params, fps, self.quantiser, skeleton, self.description)
        self.erasure = isinstance(self.plan, ErasurePlan)
        if self.erasure:
            self.rs = ReedSolomon(self.plan.k, self.plan.m)
            self._window_packets: np.ndarray | None = None
        self.code, self.group_chans, self.group_present = group
        W = self.params.interleave_window
        self._ring = 2 * W + 2
        self._codes = np.zeros((self._ring, self.quantiser.num_channels), dtype=np.uint16)
        self.hash = packet.skeleton_hash(skeleton.fingerprint())
        self.frame = 0
        self.sequence = 0
        self._headers = HeaderClock(self.fps, self.params.header_interval_s)
        self.datagrams_sent = 0
        self.bytes_sent = 0
        self.ended = False

    def _count(self, datagrams: list[bytes]) -> list[bytes]:
        self.datagrams_sent += len(datagrams)
        self.bytes_sent += sum(len(d) for d in datagrams)
        return datagrams

    def header_datagrams(self) -> list[bytes]:
        out = []
        for part, parts, crc, chunk in packet.header_parts(self.description,
                                                           self.params.max_payload):
            out.append(packet.serialize(packet.HeaderPart(
                self.stream_id, self.sequence, self.frame, part, parts, crc, chunk),
                version=packet.COMPACT_VERSION))
            self.sequence = (self.sequence + 1) & 0xFFFFFFFF
        return self._count(out)

    def _compact(self, slot: int, index: int, tail: int, body: bytes) -> bytes:
        return packet.serialize_compact(packet.CompactPacket(
            self.stream_id, slot, index, tail, self.hash, body))

    def _slot(self, n: int) -> list[bytes]:
        tail = max(0, n - self.frame + 1)
        if self.erasure:
            return self._erasure_slot(n, tail)
        out = []
        for i, f in enumerate(self.plan.fields):
            frames = n - f["delay"]
            codes = self._codes[frames % self._ring, f["channel"]]
            codes = np.where((frames >= 0) & (frames < self.frame), codes, 0)
            out.append(self._compact(n, i, tail, self.plan.pack(i, codes, self._syndromes(n, f))))
        return out

    def _syndromes(self, n: int, f: dict) -> np.ndarray | None:
        """``v2-ldpc``: syndrome bits of the group pieces of a packet at slot ``n``."""
        if self.code is None or not len(f["syn_group"]):
            return None
        frames = n - f["syn_delay"]
        g = f["syn_group"]
        codes = self._codes[(frames % self._ring)[:, None], self.group_chans[g]]
        real = ((frames >= 0) & (frames < self.frame))[:, None] & self.group_present[g]
        return self.code.syndrome(self.code.words(codes, real), f["syn_copy"])

    def _erasure_slot(self, n: int, tail: int) -> list[bytes]:
        plan, W, N = self.plan, self.plan.window, self.plan.packets
        if n < W:
            return []
        if n % W == 0 or self._window_packets is None:
            first = (n // W - 1) * W
            frames = first + np.arange(W)
            codes = self._codes[frames % self._ring].astype(np.int64)
            codes[frames >= self.frame] = 0
            cells = codes.reshape(-1)[plan.cell_order]
            size = plan.k * plan.cells_per_packet
            cells = np.concatenate([cells, np.zeros(size - len(cells), np.int64)])
            data = cells.astype(">u2").view(np.uint8).reshape(plan.k, plan.body_bytes)
            self._window_packets = np.vstack([data, self.rs.parity(data)])
        s = n % W
        return [self._compact(n, i, tail, self._window_packets[plan.send_order[s * N + i]]
                              .tobytes()) for i in range(N)]

    def push(self, channels: np.ndarray) -> list[bytes]:
        channels = pushed_frame(channels, self.quantiser.num_channels, self.ended)
        n = self.frame
        out = self.header_datagrams() if self._headers.due(n) else []
        self._codes[n % self._ring] = self.quantiser.codes(channels)
        self.frame = n + 1
        return out + self._count(self._slot(n))

    def flush(self) -> list[bytes]:
        if self.ended:
            return []
        W = self.params.interleave_window
        if self.erasure:
            last = ((self.frame - 1) // W + 2) * W - 1 if self.frame else -1
        else:
            last = self.frame + W - 2
        out: list[bytes] = []
        for n in range(self.frame, last + 1):
            out += self._slot(n)
        self.ended = True
        end = packet.serialize(packet.EndOfStream(self.stream_id, self.sequence,
                                                  max(last, self.frame), self.frame),
                               version=packet.COMPACT_VERSION)
        return self._count(out + [end])


class CompactDecoder:
    """Decodes one compact stream from its first STREAM_HEADER on (frames ≥ ``start``)."""

    #: The decode as it was first written, the reference the tests hold the default to (the
    #: same output, more work; v3's too): every pending wide repair placed at each decode over
    #: the whole window (``refine_all``), and each datagram stored as it comes (not
    #: ``batch_stores``).
    refine_all = False
    batch_stores = True

    def __init__(self, skeleton: Skeleton, fps: float, params: StreamParams, stream_id: int,
                 start: int, description: bytes, counters: dict, batch_frames: int = 4,
                 reserve: Callable[[int], bool] | None = None) -> None:
        """``reserve(nbytes)``: asked for the grid's bytes before anything is allocated (a
        shared budget); refused, or more than ``MAX_STREAM_GRID_BYTES``, raises
        ``PacketError("header_budget")``."""
        self.skeleton, self.fps, self.params = skeleton, fps, params
        self.stream_id = stream_id
        self.description_crc = packet.blob_crc(description)
        self.counters = counters
        self.batch_frames = decoder_batch(params, batch_frames)
        self.quantiser = Quantiser(skeleton, params.translation_step, params.quant_bits)
        C = self.channels = self.quantiser.num_channels
        self.hold = hold_frames(params)
        W = params.interleave_window
        self.capacity = CONTEXT + self.hold + 2 * W + self.batch_frames + 64
        # Bounded before the plan is built from the description (its size follows the bytes
        # per frame): every frame's packets must fit max_payload, and the grid an upper bound
        # (v2-ldpc keeps each received syndrome bit as a byte).
        per_frame = bytes_per_frame(params, fps)
        room = packets_per_frame(params, fps) * params.max_payload
        if not per_frame <= room:
            raise packet.PacketError("header_unusable", f"{per_frame:.0f} bytes per frame do "
                                     f"not fit its packets of max_payload={params.max_payload}")
        estimate = self.capacity * (C * (4 * 8 + 5)
                                    + (8 * per_frame if params.method == "v2-ldpc" else 0))
        if estimate > MAX_STREAM_GRID_BYTES:
            raise packet.PacketError("header_budget", f"a decoding grid of about {estimate:.0f} "
                                     f"bytes (at most {MAX_STREAM_GRID_BYTES} per stream)")
        self.plan, group = _plan(params, fps, self.quantiser, skeleton, description)
        self.erasure = isinstance(self.plan, ErasurePlan)
        self.hash = packet.skeleton_hash(skeleton.fingerprint())
        if self.erasure:
            self.rs = ReedSolomon(self.plan.k, self.plan.m)
            self._windows: dict[int, dict[int, np.ndarray]] = {}
            self._solved: set[int] = set()
        else:
            self.drop, self.width = repair_fields(self.quantiser, params.method,
                                                  guess_unit_cm(skeleton)[0])
            # the middle of a wide repair's cell, and whether the plan sends narrow ones
            self._half = np.where(self.drop > 0, 1 << np.maximum(self.drop - 1, 0), 0)
            self._narrow = any(bool((f["kind"] == NARROW).any()) for f in self.plan.fields)
        self.max_gap = max(bound_frames(MAX_GAP_S, fps), 4 * (self.hold + W))
        self.code, self.group_chans, self.group_present = group
        G, R = len(self.group_chans), self.code.copies if self.code else 0
        rows = self.code.rows if self.code else 0
        # the grids below: 4 int64/float64 and 5 bool per cell, syndromes, failed attempts
        # (and, batching v2, the datagrams waiting)
        self.grid_bytes = (self.capacity * (C * (4 * 8 + 5) + G * (R * rows + R + 3 * 8))
                           + PENDING_BYTES)
        if self.grid_bytes > MAX_STREAM_GRID_BYTES or (reserve is not None
                                                       and not reserve(self.grid_bytes)):
            raise packet.PacketError("header_budget", f"a decoding grid of {self.grid_bytes} "
                                     f"bytes (at most {MAX_STREAM_GRID_BYTES} per stream, and "
                                     "what the shared budget has left)")
        self.codes = np.zeros((self.capacity, C), dtype=np.int64)
        self.exact = np.zeros((self.capacity, C), dtype=bool)
        self.residue = np.zeros((self.capacity, C), dtype=np.int64)
        self.has_repair = np.zeros((self.capacity, C), dtype=bool)
        self.coarse = np.zeros((self.capacity, C), dtype=np.int64)
        self.has_coarse = np.zeros((self.capacity, C), dtype=bool)
        self.decided = np.zeros((self.capacity, C), dtype=np.float64)
        # Decided keyframes that were received or repaired (not interpolated): only these
        # anchor the estimates of later frames, so a guess never vouches for a coset decision.
        self.reliable = np.zeros((self.capacity, C), dtype=bool)
        # v2-ldpc: received syndrome bits per frame and group (mother-matrix order), and which
        # copies arrived.
        self.syn = np.zeros((self.capacity, G, R * rows), dtype=np.uint8)
        self.has_syn = np.zeros((self.capacity, G, R), dtype=bool)
        # Codes BP repaired (kept in ``codes``: a verified repair is not redone each batch) and
        # what a failed attempt had (copies, nearest known frames): retried only when it changes.
        self.repaired = np.zeros((self.capacity, C), dtype=bool)
        self.failed = np.zeros((self.capacity, G, 3), dtype=np.int64)
        self._flat = {name: getattr(self, name).reshape(-1) for name in (
            "codes", "exact", "residue", "has_repair", "coarse", "has_coarse")}
        self._scatter = [] if self.erasure else [_Scatter(f, C) for f in self.plan.fields]
        # v2 and repetition (not v2-ldpc, not erasure): datagrams wait here, parsed and
        # checked, until a decode (or anything reading the grid) stores them all at once.
        self._batched = not self.erasure and self.code is None and self.batch_stores
        self._pending: tuple[list[int], list[int], list[int], list[bytes]] = ([], [], [], [])
        self._pending_bytes = 0
        if self._batched:
            self._bulk = _BulkLayout(self.plan, C)
        self.model = ResidualModel(C)
        self.fallback = np.zeros((C, 1))
        self.anchor: np.ndarray | None = None
        self.base = self.next_out = self.clock = self.start = start
        self.end_frames: int | None = None
        self.ended = False
        self._ready: list[tuple[int, np.ndarray]] = []
        self._marks: list[np.ndarray] = []
        self.ready_marks: list[np.ndarray] = []
        self.last_tail = 0  # of the newest keyframe datagram: > 0 once the sender flushes
        # Decode work: cells (frames × channels) that may still be decoded now; the service
        # grants a share per step, frames due beyond it wait (``target``) for the next grant.
        self.allowance = math.inf
        self.target = start - 1

    def _drop(self, reason: str) -> None:
        self.counters["malformed"] += 1
        key = f"malformed_{reason}"
        self.counters[key] = self.counters.get(key, 0) + 1

    # -- input ----------------------------------------------------------------------------------
    def feed(self, datagram: bytes) -> None:
        try:
            p = packet.parse(datagram)
        except packet.PacketError as exc:
            self._drop(exc.reason)
            return
        if p.stream_id != self.stream_id:
            self.counters["wrong_stream"] += 1
        elif isinstance(p, packet.HeaderPart):
            self.counters["header_parts"] += 1
            if p.blob_crc != self.description_crc:
                self._drop("header_changed")
        elif isinstance(p, packet.EndOfStream):
            if p.frames < max(self._newest_received() + 1, self.next_out):
                # fewer frames than the stream has shown: forged or corrupt, never the end
                self._drop("end_contradicts")
                return
            self.counters["end_packets"] += 1
            self.ended = True
            if p.frames - self.next_out > self.max_gap:
                # An end far beyond anything held (forged, or after an outage longer than the
                # grid): end at the newest frame received; the gap is skipped, never invented.
                self._decode_held()
                self.counters["skipped"] += p.frames - self.next_out
                self.end_frames = self.next_out
            else:
                self.end_frames = p.frames
            self._advance(max(self.clock, p.clock))
        elif isinstance(p, packet.CompactPacket):
            self._compact(p)
        else:
            self._drop("version")

    def _compact(self, p: packet.CompactPacket) -> None:
        plan = self.plan
        if p.skeleton_hash != self.hash:
            self._drop("skeleton")
            return
        if p.index >= plan.packets:
            self._drop("index")
            return
        expected = plan.body_bytes if self.erasure else plan.fields[p.index]["nbytes"]
        if len(p.body) != expected:
            self._drop("length")
            return
        self.counters["data_packets"] += 1
        self.last_tail = p.tail
        if p.frame - self.next_out > self.max_gap:
            self._restart(p.frame)
        if p.frame > self.clock:
            self.clock = p.frame
        limit = p.frame - p.tail + 1 if p.tail else p.frame + 1  # frames below are real
        if self.erasure:
            self._erasure_packet(p, limit)
        elif self._batched:
            for held, value in zip(self._pending, (p.index, p.frame, limit, p.body),
                                   strict=True):
                held.append(value)
            self._pending_bytes += len(p.body)
            if (self._pending_bytes > PENDING_BYTES
                    or len(self._pending[0]) >= PENDING_DATAGRAMS):
                self._store_pending()
        else:
            f = plan.fields[p.index]
            vals = plan.unpack(p.index, p.body)
            if not (self.batch_stores
                    and self._store_whole(self._scatter[p.index], p.frame, vals, limit)):
                self._store(p.frame - f["delay"], f["channel"], vals, f["kind"], limit)
            if self.code is not None and len(f["syn_group"]):
                self._store_syndromes(p.frame - f["syn_delay"], f["syn_group"], f["syn_copy"],
                                      plan.unpack_syndromes(p.index, p.body), limit)
        self._advance(self.clock)

    def _admit(self, frames: np.ndarray, ok: np.ndarray, limit: int
               ) -> tuple[np.ndarray, np.ndarray] | None:
        """Grid rows of the pieces for ``frames`` that are real, not late and fit (None: none);
        late ones are counted."""
        ok = ok & (frames >= self.start) & (frames < limit)
        late = ok & (frames < self.next_out)
        self.counters["late"] += int(np.count_nonzero(late))
        ok &= ~late
        if not ok.any():
            return None
        self._make_room(int(frames[ok].max()))
        rows = frames - self.base
        return rows, ok & (rows < self.capacity)

    def _store(self, frames, chans, vals, kinds, limit: int) -> None:
        admitted = self._admit(frames, np.ones(len(frames), dtype=bool), limit)
        if admitted is None:
            return
        rows, ok = admitted
        r, c, v, k = rows[ok], chans[ok], vals[ok], kinds[ok]
        s = k == SYSTEMATIC
        dup = self.exact[r[s], c[s]]
        self.counters["duplicate"] += int(np.count_nonzero(dup))
        self.counters["received"] += int(np.count_nonzero(~dup))  # channel values (v1: fragments)
        self.codes[r[s], c[s]] = v[s]
        self.exact[r[s], c[s]] = True
        for kind, grid, has in ((WIDE, self.coarse, self.has_coarse),
                                (NARROW, self.residue, self.has_repair)):
            w = k == kind
            grid[r[w], c[w]] = v[w]
            has[r[w], c[w]] = True

    def _store_whole(self, scatter: _Scatter, frame: int, vals: np.ndarray, limit: int
                     ) -> bool:
        """:meth:`_store` of a packet at slot ``frame`` whose every field is admitted (real,
        not late, within the grid): one flat scatter per grid and kind.  False, nothing
        stored, when some field is not: :meth:`_store` sorts them out."""
        if not scatter.fields:
            return True
        if not (frame - scatter.delay_max >= max(self.start, self.next_out)
                and frame - scatter.delay_min < limit):
            return False
        self._make_room(frame - scatter.delay_min)
        row = frame - self.base
        if row - scatter.delay_min >= self.capacity:
            return False
        at = row * self.channels
        g = self._flat
        if len(scatter.systematic):
            cells = scatter.systematic_cells + at
            dup = int(np.count_nonzero(g["exact"][cells]))
            self.counters["duplicate"] += dup
            self.counters["received"] += len(cells) - dup
            g["codes"][cells] = vals[scatter.systematic]
            g["exact"][cells] = True
        for fields, offsets, grid, has in (
                (scatter.wide, scatter.wide_cells, "coarse", "has_coarse"),
                (scatter.narrow, scatter.narrow_cells, "residue", "has_repair")):
            if len(fields):
                cells = offsets + at
                g[grid][cells] = vals[fields]
                g[has][cells] = True
        return True

    def _store_pending(self) -> None:
        """Store the datagrams waiting, as :meth:`_store` one by one in their order of arrival
        would (the decode position, so what is late, cannot move in between): the same
        counts, and where a cell came twice the later value."""
        index, slot, limit, bodies = self._pending
        if not index:
            return
        self._pending, self._pending_bytes = ([], [], [], []), 0
        pieces = self._pending_pieces(index, slot, limit, bodies)
        if pieces is not None:
            self._store_pieces(*pieces)

    def _pending_pieces(self, index: list[int], slot: list[int], limit: list[int],
                        bodies: list[bytes]) -> tuple[np.ndarray, ...] | None:
        """The admitted fields of the datagrams waiting, in order of arrival (datagrams as
        they came, each one's fields in order): flat grid cells, kinds, values and where each
        lies in the table of the datagrams' fields (datagram × ``_bulk.fields`` + field);
        late ones counted (None: nothing admitted)."""
        bulk = self._bulk
        index, slot, limit = (np.array(a, dtype=np.int64) for a in (index, slot, limit))
        vals = bulk.unpack(index, bodies)  # (datagrams, fields)
        frames = slot[:, None] - bulk.delay[index]
        ok = bulk.real[index] & (frames >= self.start) & (frames < limit[:, None])
        late = ok & (frames < self.next_out)
        self.counters["late"] += int(np.count_nonzero(late))
        ok &= ~late
        if not ok.any():
            return None
        self._make_room(int(frames[ok].max()))
        rows = frames - self.base
        ok &= rows < self.capacity
        # Row-major: datagrams in arrival order, each one's fields in order.
        cells = (rows * self.channels + bulk.channel[index])[ok]
        return cells, bulk.kind[index][ok], vals[ok], np.flatnonzero(ok)

    def _store_pieces(self, cells: np.ndarray, kinds: np.ndarray, vals: np.ndarray,
                      arrival: np.ndarray) -> None:
        """Store fields in order of arrival (:meth:`_pending_pieces`) into the grids."""
        g = self._flat
        for kind, grid, has in ((SYSTEMATIC, "codes", "exact"), (WIDE, "coarse", "has_coarse"),
                                (NARROW, "residue", "has_repair")):
            sel = kinds == kind
            if not sel.any():
                continue
            came = int(np.count_nonzero(sel))
            at, v = last_arrivals(cells[sel], vals[sel])
            if kind == SYSTEMATIC:
                new = len(at) - int(np.count_nonzero(g["exact"][at]))
                self.counters["duplicate"] += came - new
                self.counters["received"] += new
            g[grid][at] = v
            g[has][at] = True

    def _store_syndromes(self, frames, groups, copies, bits, limit: int) -> None:
        admitted = self._admit(frames, copies < self.code.copies, limit)
        if admitted is None:
            return
        rows, ok = admitted
        r, g, k = rows[ok], groups[ok], copies[ok]
        m = self.code.rows
        cols = k[:, None] * m + np.arange(m)
        self.syn[r[:, None], g[:, None], cols] = bits[ok]
        self.has_syn[r, g, k] = True

    def _erasure_packet(self, p: packet.CompactPacket, limit: int) -> None:
        plan, W = self.plan, self.plan.window
        window = p.frame // W - 1
        if window < 0 or window in self._solved:
            return
        pid = int(plan.send_order[(p.frame % W) * plan.packets + p.index])
        got = self._windows.setdefault(window, {})
        got[pid] = np.frombuffer(p.body, dtype=np.uint8)
        if pid < plan.k:
            self._erasure_cells(window, pid, got[pid], limit)
        if len(got) >= plan.k and any(i not in got for i in range(plan.k)):
            data = self.rs.recover(got)
            self.counters["recovered_erasure"] = self.counters.get("recovered_erasure", 0) + 1
            for i in range(plan.k):
                if i not in got:
                    self._erasure_cells(window, i, data[i], limit)
            self._solved.add(window)
            del self._windows[window]
        for old in [w for w in self._windows if w < window - 3]:
            del self._windows[old]
        self._solved = {w for w in self._solved if w >= window - 3}  # bounded on a long stream

    def _erasure_cells(self, window: int, pid: int, body: np.ndarray, limit: int) -> None:
        plan = self.plan
        pos = pid * plan.cells_per_packet + np.arange(plan.cells_per_packet)
        real = pos < plan.window * self.channels
        cells = plan.cell_order[pos[real]]
        vals = body.view(">u2").astype(np.int64)[real]
        frames = window * plan.window + cells // self.channels
        self._store(frames, cells % self.channels, vals, np.zeros(len(vals), np.int64), limit)

    # -- the window -----------------------------------------------------------------------------
    def _grids(self) -> tuple[np.ndarray, ...]:
        """Every per-frame array of the grid (row = frame − base)."""
        return (self.codes, self.exact, self.residue, self.has_repair, self.decided,
                self.reliable, self.coarse, self.has_coarse, self.syn, self.has_syn,
                self.repaired, self.failed)

    def _restart(self, frame: int) -> None:
        """Start the grid over just before ``frame``: frames up to there are skipped (counted),
        never invented; the new frames decode from their own keyframes."""
        self._decode_held()
        first = max(frame - self.hold - 2 * self.params.interleave_window, self.next_out)
        self.counters["skipped"] += first - self.next_out
        for a in self._grids():
            a[:] = 0
        self.base = self.next_out = self.clock = self.start = first
        self.target = first - 1
        self.anchor = None
        if self.erasure:
            self._windows.clear()

    def _decode_held(self) -> None:
        """Decode every frame up to the newest one anything was received for."""
        self._decode_through(self._newest_received())

    def _newest_received(self) -> int:
        """The newest frame anything (keyframe code, repair of either width, syndrome) was
        received for; ``next_out − 1`` when nothing is held."""
        self._store_pending()
        rows = np.flatnonzero((self.exact | self.has_repair | self.has_coarse).any(axis=1)
                              | self.has_syn.any(axis=(1, 2)))
        return int(self.base + rows[-1]) if rows.size else self.next_out - 1

    def _make_room(self, newest: int) -> None:
        if newest - self.base < self.capacity:
            return
        keep_from = max(self.next_out - CONTEXT, self.base)
        shift = keep_from - self.base
        if shift <= 0:
            return
        for a in self._grids():
            a[:-shift] = a[shift:]
            a[-shift:] = 0
        self.base = keep_from

    def _advance(self, clock: int) -> None:
        if self.ended and self.end_frames is not None:
            last = self.end_frames - 1
        else:
            last = clock - self.hold
            if last - self.next_out + 1 < self.batch_frames:
                return
        self._decode_through(last)

    def _decode_through(self, last: int) -> None:
        """Decode frames next_out..last, a window's worth at a time, as far as the allowance
        reaches; the rest waits for :meth:`resume`."""
        self.target = max(self.target, last)
        if self.next_out <= self.target and self.allowance > 0:
            self._store_pending()
        while self.next_out <= self.target and self.allowance > 0:
            stop = self.target
            if self.allowance != math.inf:
                frames = max(self.batch_frames, int(self.allowance // self.channels))
                stop = min(stop, self.next_out + frames - 1)
            self._make_room(min(stop, self.next_out + self.capacity // 2))
            stop = min(stop, self.base + self.capacity - 1)
            self.allowance -= (stop - self.next_out + 1) * self.channels
            self._decode(self.next_out, stop)

    def resume(self, allowance: float) -> None:
        """Decode frames that are due, within ``allowance`` cells."""
        self.allowance = allowance
        if self.next_out <= self.target:
            self._decode_through(self.target)

    @property
    def caught_up(self) -> bool:
        """Nothing due waits for decode work."""
        return self.next_out > self.target

    def _coarse_codes(self, coarse: np.ndarray) -> np.ndarray:
        if self.erasure:
            return coarse
        return (coarse << self.drop) + self._half

    def _known(self, lo: int, hi: int) -> np.ndarray:
        """Known mask of grid rows [lo, hi): decided rows where they were received or
        repaired, the others where a code, a wide repair or a BP repair is held."""
        decided_rows = max(0, min(self.next_out - self.base, hi) - lo)
        known = self.exact[lo:hi] | self.has_coarse[lo:hi] | self.repaired[lo:hi]
        known[:decided_rows] = self.reliable[lo:lo + decided_rows]
        return known

    def _unwrapped(self, lo: int, hi: int, rows: int | None = None) -> np.ndarray:
        """Unwrapped values of grid rows [lo, hi): decided rows as decoded, received codes
        chained to the channel's previous value.  ``rows``: only the first ``rows`` of them
        (the rest stay 0, for a decode that reads none): the chain runs forward, so those come
        out as they do when all are unwrapped."""
        decided_rows = max(0, min(self.next_out - self.base, hi) - lo)
        end = hi if rows is None else min(max(lo + rows, lo + decided_rows), hi)
        vals = np.zeros((hi - lo, self.channels))
        vals[:decided_rows] = self.decided[lo:lo + decided_rows]
        # Wide repairs join the chain as the middle code of their cell: with them the chain is
        # dense, so a fast channel cannot turn by half a turn between two links.
        exact = self.exact[lo + decided_rows:end] | self.repaired[lo + decided_rows:end]
        ex = exact | self.has_coarse[lo + decided_rows:end]
        if ex.size:
            codes = np.where(exact, self.codes[lo + decided_rows:end],
                             self._coarse_codes(self.coarse[lo + decided_rows:end]))
            if decided_rows:
                ref = vals[decided_rows - 1]
            elif self.anchor is not None:
                ref = self.anchor
            else:
                ref = None
            idx = np.arange(len(ex))[:, None]
            prev = np.maximum.accumulate(np.where(ex, idx, -1), axis=0)
            prev_strict = np.full_like(prev, -1)
            prev_strict[1:] = prev[:-1]
            prev_code = codes[np.maximum(prev_strict, 0), np.arange(self.channels)]
            q = self.quantiser
            half, modulus = q.modulus // 2, q.modulus
            # q.unwrap(codes, prev_code) − prev_code and q.unwrap(codes, ref), in integers
            step = (codes - prev_code + half) % modulus - half  # wrapped difference
            first = ex & (prev_strict < 0)
            if ref is None:
                start = q.signed(codes)
            else:
                at = np.rint(np.asarray(ref, dtype=np.float64)).astype(np.int64)
                start = at + (codes - at + half) % modulus - half
            d = np.where(first, start, np.where(ex, step, 0))
            vals[decided_rows:end - lo] = np.where(ex, np.cumsum(d, axis=0), 0)
        return vals

    def _decode(self, first: int, last: int) -> None:
        lo = max(first - self.base - CONTEXT, 0)
        newest = max(self.clock, last) - self.base + 1
        hi = min(self.capacity, max(newest, last - self.base + 1))
        known = self._known(lo, hi)
        exact = self.exact[lo:hi]
        out_lo, out_hi = first - self.base - lo, last - self.base - lo + 1
        # final: the final fill's neighbours, when found already
        vals, final = self._decode_values(lo, hi, known, exact, out_lo, out_hi)
        arrived = self._arrived(lo + out_lo, lo + out_hi)
        # Keyframes repaired (wide copies, coset syndromes, erasure decoding) count as recovered.
        self.counters["recovered_ldpc"] += int(np.count_nonzero(known[out_lo:out_hi]
                                                                & ~arrived))
        miss_r, miss_c = np.nonzero(~known[out_lo:out_hi])
        miss_r = miss_r + out_lo
        self.counters["lost"] += int(np.count_nonzero(~arrived))
        self.counters["interpolated"] += len(miss_r)
        reliable = known.copy()
        if len(miss_r):
            # The final fill continues from what was already output (decided rows anchor it),
            # so a long outage is bridged by one curve, not restarted at each batch.
            if final is None:
                anchors = known.copy()
                anchors[:out_lo] = True
                est, _ = interpolate(vals[:, :, None], anchors, miss_r, miss_c, self.fallback)
            else:
                est = interpolate_near(vals[:, :, None], final, miss_r, miss_c,
                                       self.fallback, band(miss_r, len(vals)))
            vals[miss_r, miss_c] = est[:, 0]
        known = reliable
        out = vals[out_lo:out_hi]
        self._marks.extend(frame_marks(arrived, known[out_lo:out_hi]))
        self.decided[lo + out_lo:lo + out_hi] = out
        self.reliable[lo + out_lo:lo + out_hi] = known[out_lo:out_hi]
        learn = self._learned_from(lo, exact, reliable)
        self.model.update(vals[max(out_lo - 2, 0):out_hi], learn[max(out_lo - 2, 0):out_hi])
        channels = self.quantiser.values(out)
        for i in range(len(out)):
            self._ready.append((first + i, channels[i]))
        self.fallback = out[-1][:, None].copy()
        self.anchor = out[-1].copy()
        self.counters["frames"] += len(out)
        self.next_out = last + 1

    def _arrived(self, lo: int, hi: int) -> np.ndarray:
        """Which keyframes of grid rows [lo, hi), being output, arrived (counted received,
        marked so; the others count as lost): their whole code came.  Counted received as
        they were stored."""
        return self.exact[lo:hi]

    def _decode_values(self, lo: int, hi: int, known: np.ndarray, exact: np.ndarray,
                       out_lo: int, out_hi: int) -> tuple[np.ndarray, tuple | None]:
        """The values of grid rows [lo, hi) with every repair the output reads made (known
        updated in place), and the final fill's neighbours (None: not found yet)."""
        if (self.code is None and not self.erasure and not self.refine_all
                and not (self._narrow and (self.has_repair[lo:hi] & ~known).any())):
            return self._decode_read(lo, hi, known, exact, out_lo, out_hi)
        vals = self._unwrapped(lo, hi)
        if self.code is not None:
            self._refine_wide(vals, known, exact, lo, hi, out_lo)
            self._peel_ldpc(vals, known, lo, out_lo)
        elif not self.erasure:
            self._refine_wide(vals, known, exact, lo, hi, out_lo)
            self._peel(vals, known, lo, hi)
        return vals, None

    def _learned_from(self, lo: int, exact: np.ndarray, reliable: np.ndarray) -> np.ndarray:
        """Which decoded keyframes (grid rows from ``lo``) the residual model learns from:
        those received as sent."""
        return exact

    def _refine_wide(self, vals, known, exact, lo: int, hi: int, undecided: int) -> None:
        """Place each wide repair within its cell by the side information: the estimate from
        the received keyframes around it (Wyner–Ziv reconstruction of the dropped low bits)."""
        wide = self.has_coarse[lo:hi] & ~exact
        wide[:undecided] = False
        r, c = np.nonzero(wide)
        if len(r) == 0:
            return
        self._place_wide(vals, r, c, neighbours_at(known & ~wide, r, c), band(r, len(vals)))

    def _place_wide(self, vals: np.ndarray, r: np.ndarray, c: np.ndarray,
                    near: tuple[np.ndarray, ...], within: tuple[int, int]) -> None:
        """Wide repairs ``(r, c)`` placed in their cells from the estimate by their nearest
        received keyframes ``near``, searched over the rows ``within`` (the band of every wide
        repair pending, so that each is placed alike whichever others are)."""
        est = interpolate_near(vals[:, :, None], near, r, c, self.fallback, within)
        p2, p1, n1, n2 = near
        before = np.where(p1 >= 0, r - p1, np.inf)
        after = np.where(n1 < len(vals), n1 - r, np.inf)
        sigma = self.model.sigma(c, before, after, local_curvature(vals, p2, p1, n1, n2, c))
        half = np.where(self.drop[c] > 0, 1 << np.maximum(self.drop[c] - 1, 0), 0)
        cell_lo = vals[r, c] - half
        vals[r, c] = cell_mean(est[:, 0].astype(np.float64), sigma, cell_lo,
                               cell_lo + (1 << self.drop[c]) - 1)

    def _decode_read(self, lo: int, hi: int, known: np.ndarray, exact: np.ndarray,
                     out_lo: int, out_hi: int) -> tuple[np.ndarray, tuple | None]:
        """The values of grid rows [lo, hi) a v2 decode without pending coset repairs reads,
        and the final fill's neighbours of the keyframes missing in the frames output (None:
        none).  Only the wide repairs read are placed — those of the frames output and the
        nearest two known keyframes after each missing one — and only the rows read are
        unwrapped (the others stay 0).  A later frame's repairs are placed when that frame is
        output, with the residual model of then, just as placing every pending one each
        decode (``refine_all``) leaves them for its output."""
        T = len(known)
        wide = self.has_coarse[lo:hi] & ~exact
        wide[:out_lo] = False
        need = np.zeros(known.shape, dtype=bool)
        need[out_lo:out_hi] = True
        reach = out_hi - 1  # the last row anything reads
        miss_r, miss_c = np.nonzero(~known[out_lo:out_hi])
        final = None
        if len(miss_r):
            anchors = known.copy()
            anchors[:out_lo] = True
            final = neighbours_at(anchors, miss_r + out_lo, miss_c)
            for n in final[2:]:
                ahead = n < T
                need[n[ahead], miss_c[ahead]] = True
                reach = max(reach, int(n[ahead].max(initial=0)))
        r, c = np.nonzero(wide & need)
        if len(r):
            near = neighbours_at(known & ~wide, r, c)
            for n in near[2:]:
                reach = max(reach, int(n[n < T].max(initial=0)))
            reach = max(reach, int(r.max()))
        vals = self._unwrapped(lo, hi, reach + 1)
        if len(r):
            self._place_wide(vals, r, c, near, band(np.flatnonzero(wide.any(axis=1)), T))
        return vals, final

    def _peel(self, vals: np.ndarray, known: np.ndarray, lo: int, hi: int) -> None:
        """Coset repairs from the edges of each gap inward (vals/known updated in place)."""
        wide = self.has_coarse[lo:hi]
        cand = self.has_repair[lo:hi] & ~known
        full = self.quantiser.bits
        for _ in range(MAX_PEEL):
            r, c = np.nonzero(cand & ~known)
            if len(r) == 0:
                return
            est, sigma = self._estimate(vals, known, r, c)
            w = wide[r, c]  # a wide repair is unambiguous: prefer it
            residue = np.where(w, self.coarse[lo:hi][r, c], self.residue[lo:hi][r, c])
            width = np.where(w, full - self.drop[c], self.width[c])
            value, conf = coset_decode(est, sigma, residue,
                                       self.drop[c], width)
            ok = conf >= ACCEPT
            if not ok.any():
                return
            vals[r[ok], c[ok]] = value[ok]
            known[r[ok], c[ok]] = True

    def _estimate(self, vals: np.ndarray, known: np.ndarray, r: np.ndarray, c: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Spline estimate of unknown cells ``(r, c)`` from the known ones and its spread."""
        # One neighbour search, at the cells only: interpolate()'s estimate within its band.
        p2, p1, n1, n2 = near = neighbours_at(known, r, c)
        est = interpolate_near(vals[:, :, None], near, r, c, self.fallback, band(r, len(known)))
        before = np.where(p1 >= 0, r - p1, np.inf)
        after = np.where(n1 < len(known), n1 - r, np.inf)
        local = local_curvature(vals, p2, p1, n1, n2, c)
        return est[:, 0].astype(np.float64), self.model.sigma(c, before, after, local)

    def _peel_ldpc(self, vals: np.ndarray, known: np.ndarray, lo: int, undecided: int) -> None:
        """v2-ldpc: BP-decode lost groups that have syndromes, from the edges of each gap
        inward (a round's repairs anchor the next round's estimates); vals/known in place."""
        T = len(vals)
        have, syn = self.has_syn[lo:lo + T], self.syn[lo:lo + T]
        failed = self.failed[lo:lo + T]
        chans, present = self.group_chans, self.group_present
        for _ in range(MAX_PEEL):
            lost = ~(known[:, chans] | ~present[None]).all(axis=2)
            cand = have.any(axis=2) & lost
            cand[:undecided] = False
            tr, tg = np.nonzero(cand)
            _, p1, n1, _ = (a[tr, chans[tg, 0]] for a in neighbours(known))
            at = lo + self.base  # frame numbers: the grid may shift between decodes
            sig = np.stack([have[tr, tg].sum(axis=1), p1 + at, n1 + at], axis=1)
            new = ~(failed[tr, tg] == sig).all(axis=1)
            tr, tg, sig = tr[new], tg[new], sig[new]
            if len(tr) == 0:
                return
            gc = chans[tg]  # (N, 6)
            r = np.repeat(tr, GROUP_CHANNELS)
            c = gc.reshape(-1)
            k = known[r, c]
            mu = vals[r, c].astype(np.float64)
            sigma = np.full(len(r), 1e-3)
            if (~k).any():
                mu[~k], sigma[~k] = self._estimate(vals, known, r[~k], c[~k])
                sigma[~k] *= BP_SIGMA_SCALE
            codes, ok = self.code.decode(mu.reshape(gc.shape), sigma.reshape(gc.shape),
                                         present[tg], syn[tr, tg], have[tr, tg])
            failed[tr[~ok], tg[~ok]] = sig[~ok]
            if not ok.any():
                return
            sel = np.repeat(ok, GROUP_CHANNELS) & present[tg].reshape(-1)
            vals[r[sel], c[sel]] = codes.reshape(-1)[sel]
            known[r[sel], c[sel]] = True
            self.codes[lo + r[sel], c[sel]] = codes.reshape(-1)[sel].astype(np.int64) % (
                1 << self.quantiser.bits)
            self.repaired[lo + r[sel], c[sel]] = True

    # -- output ---------------------------------------------------------------------------------
    def pop_ready(self) -> list[tuple[int, np.ndarray]]:
        ready, self._ready = self._ready, []
        self.ready_marks, self._marks = self._marks, []
        return ready

    def finish(self) -> list[tuple[int, np.ndarray]]:
        self._store_pending()  # datagrams after the last decode are counted (late ones too)
        if self.end_frames is None:
            self.end_frames = max(self._newest_received() + 1, self.next_out)
        self.ended = True
        self._advance(self.clock)
        return self.pop_ready()
